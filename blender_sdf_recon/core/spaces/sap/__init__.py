"""Shape As Points, learned (Peng et al. 2021) as a shape-space model: a point encoder that
predicts oriented points for a noisy unoriented cloud, trained through the differentiable
Poisson solver on ground-truth indicator grids. Implementation: ``core/spaces/sap/model.py``."""

from __future__ import annotations

from .. import SpaceModel
from .model import SAPNET_PRESETS, SapNetSettings, sapnet_preset


def train(collection, settings, progress=None):
    from ...progress import ensure
    from . import model as sapnet

    progress = ensure(progress)
    progress.set_phases({"targets": 0.05, "training": 0.95})
    names = list(collection.train)
    targets = sapnet.target_grids(collection, names, settings, progress)
    return sapnet.train_space(collection, names, settings, progress=progress, targets=targets)


def load(path, device="cpu"):
    from .model import Space

    return Space.load(path, device)


def fit(space, points, normals=None, iterations=0, progress=None, seed=0):
    from .model import fit as predict

    return predict(space, points, normals, iterations=iterations, progress=progress, seed=seed)


def field(space, code, progress=None):
    return space.field(code, progress=progress)


MODEL = SpaceModel(
    id="sap", label="SAP",
    description="Shape As Points, learned: a point encoder predicts oriented points for a "
                "noisy cloud without normals, meshed by a differentiable Poisson solve "
                "(Peng et al. 2021)",
    settings=SapNetSettings, presets=SAPNET_PRESETS, make_settings=sapnet_preset,
    train=train, load=load, fit=fit, field=field,
    # fitting is one forward pass that always lands on some surface near the points: the
    # residual does not tell the space's shapes from others
    residual_warning=None,
    latent=False,
)
