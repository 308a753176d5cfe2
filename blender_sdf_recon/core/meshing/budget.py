"""The job budget: the automatic resolution and what a whole reconstruction costs in memory,
from the method registry (each method's range, its field's bytes, its own stages). Apart
from :mod:`.grid`, which knows nothing of methods, so that nothing below the plug-ins asks
the registry (the constants per point stay in :mod:`.grid`, where the plug-ins' own
estimates read them)."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ResourceError
from .grid import (
    AREA_PER_SIDE2,
    AUTO_MULTIPLE,
    AUTO_VOXELS_PER_SPACING,
    CLEAN_BYTES,
    NORMALS_BYTES,
    POINT_BYTES,
    TREE_BYTES,
    Grid,
    available_memory,
    format_bytes,
    job_total,
    make_grid,
    mesh_bytes,
)


def auto_resolution(bounds: np.ndarray, n_points: int, settings, spacing: float | None = None
                    ) -> int:
    """The resolution ``settings.resolution == 0`` stands for: ``AUTO_VOXELS_PER_SPACING``
    cells per typical point ``spacing`` along the padded box's longest side (``spacing``
    guessed from the point count when not measured yet), within the method's
    ``auto_resolution`` range, then lowered until the whole job's estimate fits the memory
    limit and the free memory."""
    import copy

    from .. import methods

    bounds = np.asarray(bounds, dtype=np.float64)
    longest = float((bounds.max(axis=0) - bounds.min(axis=0)).max())
    n = max(1, int(n_points))
    if not longest > 0:
        return methods.get(settings.method).auto_resolution[0]
    if spacing is None or not spacing > 0:
        spacing = 1.1 * math.sqrt(AREA_PER_SIDE2 * longest**2 / n)
    lo, hi = methods.get(settings.method).auto_resolution
    side = longest * (1 + 2 * float(settings.padding))
    res = math.ceil(AUTO_VOXELS_PER_SPACING * side / spacing / AUTO_MULTIPLE) * AUTO_MULTIPLE
    res = int(min(hi, max(lo, res)))
    trial = copy.copy(settings)
    limit = settings.max_memory_gb * 1024**3
    avail = available_memory()
    while res > lo:
        trial.resolution = res
        need = job_total(estimate_job(n, make_grid(bounds, res, settings.padding), trial))
        if need <= limit and (avail is None or need <= 0.9 * avail):
            break
        res = max(lo, int(res * 0.85) // AUTO_MULTIPLE * AUTO_MULTIPLE)
    return res


def resolved(settings, bounds: np.ndarray, n_points: int, spacing: float | None = None):
    """``settings`` itself when its resolution is fixed, else a shallow copy with the
    automatic resolution filled in (see :func:`auto_resolution`)."""
    import copy

    if settings.resolution:
        return settings
    out = copy.copy(settings)
    out.resolution = auto_resolution(bounds, n_points, settings, spacing)
    return out


def estimate_memory(grid: Grid, adaptive: bool, method: str = "tangent", settings=None,
                    points=None) -> int:
    """Bytes a reconstruction on ``grid`` needs at its peak (a conservative estimate).

    Dense: float32 field + validity + region labels + cube mask per lattice point. Adaptive: the
    field, its rough first fill, an "evaluated" flag, the cube mask and a per-level visited
    flag. A method whose field holds the whole lattice says how many bytes per lattice point
    it needs (``Method.grid_bytes``: SAP's optimisation, 96), or a method computes its own
    (``Method.grid_memory``: Poisson's dense or sparse solve). Plus the mesh, about two
    triangles per surface cell.
    """
    from .. import methods

    n = grid.num_points
    record = methods.REGISTRY.get(method)
    if record is not None and record.grid_memory is not None:
        return int(record.grid_memory(grid, adaptive, settings, points))
    per_point = 12 if adaptive else 14
    own = record.grid_bytes if record is not None else None
    if own is not None:
        per_point = own
    return int(n * per_point + mesh_bytes(grid))


def estimate_job(n_points: int, grid: Grid, settings, points=None) -> dict[str, int]:
    """Bytes each stage of a reconstruction of ``n_points`` on ``grid`` needs at its peak
    (a conservative estimate): {"points": ..., "cleaning": ..., ...}; the job needs the
    points plus its largest other stage (:func:`job_total`). The method's own stages come from
    its record (``Method.memory``; default: the grid plus a k-d tree over the points)."""
    from .. import methods

    n = int(n_points)
    stages = {"points": POINT_BYTES * n, "cleaning": CLEAN_BYTES * n}
    if settings.normals != "given":
        stages["normals"] = NORMALS_BYTES * n
        if settings.normals == "estimate":
            from ..cloud.normals import HERMITE_MAX_POINTS, refine_resolution

            res = refine_resolution(n) + 1
            stages["normals"] += 96 * res**3
            if n <= HERMITE_MAX_POINTS:
                stages["normals"] += 2 * 8 * (4 * n + 4) ** 2
    method = methods.get(settings.method)
    grid_bytes = estimate_memory(grid, settings.adaptive, method.id, settings, points)
    if method.memory is not None:
        stages.update(method.memory(n, grid_bytes, settings))
    else:
        stages["grid"] = grid_bytes + TREE_BYTES * n
    return stages


def check_job(n_points: int, grid: Grid, settings, points=None) -> int:
    """Raise :class:`ResourceError` when the whole job (points, cleaning, normals, samples,
    grid: :func:`estimate_job`) would not fit the memory limit or the free memory; return
    the estimate in bytes."""
    stages = estimate_job(n_points, grid, settings, points)
    need = job_total(stages)
    limit = settings.max_memory_gb * 1024**3
    avail = available_memory()
    worst = max((k for k in stages if k != "points"), key=stages.get)
    detail = ", ".join(f"{k} {format_bytes(v)}" for k, v in stages.items())
    shape = "x".join(str(s - 1) for s in grid.shape)
    hint = {"grid": "Lower the resolution", "training samples": "Lower Samples per Point",
            "cleaning": "Thin the cloud", "normals": "Give the cloud normals"}.get(worst,
                                                                                 "Lower it")
    if need > limit:
        raise ResourceError(f"this job ({n_points:,} points, a {shape} grid) needs about "
                            f"{format_bytes(need)} of memory ({detail}), more than the limit of "
                            f"{format_bytes(limit)}. {hint} (the largest part is {worst}), or "
                            "raise the memory limit in the advanced settings.")
    if avail is not None and need > 0.9 * avail:
        raise ResourceError(f"this job ({n_points:,} points, a {shape} grid) needs about "
                            f"{format_bytes(need)} of memory ({detail}) but only "
                            f"{format_bytes(avail)} is free. {hint} (the largest part is "
                            f"{worst}).")
    return need


def check_memory(grid: Grid, adaptive: bool, limit_gb: float, method: str = "tangent") -> int:
    """Raise :class:`ResourceError` if the grid would not fit; return the estimate in bytes."""
    need = estimate_memory(grid, adaptive, method)
    limit = limit_gb * 1024**3
    avail = available_memory()
    shape = "x".join(str(s - 1) for s in grid.shape)
    if need > limit:
        raise ResourceError(f"a {shape} grid needs about {format_bytes(need)} of memory, more than "
                            f"the limit of {format_bytes(limit)}. Lower the resolution "
                            "(or raise the memory limit in the advanced settings).")
    if avail is not None and need > 0.9 * avail:
        raise ResourceError(f"a {shape} grid needs about {format_bytes(need)} of memory but only "
                            f"{format_bytes(avail)} is available. Lower the resolution.")
    return need
