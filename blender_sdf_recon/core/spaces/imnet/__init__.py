"""IM-NET (Chen and Zhang 2019) as a shape-space model: an IM-AE (voxel encoder and occupancy
decoder, trained progressively) whose file can also carry an IM-GAN generator (``space
train-gan``). Implementation: ``core/spaces/imnet/model.py``."""

from __future__ import annotations

from .. import SpaceModel
from .model import IMNET_PRESETS, IMNetSettings, imnet_preset


def train(collection, settings, progress=None):
    from ...progress import ensure
    from . import model as imnet

    progress = ensure(progress)
    # the shares of voxelising 64 sofas uncached (nothing cached) and of training them, as
    # measured (docs/benchmarks.md, *Measurements quoted in the code*)
    progress.set_phases({"voxelising": 0.15, "training": 0.85})
    names = list(collection.train)
    # the three standard resolutions always (one cache for every recipe), 128 when asked
    resolutions = sorted(set(settings.stage_list()) | {16, 32, 64})
    data = imnet.voxel_samples(collection, names, resolutions, seed=0, progress=progress)
    return imnet.train_space([data[n] for n in names], names, settings, progress=progress)


def load(path, device="cpu"):
    from .model import Space

    return Space.load(path, device)


def fit(space, points, normals=None, iterations=200, progress=None, seed=0):
    from .model import fit as fit_feature

    return fit_feature(space, points, normals, iterations=iterations, progress=progress,
                       seed=seed)


def field(space, code, progress=None):
    return space.field(code, progress=progress)


MODEL = SpaceModel(
    id="imnet", label="IM-NET",
    description="IM-AE: a voxel encoder and an occupancy decoder (trained progressively 16^3, "
                "32^3, 64^3 in the reference preset); IM-GAN generates new shapes (Chen and "
                "Zhang 2019)",
    settings=IMNetSettings, presets=IMNET_PRESETS, make_settings=imnet_preset,
    train=train, load=load, fit=fit, field=field,
    # the first-order distance |f - 0.5| / |grad f| of a fitted fast sofa space put a sphere
    # inside the range of the unseen sofas (bench/imnet_bench.py; docs/benchmarks.md,
    # *Measurements quoted in the code*): no threshold separates them, so the Prior method
    # reports the residual without a warning
    residual_warning=None,
    # each start's pose: the encoder's feature refined briefly, then the whole refinement
    search_iterations=50,
)
