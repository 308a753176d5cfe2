"""Shape-space models, as plug-ins (the counterpart of :mod:`..methods` for models learned from
a collection of shapes).

A model is one module here defining ``MODEL = SpaceModel(...)``: its id (also the ``kind``
its files carry), label and description, its settings dataclass and presets (``space train``'s
options come from them), the modules it needs, and four functions: ``train(collection,
settings, progress)`` (returns the trained space, which has ``save(path)``), ``load(path,
device)``, ``fit(space, points, normals, iterations, progress, seed)`` -> ``(code, info)`` (points
and normals in the space's unit-sphere frame; ``info["residual"]`` the mean |SDF| at the
points) and ``field(space, code, progress)`` (an extraction field in the unit-sphere frame).
Adding a model is one module, one line in :data:`BUILTIN`, its tests.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ModelFileError, SDFReconError
from ..spec import device_spec, seed_spec, spec

BUILTIN = (
    "deepsdf",
    "imnet",
    "onet",
    "sap",
)


#: DeepSDF's: mean |SDF| at the points (unit-sphere units) above which the report warns that
#: the cloud is far from the space: about twice the largest residual of unseen sofas in a sofa
#: space (clean, partial and sparse alike) and below the other shapes tried (a stick figure, a
#: sphere), though not a rounded box, which a sofa space fits as well as a sofa: a shape the
#: space can make is not "far" (bench/space_bench.py; docs/benchmarks.md, the `spaces`
#: section, its fit residuals)
RESIDUAL_WARNING = 0.01


@dataclass(frozen=True)
class SpaceModel:
    id: str
    label: str
    description: str
    settings: type
    train: Callable
    load: Callable
    fit: Callable
    field: Callable
    #: (name, **overrides) -> checked settings of preset ``name`` ("custom": the defaults)
    make_settings: Callable | None = None
    presets: dict = field(default_factory=dict)
    requires: tuple = ("torch",)
    #: fit residual (``fit``'s ``info["residual"]``, unit-sphere units) above which the Prior
    #: method warns that the cloud is far from the space; None: the model's residual does not
    #: tell its shapes from others (each such model's plug-in says why), so no warning is given
    residual_warning: float | None = RESIDUAL_WARNING
    #: whether the space has a latent code per shape (training shapes by name, interpolation,
    #: the nearest training shape); False for a feed-forward model whose "code" is what it
    #: predicts for one cloud (SAP's oriented points)
    latent: bool = True
    #: (space, local points, normals, base Pose, iterations=, yaws=, progress=, seed=) ->
    #: (code, Pose, info): the code and the pose fitted jointly (core/spaces/pose.py); None:
    #: the pose is searched by fitting the code at each start's pose with ``fit``
    fit_pose: Callable | None = None
    #: the fit iterations at each start of that search (the rest follow at the best start)
    search_iterations: int = 0

    def check_latent(self, what: str) -> None:
        """Refuse ``what`` (e.g. "interpolation") for a space without latent codes."""
        if not self.latent:
            raise SDFReconError(f"{self.label} spaces have no latent code per shape (the model "
                                f"predicts points for each cloud), so {what} is not possible; "
                                "use a DeepSDF, IM-NET or ONet space.")

    def missing(self) -> list[str]:
        return [m for m in self.requires if importlib.util.find_spec(m) is None]

    def preset(self, name: str, **overrides):
        """Checked settings holding preset ``name``'s values, then ``overrides``."""
        return self.make_settings(name, **overrides)


REGISTRY: dict[str, SpaceModel] = {}


def register(model: SpaceModel) -> SpaceModel:
    REGISTRY[model.id] = model
    return model


def unregister(model_id: str) -> None:
    REGISTRY.pop(model_id, None)


def get(model_id: str) -> SpaceModel:
    try:
        return REGISTRY[model_id]
    except KeyError:
        raise SDFReconError(f"unknown shape-space model '{model_id}'; choose one of "
                            f"{', '.join(REGISTRY)}.") from None


def kind_of(path) -> str:
    """The model kind a space file declares (without building anything from it)."""
    from ..io import modelfile

    p = Path(path)
    meta, _ = modelfile.read(p, tensors=False)  # the weights are read once, by the model
    kind = meta.get("kind") if isinstance(meta, dict) else None
    if not isinstance(kind, str) or kind not in REGISTRY:
        known = ", ".join(REGISTRY)
        raise ModelFileError(f"{p.name} is not a shape space this version can read (kind "
                             f"{kind!r}; known: {known}). Train one with 'space train'.")
    return kind


def load(path, device: str = "cpu"):
    """Load any registered kind of space file; returns ``(model record, space)``."""
    from ..io.safeio import check_regular

    p = Path(path)
    if not os.path.exists(p):
        raise SDFReconError(f"no shape-space file at {p}. Train one with 'python -m "
                            "blender_sdf_recon space train DIR --out FILE'.")
    check_regular(p, "shape-space file", ModelFileError)
    model = get(kind_of(p))
    missing = model.missing()
    if missing:
        raise SDFReconError(f"{model.label} spaces need {', '.join(missing)}, which is not "
                            "installed in this Python.")
    return model, model.load(p, device)


def unit_grid(resolution: int, padding: float = 0.05):
    """The extraction grid over the unit sphere's cube, ``padding`` beyond it on every side."""
    import numpy as np

    from ..meshing.grid import make_grid

    r = 1.0 + padding
    return make_grid(np.array([[-r, -r, -r], [r, r, r]]), resolution, 0.0)


#: the share of the surface area below which a closed piece is a speck (see the Prior
#: method's ``min_piece``)
MIN_PIECE = 0.005


@dataclass
class InterpolationSettings:
    """What ``space interpolate`` and the panel's Interpolate take (one home for the defaults
    of both; the command line's options are generated from these fields)."""

    steps: int = spec(8, "Meshes, the endpoints included (in Blender, one per frame)", min=2,
                      max=1000, label="Steps")
    resolution: int = spec(128, "Extraction grid of each step", min=8, max=2048,
                           label="Resolution")
    min_piece: float = spec(MIN_PIECE, "Drop closed pieces smaller than this fraction of the "
                            "surface area, specks where the field grazes zero; 0 keeps every "
                            "piece", min=0.0, max=1.0, label="Smallest Piece", advanced=True)
    iterations: int = spec(400, "Code fitting steps for a cloud given as an endpoint", min=1,
                           max=1_000_000, label="Iterations", advanced=True)
    frame: str = spec("fit", "How a cloud given as an endpoint is placed in the space",
                      choices=[("fit", "Fit", "Its bounding box's centre at the origin, its "
                                "farthest point at the collection's radius"),
                               ("space", "Space", "As given: already in the space's frame")],
                      label="Frame", advanced=True)
    device: str = device_spec("Where the codes are fitted and the steps decoded")


@dataclass
class GenerationSettings:
    """What ``space generate`` and the panel's Generate take (as
    :class:`InterpolationSettings`)."""

    count: int = spec(16, "Shapes to draw from the space's generator", min=1, max=10_000,
                      label="Shapes")
    seed: int = seed_spec("The same space and seed draw the same shapes")
    resolution: int = spec(128, "Extraction grid of each shape (256 and 512 work through the "
                           "adaptive extraction)", min=8, max=2048, label="Resolution")
    min_piece: float = spec(MIN_PIECE, "Drop closed pieces smaller than this fraction of the "
                            "surface area; 0 keeps every piece", min=0.0, max=1.0,
                            label="Smallest Piece", advanced=True)
    device: str = device_spec("Where the shapes are decoded")


def mesh_of(model: SpaceModel, space, code, resolution: int = 128, progress=None,
            min_piece: float = MIN_PIECE):
    """The surface of latent ``code`` in the space's unit-sphere frame (adaptive extraction),
    without pieces smaller than ``min_piece`` of its area (0: every piece)."""
    from ..meshing.extract import extract_surface

    # a space may say how its field is best extracted (an occupancy field has no distance
    # to skip empty blocks by; see imnet.Space.extraction)
    hints = dict(getattr(space, "extraction", None) or {})
    mesh, _ = extract_surface(model.field(space, code, progress=progress),
                              unit_grid(resolution), adaptive=True, progress=progress, **hints)
    return mesh.drop_small_pieces(min_piece)[0]


for _name in BUILTIN:
    register(importlib.import_module(f"{__name__}.{_name}").MODEL)
