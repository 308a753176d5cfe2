"""Regular sampling grids around a point cloud, and what they cost in memory."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..errors import NoSurfaceError

#: the empty margin around the points, a fraction of their box's longest side, when nothing
#: chooses one (the reconstruction's default padding)
DEFAULT_PADDING = 0.1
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


#: the automatic resolution: voxels per typical point spacing (chosen so that 1 M points on the
#: bunny get 1024 cells, Open3D's depth 10; docs/benchmarks.md, *Measurements quoted in the code*)
AUTO_VOXELS_PER_SPACING = 1.4
#: grid cells are rounded up to a multiple of this by the automatic choice
AUTO_MULTIPLE = 32
#: a closed surface's area over its box's longest side squared (a sphere pi, a flat scan 1,
#: the bunny near this value: docs/benchmarks.md, *Measurements quoted in the code*): the
#: typical spacing before cleaning has measured it is 1.1 sqrt(area / points)
AREA_PER_SIDE2 = 2.4


def mesh_bytes(grid: Grid) -> int:
    """The extracted mesh: about two triangles per surface cell, a surface of ~6 n^(2/3)
    cells."""
    surface_cells = 6.0 * grid.num_points ** (2.0 / 3.0)
    return int(surface_cells * 2 * (3 * 8 + 3 * 8))


#: bytes per input point the stages of a job hold at their peak, measured on 1 M points
#: (tests/core/meshing/test_memory.py keeps the estimate honest): the cleaned copy and the
#: neighbour lists of cleaning, the k-d tree and neighbour lists of the other steps
POINT_BYTES = 96
CLEAN_BYTES = 450
NORMALS_BYTES = 400
TREE_BYTES = 100


#: bytes any job may hold beyond its stages' arrays, whatever its size: the peak of one
#: Poisson job (cleaning's stage) moves by about this much from process to process, a spread
#: that does not grow with the points. numpy's huge-page advice is the likely cause (it backs
#: arrays of 4 MB or more with 2 MB pages; a pair of runs with and without it differed by
#: about the spread), not a proven one (docs/benchmarks.md, *Measurements quoted in the code*)
SLACK_BYTES = 32 * 1024**2


def job_total(stages: dict[str, int]) -> int:
    """The job's peak: the points, its largest other stage and :data:`SLACK_BYTES`."""
    others = [v for k, v in stages.items() if k != "points"]
    return stages.get("points", 0) + (max(others) if others else 0) + SLACK_BYTES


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


def format_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1024 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} PB"
