"""Occupancy Networks (Mescheder et al. 2019) as a shape-space model: a PointNet encoder of the
input cloud and an occupancy decoder with conditional batch normalisation, trained on points
labelled inside or outside. Fitting a cloud is one pass of the encoder. Implementation:
``core/spaces/onet/model.py``."""

from __future__ import annotations

from .. import SpaceModel
from .model import ONET_PRESETS, ONetSettings, onet_preset


def train(collection, settings, progress=None):
    from ...progress import ensure
    from . import model as onet

    progress = ensure(progress)
    progress.set_phases({"sampling": 0.2, "training": 0.8})
    names = list(collection.train)
    samples = onet.occupancy_samples(collection, names, settings.box_points, seed=0,
                                     progress=progress)
    meshes = [collection.mesh(n) for n in names]
    return onet.train_space(meshes, [samples[n] for n in names], names, settings,
                            progress=progress)


def load(path, device="cpu"):
    from .model import Space

    return Space.load(path, device)


def fit(space, points, normals=None, iterations=0, progress=None, seed=0):
    from .model import fit as encode_cloud

    return encode_cloud(space, points, normals, iterations=iterations, progress=progress,
                        seed=seed)


def field(space, code, progress=None):
    return space.field(code, progress=progress)


MODEL = SpaceModel(
    id="onet", label="ONet",
    description="Occupancy Networks: a PointNet encoder of the cloud and an occupancy decoder "
                "with conditional batch normalisation; fitting is one encoder pass "
                "(Mescheder et al. 2019)",
    settings=ONetSettings, presets=ONET_PRESETS, make_settings=onet_preset,
    train=train, load=load, fit=fit, field=field,
    # the first-order distance |p - threshold| / |grad p| is reported; like IM-NET's it is an
    # occupancy's estimate, not a distance a threshold could be set on, so no warning is given
    residual_warning=None,
)
