"""Regular sampling grids around a point cloud, and what they cost in memory."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from .errors import NoSurfaceError, ResourceError

#: cell counts are rounded up to a multiple of this, so coarse-to-fine extraction can halve the
#: block size down to one cell on every axis
CELL_MULTIPLE = 16


@dataclass(frozen=True)
class Grid:
    """Lattice points ``origin + spacing * (i, j, k)`` for ``0 <= i < shape[0]`` etc.

    Arrays over the grid use ``indexing="ij"``: axis 0 is x, axis 1 is y, axis 2 is z.
    """

    origin: tuple[float, float, float]
    spacing: float
    shape: tuple[int, int, int]

    @property
    def cells(self) -> tuple[int, int, int]:
        return tuple(s - 1 for s in self.shape)

    @property
    def num_points(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def axis(self, a: int) -> np.ndarray:
        return self.origin[a] + self.spacing * np.arange(self.shape[a], dtype=np.float64)

    def coords(self, idx: np.ndarray) -> np.ndarray:
        """World coordinates of integer lattice indices (M, 3)."""
        return np.asarray(self.origin) + self.spacing * np.asarray(idx, dtype=np.float64)

    def flat_coords(self, flat: np.ndarray) -> np.ndarray:
        return self.coords(np.column_stack(np.unravel_index(flat, self.shape)))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(self.origin, dtype=np.float64)
        return lo, lo + self.spacing * np.asarray(self.cells, dtype=np.float64)


def make_grid(points: np.ndarray, resolution: int, padding: float,
              multiple: int = CELL_MULTIPLE) -> Grid:
    """A grid around ``points`` with ``resolution`` cells along the longest padded side.

    Cubic voxels; the other sides get as many cells as they need, rounded up to ``multiple``,
    and the box is centred on the points' bounding box.
    """
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = hi - lo
    longest = float(extent.max())
    if not longest > 0:
        raise NoSurfaceError("all points are at the same position, so there is no surface to "
                             "reconstruct. Check that the file holds the right data.")
    resolution = int(resolution)
    pad = float(padding) * longest
    spacing = (longest + 2 * pad) / resolution
    cells = []
    for a in range(3):
        need = max(1, math.ceil((extent[a] + 2 * pad) / spacing - 1e-9))
        cells.append(int(math.ceil(need / multiple) * multiple))
    centre = 0.5 * (lo + hi)
    origin = centre - 0.5 * spacing * np.asarray(cells, dtype=np.float64)
    return Grid(tuple(float(v) for v in origin), float(spacing), tuple(c + 1 for c in cells))


#: the automatic resolution: voxels per typical point spacing (1 M points on the bunny, spacing
#: 1/718 of the padded box: 1024 cells, Open3D's depth 10)
AUTO_VOXELS_PER_SPACING = 1.4
#: grid cells are rounded up to a multiple of this by the automatic choice
AUTO_MULTIPLE = 32
#: a closed surface's area over its box's longest side squared (the bunny 2.36, a sphere
#: 3.14, a flat scan 1): the typical spacing before cleaning has measured it is
#: 1.1 sqrt(area / points)
AREA_PER_SIDE2 = 2.4


def auto_resolution(bounds: np.ndarray, n_points: int, settings, spacing: float | None = None
                    ) -> int:
    """The resolution ``settings.resolution == 0`` stands for: ``AUTO_VOXELS_PER_SPACING``
    cells per typical point ``spacing`` along the padded box's longest side (``spacing``
    guessed from the point count when not measured yet), within the method's
    ``auto_resolution`` range, then lowered until the whole job's estimate fits the memory
    limit and the free memory."""
    import copy

    from . import methods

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


def mesh_bytes(grid: Grid) -> int:
    """The extracted mesh: about two triangles per surface cell, a surface of ~6 n^(2/3)
    cells."""
    surface_cells = 6.0 * grid.num_points ** (2.0 / 3.0)
    return int(surface_cells * 2 * (3 * 8 + 3 * 8))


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
    from . import methods

    n = grid.num_points
    record = methods.REGISTRY.get(method)
    if record is not None and record.grid_memory is not None:
        return int(record.grid_memory(grid, adaptive, settings, points))
    per_point = 12 if adaptive else 14
    own = record.grid_bytes if record is not None else None
    if own is not None:
        per_point = own
    return int(n * per_point + mesh_bytes(grid))


#: bytes per input point the stages of a job hold at their peak, measured on 1 M points
#: (tests/test_memory.py keeps the estimate honest): the cleaned copy and the neighbour lists of
#: cleaning, the k-d tree and neighbour lists of the other steps
POINT_BYTES = 96
CLEAN_BYTES = 450
NORMALS_BYTES = 400
TREE_BYTES = 100


def estimate_job(n_points: int, grid: Grid, settings, points=None) -> dict[str, int]:
    """Bytes each stage of a reconstruction of ``n_points`` on ``grid`` needs at its peak
    (a conservative estimate): {"points": ..., "cleaning": ..., ...}; the job needs the
    points plus its largest other stage (:func:`job_total`). The method's own stages come from
    its record (``Method.memory``; default: the grid plus a k-d tree over the points)."""
    from . import methods

    n = int(n_points)
    stages = {"points": POINT_BYTES * n, "cleaning": CLEAN_BYTES * n}
    if settings.normals != "given":
        stages["normals"] = NORMALS_BYTES * n
        if settings.normals == "estimate":
            from .normals import HERMITE_MAX_POINTS, refine_resolution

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


#: bytes any job may hold beyond its stages' arrays, whatever its size: the peak of one
#: 300 k-point Poisson job (cleaning's stage) measured 145-166 MB from process to process, a
#: spread that does not grow with the points (cleaning alone 141.6 MB in three runs). numpy's
#: huge-page advice is the likely cause (it backs arrays of 4 MB or more with 2 MB pages; one
#: pair of runs measured 162 MB with it and 145 MB without), not a proven one
SLACK_BYTES = 32 * 1024**2


def job_total(stages: dict[str, int]) -> int:
    """The job's peak: the points, its largest other stage and :data:`SLACK_BYTES`."""
    others = [v for k, v in stages.items() if k != "points"]
    return stages.get("points", 0) + (max(others) if others else 0) + SLACK_BYTES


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


def available_memory() -> int | None:
    """Physical memory available now, in bytes (None where it cannot be read)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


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


def format_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1024 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} PB"
