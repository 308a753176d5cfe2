"""The reconstruction methods, as plug-ins.

A method is one module in this package that defines ``METHOD = Method(...)``: its id, label and
description, its settings dataclass (fields made with :func:`..spec.spec`; it becomes
``ReconstructionSettings.<id>``, the panel's ``scene.sdf_recon.<id>`` and the CLI's options),
the phases of its progress bar, its memory estimate, the Python modules it needs (``torch``), and
``prepare(job) -> Prepared``, which builds the field the extraction meshes. Everything that
lists methods (settings validation, the CLI, the panel and its properties, the memory guard,
the operators' polls, the record of a result) reads :data:`REGISTRY`, so adding a method is one
new module, one line in :data:`BUILTIN` and its tests. :func:`register` adds one at run time (a
script's own method, or a test's toy).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..errors import SDFReconError

#: the methods that ship, in the order the panel and the CLI list them (module names here)
BUILTIN = (
    "tangent",
    "neural",
    "occupancy",
    "poisson",
    "sap",
    "prior",
)

#: the common phases every run goes through around a method's own
COMMON_PHASES = ("cleaning", "normals", "evaluating grid", "meshing")


@dataclass
class Job:
    """What ``prepare`` gets: the cleaned cloud around its local origin, and the run."""

    points: Any  #: (N, 3) float64, local coordinates (world minus ``origin``)
    normals: Any  #: (N, 3) unit normals, or None for a method that needs none
    grid: Any  #: the extraction grid (local coordinates)
    settings: Any  #: the whole ReconstructionSettings (``settings.<id>`` is the method's own)
    progress: Any
    origin: Any  #: (3,) float64 local origin
    #: (N,) mean distance of each point to its 8 nearest others, from cleaning, or None
    mean_neighbour_distance: Any = None


@dataclass
class Prepared:
    """What ``prepare`` returns."""

    #: (n, 3) float64 local points -> ((n,) float32 signed distance, (n,) bool "trusted" mask or
    #: None); untrusted values only give the inside/outside sign, no surface is made there
    field: Callable
    stats: dict = field(default_factory=dict)  #: merged into the result's stats
    timings: dict = field(default_factory=dict)  #: seconds per phase, merged into timings
    post: Callable | None = None  #: mesh -> (mesh, faces removed), run after extraction
    model_path: str | None = None  #: a file the method saved (a trained decoder)
    model: Any = None  #: the trained model, for re-meshing without a file
    #: the grid to extract on instead of the one made before ``prepare`` (a fit that finds
    #: where the surface is: the Prior's pose); the same resolution, so the same memory
    grid: Any = None


@dataclass(frozen=True)
class Method:
    id: str
    label: str
    description: str
    #: (Job) -> Prepared
    prepare: Callable
    #: the settings dataclass (``spec`` fields), or None for a method without settings
    settings: type | None = None
    #: share of each phase of a run, the common ones included, for one overall progress bar
    phases: dict = field(default_factory=dict)
    #: bytes per grid lattice point the method's field needs at its peak; None: the
    #: extraction's own (12 adaptive, 14 dense)
    grid_bytes: int | None = None
    #: the range the automatic resolution (``resolution`` 0) is chosen in: the method's cost
    #: per lattice point decides the top (a network evaluates every one it visits)
    auto_resolution: tuple = (128, 256)
    #: (grid, adaptive, settings, points) -> peak bytes of the field and the extraction on the
    #: grid, for a method whose cost is not a fixed number of bytes a lattice point (Poisson's
    #: sparse solver); settings and points may be None (the panel's estimate has no points)
    grid_memory: Callable | None = None
    #: (n_points, grid_bytes, settings) -> {stage: bytes} for the method's own stages (the grid
    #: included); None: the grid plus a k-d tree over the points
    memory: Callable | None = None
    #: Python modules the method imports (the panel and operators check them)
    requires: tuple = ()
    #: whether the method needs normals (False: positions suffice; given ones are used)
    needs_normals: bool = True
    #: settings fields that only mean something with this method (files it reads or writes):
    #: the CLI refuses them with another method rather than ignoring them
    exclusive: tuple = ()
    #: (settings) -> None: raise SDFReconError for settings this method cannot run with (run
    #: by ``settings.validate`` when the method is the chosen one)
    check: Callable | None = None
    #: (points, settings, origin) -> Grid: the extraction grid, for a method whose surface may leave
    #: the points' bounding box (a learned prior completing a partial scan); None: the box of
    #: the points plus ``settings.padding``
    grid: Callable | None = None
    #: named presets of the method's settings ({name: {field: value}}), with a ``preset``
    #: field in the settings; editing a value in the panel switches to "custom"
    presets: dict = field(default_factory=dict)
    #: what a "no surface found" says for this method instead of the extraction's own advice
    #: (normals and padding), where that advice would mislead (a learned field that never
    #: reaches its level)
    no_surface: str | None = None

    def missing(self) -> list[str]:
        """The required modules that cannot be imported here."""
        return [m for m in self.requires if importlib.util.find_spec(m) is None]


#: id -> Method, in listing order
REGISTRY: dict[str, Method] = {}
#: [(id, label, description)] of every method: the ``method`` setting's choices (one live list,
#: so a method registered later is a valid choice everywhere)
CHOICES: list[tuple[str, str, str]] = []


#: names a method id cannot take: the common settings' fields and methods, and the panel's
#: own properties beside the method groups (``ui/properties.py``)
RESERVED = {"method", "resolution", "padding", "adaptive", "normals", "remove_outliers", "colour",
            "normal_neighbors", "seed", "max_memory_gb", "group", "to_dict", "to_json",
            "from_dict", "points_object", "reference_object", "show_advanced",
            "hide_older_results", "reference_kind", "sphere_center", "sphere_radius",
            "reference_file",
            "tau_percent", "metric_samples", "emd_samples", "figure_path", "figure_engine",
            "figure_cell_size", "figure_colours", "remesh_resolution", "space_collection",
            "space_file",
            "space_model", "space_preset", "space_epochs", "interp_from", "interp_to",
            "interp_steps", "interp_resolution"}


def _options(method: Method) -> dict[str, str]:
    """{command-line option: field} of a method's settings."""
    from dataclasses import fields as dc_fields

    from ..spec import option

    if method.settings is None:
        return {}
    return {option(f.name, f.metadata): f.name for f in dc_fields(method.settings)}


def register(method: Method, check_options: bool = True) -> Method:
    """Add ``method`` (or replace the one with its id). Refused (ValueError): an id that is
    not an identifier or clashes with a common setting or the panel's own properties, and
    settings whose command-line options another method already has (give the field a
    ``cli=`` name). The built-in methods skip the option check while the package loads (the
    settings module is not complete yet); tests/core/methods/test_registry.py checks them."""
    if not method.id.isidentifier():
        raise ValueError(f"method id {method.id!r} must be a Python identifier")
    if method.id in RESERVED or method.id.startswith("_"):
        raise ValueError(f"method id {method.id!r} is reserved")
    if check_options:
        _check_options(method)
    REGISTRY[method.id] = method
    CHOICES[:] = [(m.id, m.label, m.description) for m in REGISTRY.values()]
    return method


#: the command-line options of the settings every method shares (settings.py adds them when it
#: loads: it builds on this registry, so the registry cannot ask it) and of the CLI itself
TAKEN_OPTIONS: set[str] = {"--out", "-o", "--blend", "--json", "--quiet", "-q",
                           "--estimate-normals", "--repair-normals", "--help", "-h"}


def _check_options(method: Method) -> None:
    taken = set(TAKEN_OPTIONS)
    for other in REGISTRY.values():
        if other.id != method.id:
            taken |= set(_options(other))
    clash = sorted(set(_options(method)) & taken)
    if clash:
        raise ValueError(f"method {method.id!r}: the options {', '.join(clash)} are taken; "
                         "give those fields a cli= name of their own")


def unregister(method_id: str) -> None:
    REGISTRY.pop(method_id, None)
    CHOICES[:] = [(m.id, m.label, m.description) for m in REGISTRY.values()]


def get(method_id: str) -> Method:
    try:
        return REGISTRY[method_id]
    except KeyError:
        raise SDFReconError(f"unknown method '{method_id}'; choose one of "
                            f"{', '.join(REGISTRY)}.") from None


def groups() -> dict[str, type]:
    """{method id: settings dataclass} of the methods that have settings."""
    return {m.id: m.settings for m in REGISTRY.values() if m.settings is not None}


for _name in BUILTIN:
    register(importlib.import_module(f"{__name__}.{_name}").METHOD, check_options=False)
