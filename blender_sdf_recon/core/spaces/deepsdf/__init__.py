"""DeepSDF's auto-decoder (Park et al. 2019) as a shape-space model (implementation:
``core/spaces/deepsdf/model.py``)."""

from __future__ import annotations

from .. import SpaceModel
from .model import DEEPSDF_PRESETS, DeepSDFSettings, deepsdf_preset


def train(collection, settings, progress=None, log=None):
    from ...data import collection as collection_mod
    from ...progress import ensure
    from . import model as autodecoder

    progress = ensure(progress)
    # the shares of sampling 64 sofas uncached (nothing cached) and of the fast training, as
    # measured (docs/benchmarks.md, the `spaces` section, and *Measurements quoted in the code*)
    progress.set_phases({"sampling": 0.3, "training": 0.7})
    names = list(collection.train)
    by_name = collection_mod.samples(collection, names, progress=progress)
    return autodecoder.train_space([by_name[n] for n in names], names, settings,
                                   progress=progress, log=log)


def load(path, device="cpu"):
    from .model import Space

    return Space.load(path, device)


def fit(space, points, normals=None, iterations=400, progress=None, seed=0):
    from ...errors import SDFReconError
    from .model import fit_code

    if int(iterations) < 1:
        raise SDFReconError("a DeepSDF space has no encoder, so its code is found only by "
                            "optimisation: give at least 1 iteration (400 is the default).")
    return fit_code(space, points, normals, iterations=iterations, seed=seed,
                    progress=progress)


def fit_pose(space, points, normals, base, iterations=400, yaws=8, progress=None, seed=0,
             code_weight=None):
    from .model import fit_pose as fit

    return fit(space, points, normals, base, iterations=iterations, yaws=yaws,
               progress=progress, seed=seed, code_weight=code_weight)


def field(space, code, progress=None):
    return space.field(code, progress=progress)


MODEL = SpaceModel(
    id="deepsdf", label="DeepSDF",
    description="Auto-decoder: one decoder and one latent code per shape (Park et al. 2019)",
    settings=DeepSDFSettings, presets=DEEPSDF_PRESETS, make_settings=deepsdf_preset,
    train=train, load=load, fit=fit,
    field=field, fit_pose=fit_pose,
)
