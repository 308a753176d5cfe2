"""From a scalar field to a triangle mesh: dense or coarse-to-fine sampling, then marching cubes.

A *field* is a callable ``field(points) -> (values, valid)`` taking world points (M, 3) float64
and returning float32 values (negative inside, positive outside; the surface is the zero level)
and either ``None`` or a boolean array saying where the value can be trusted. Faces are only made
in grid cubes whose eight corners are all trusted, and untrusted regions take the sign of the
region they lie in (outside when connected to the grid boundary, else the sign of the trusted
values around them).

Adaptive extraction (the multiresolution idea of Occupancy Networks) evaluates the field on a
coarse lattice, keeps the blocks that may hold surface (a sign change among the corners, or a
corner value smaller than the block diagonal: an SDF cannot change sign closer than that),
follows the surface into face-adjacent blocks, halves the blocks and repeats down to single
cells. Marching cubes then runs on the fine grid with a mask of the surface cells, whose corners
are all exact, so the mesh is the one dense sampling gives wherever the surface was found.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import NoSurfaceError
from ..progress import Progress, ensure
from .grid import Grid
from .mesh import Mesh

# the 8 corners of a cube, as offsets
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)
_FACE_NEIGHBOURS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                            dtype=np.int64)


@dataclass
class ExtractionStats:
    evaluations: int = 0
    dense_points: int = 0
    levels: int = 0
    seconds_field: float = 0.0
    seconds_mc: float = 0.0

    def as_dict(self) -> dict:
        return {"evaluations": self.evaluations, "dense_points": self.dense_points,
                "levels": self.levels, "seconds_field": round(self.seconds_field, 4),
                "seconds_marching_cubes": round(self.seconds_mc, 4)}


class _Evaluator:
    """Evaluates the field at lattice indices in bounded chunks, counting and timing."""

    def __init__(self, field, grid: Grid, stats: ExtractionStats, progress: Progress,
                 chunk: int):
        self.field, self.grid, self.stats, self.progress = field, grid, stats, progress
        self.chunk = chunk

    def __call__(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        values = np.empty(len(flat), dtype=np.float32)
        valid = None
        t0 = time.perf_counter()
        for start in range(0, len(flat), self.chunk):
            self.progress.check()
            part = flat[start:start + self.chunk]
            v, ok = self.field(self.grid.flat_coords(part))
            values[start:start + len(part)] = v
            if ok is not None:
                if valid is None:
                    valid = np.ones(len(flat), dtype=bool)
                valid[start:start + len(part)] = ok
        self.stats.evaluations += len(flat)
        self.stats.seconds_field += time.perf_counter() - t0
        return values, valid


def region_signs(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Give untrusted lattice points the sign of their region, in place; returns ``values``.

    Connected untrusted regions (6-connectivity) touching the lattice boundary are outside (+);
    an enclosed region takes the majority sign of the trusted points next to it.
    """
    from scipy import ndimage

    invalid = ~valid
    if not invalid.any():
        return values
    labels, count = ndimage.label(invalid)
    outside = np.zeros(count + 1, dtype=bool)
    for face in (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0],
                 labels[:, :, -1]):
        outside[np.unique(face)] = True
    sign = np.ones(count + 1, dtype=np.float32)
    enclosed = np.nonzero(~outside[1:])[0] + 1
    if len(enclosed):
        # majority vote of the trusted neighbours of each enclosed region
        votes = np.zeros(count + 1)
        for axis in range(3):
            for shift in (1, -1):
                nb_label = np.roll(labels, shift, axis=axis)
                touch = valid & (nb_label > 0)
                np.add.at(votes, nb_label[touch], np.sign(values[touch]))
        sign[enclosed] = np.where(votes[enclosed] > 0, 1.0, -1.0)
    sign[0] = 1.0
    region = labels > 0
    values[region] = np.abs(values[region]) * sign[labels[region]]
    return values


def _marching_cubes(volume: np.ndarray, grid: Grid, cube_mask: np.ndarray | None) -> Mesh:
    """Marching cubes at level 0; ``cube_mask[i, j, k]`` enables the cube whose lowest corner is
    (i, j, k). Faces are wound so normals point to increasing values (outward for an SDF)."""
    from skimage.measure import marching_cubes

    mask = None
    if cube_mask is not None:
        if not cube_mask.any():
            raise NoSurfaceError("no surface found: the field has no zero crossing in the trusted "
                                 "region of the grid.")
        # scikit-image tests the mask at the cube's highest corner
        mask = np.zeros(volume.shape, dtype=bool)
        mask[1:, 1:, 1:] = cube_mask
    lo, hi = float(volume.min()), float(volume.max())
    if not (lo < 0.0 < hi):
        raise NoSurfaceError("no surface found: the field does not change sign inside the grid "
                             f"(it ranges from {lo:.3g} to {hi:.3g}). Check the normals' "
                             "orientation, or add padding.")
    try:
        verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(grid.spacing,) * 3,
                                            gradient_direction="descent", mask=mask)
    except RuntimeError:
        raise NoSurfaceError("no surface found at the zero level of the field.") from None
    verts = verts.astype(np.float64) + np.asarray(grid.origin)
    return Mesh(verts, faces.astype(np.int64))


def extract_dense(field, grid: Grid, progress: Progress | None = None, chunk: int = 1 << 18,
                  phase: str = "evaluating grid") -> tuple[Mesh, ExtractionStats]:
    """Evaluate every lattice point, then marching cubes."""
    progress = ensure(progress)
    stats = ExtractionStats(dense_points=grid.num_points, levels=1)
    n = grid.num_points
    values = np.empty(n, dtype=np.float32)
    valid = None
    evaluate = _Evaluator(field, grid, stats, progress, chunk)
    step = max(chunk, n // 50)
    for start in range(0, n, step):
        flat = np.arange(start, min(n, start + step), dtype=np.int64)
        v, ok = evaluate(flat)
        values[start:start + len(flat)] = v
        if ok is not None:
            if valid is None:
                valid = np.ones(n, dtype=bool)
            valid[start:start + len(flat)] = ok
        progress.update(phase, (start + len(flat)) / n)
    volume = values.reshape(grid.shape)
    cube_mask = None
    if valid is not None:
        valid = valid.reshape(grid.shape)
        region_signs(volume, valid)
        cube_mask = valid[:-1, :-1, :-1].copy()
        for off in _CORNERS[1:]:
            cube_mask &= valid[off[0]:valid.shape[0] - 1 + off[0],
                               off[1]:valid.shape[1] - 1 + off[1],
                               off[2]:valid.shape[2] - 1 + off[2]]
    progress.update("meshing", 0.0)
    t0 = time.perf_counter()
    mesh = _marching_cubes(volume, grid, cube_mask)
    stats.seconds_mc = time.perf_counter() - t0
    return mesh, stats


def _coarse_stride(grid: Grid, coarse_cells: int) -> int:
    cells = np.asarray(grid.cells)
    stride = 1
    while (cells % (stride * 2) == 0).all() and cells.max() // (stride * 2) >= coarse_cells:
        stride *= 2
    return stride


def extract_adaptive(field, grid: Grid, progress: Progress | None = None, chunk: int = 1 << 18,
                     coarse_cells: int = 16, margin: float = 0.5,
                     phase: str = "evaluating grid") -> tuple[Mesh, ExtractionStats]:
    """Coarse-to-fine extraction (see the module docstring); same mesh as :func:`extract_dense`
    wherever the surface is reached from the coarse level.

    ``margin``: a block is refined when a corner value is within ``margin`` block diagonals of
    zero; 0.5 is exact for a true distance field (every point of a block is within half a
    diagonal of its nearest corner), and surface tracking catches what a looser field hides.
    """
    progress = ensure(progress)
    stats = ExtractionStats(dense_points=grid.num_points)
    shape = np.asarray(grid.shape, dtype=np.int64)
    stride = _coarse_stride(grid, coarse_cells)
    if stride == 1:
        return extract_dense(field, grid, progress, chunk, phase)
    evaluate = _Evaluator(field, grid, stats, progress, chunk)
    # flat index = dot(ijk, steps)
    steps = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    corner_steps = _CORNERS @ steps  # (8,) flat offsets of a unit cube's corners

    volume = np.empty(grid.shape, dtype=np.float32)
    vol = volume.reshape(-1)
    evaluated = np.zeros(grid.num_points, dtype=bool)
    valid_all = np.ones(grid.num_points, dtype=bool)

    # level 0: the coarse lattice
    ax = [np.arange(0, shape[a], stride) for a in range(3)]
    coarse_shape = tuple(len(a) for a in ax)
    flat0 = (ax[0][:, None, None] * steps[0] + ax[1][None, :, None] * steps[1]
             + ax[2][None, None, :]).ravel()
    values, valid = evaluate(flat0)
    coarse_values = values.reshape(coarse_shape)
    if valid is not None:
        region_signs(coarse_values, valid.reshape(coarse_shape))
        valid_all[flat0] = valid
    # a rough volume everywhere (each fine point takes a corner of its coarse block); the mesh
    # only ever uses exactly evaluated points, this just keeps the array well defined
    rough = coarse_values
    for a in range(3):
        rough = np.repeat(rough, stride, axis=a)
    volume[...] = rough[:shape[0], :shape[1], :shape[2]]
    del rough
    vol[flat0] = coarse_values.ravel()
    evaluated[flat0] = True

    def corners_of(base: np.ndarray, s: int) -> np.ndarray:
        return base[:, None] + corner_steps[None, :] * s

    def ensure_evaluated(base: np.ndarray, s: int) -> None:
        corners = corners_of(base, s).ravel()
        todo = np.unique(corners[~evaluated[corners]])
        if len(todo):
            v, ok = evaluate(todo)
            evaluated[todo] = True
            if ok is not None:
                valid_all[todo] = ok
                # untrusted points keep the region sign that the rough volume has there
                bad = ~ok
                v[bad] = np.abs(v[bad]) * np.where(vol[todo[bad]] >= 0, 1.0, -1.0)
            vol[todo] = v

    def criterion(base: np.ndarray, s: int) -> np.ndarray:
        corners = corners_of(base, s)
        v = vol[corners]
        ok = valid_all[corners]
        big = np.float32(np.inf)
        vmin = np.where(ok, v, big).min(axis=1)
        vmax = np.where(ok, v, -big).max(axis=1)
        change = ((vmin <= 0) & (vmax > 0)) | ((vmin < 0) & (vmax >= 0))
        if s == 1:
            # a fine cube makes faces only if all its corners are trusted
            return change & ok.all(axis=1)
        near = np.abs(v).min(axis=1) < margin * s * grid.spacing * np.sqrt(3.0)
        return change | near

    def track(ijk: np.ndarray, s: int) -> np.ndarray:
        """Grow ``ijk`` (active blocks at stride s, as block indices) into face neighbours that
        also pass the criterion, until no new block joins."""
        nblocks = (shape - 1) // s
        bsteps = np.array([nblocks[1] * nblocks[2], nblocks[2], 1], dtype=np.int64)
        seen = np.zeros(int(np.prod(nblocks)), dtype=bool)
        seen[ijk @ bsteps] = True
        frontier = ijk
        found = [ijk]
        while len(frontier):
            progress.check()
            cand = (frontier[:, None, :] + _FACE_NEIGHBOURS[None, :, :]).reshape(-1, 3)
            cand = cand[((cand >= 0) & (cand < nblocks)).all(axis=1)]
            cflat = cand @ bsteps
            fresh = ~seen[cflat]
            cand, cflat = cand[fresh], cflat[fresh]
            if not len(cand):
                break
            cflat, first = np.unique(cflat, return_index=True)
            cand = cand[first]
            seen[cflat] = True
            base = (cand * s) @ steps
            ensure_evaluated(base, s)
            frontier = cand[criterion(base, s)]
            found.append(frontier)
        return np.concatenate(found)

    nb = (shape - 1) // stride
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), axis=-1)
    ijk = ijk.reshape(-1, 3).astype(np.int64)
    ijk = ijk[criterion((ijk * stride) @ steps, stride)]
    s = stride
    levels = 1
    total_levels = int(np.log2(stride)) + 1
    while True:
        if len(ijk):
            ijk = track(ijk, s)
        progress.update(phase, levels / total_levels,
                        detail=f"level {levels} of {total_levels}, {stats.evaluations:,} "
                               "evaluations")
        if s == 1 or not len(ijk):
            break
        t = s // 2
        ijk = (ijk[:, None, :] * 2 + _CORNERS[None, :, :]).reshape(-1, 3)
        base = (ijk * t) @ steps
        ensure_evaluated(base, t)
        ijk = ijk[criterion(base, t)]
        s = t
        levels += 1
    stats.levels = levels
    if not len(ijk) or s != 1:
        raise NoSurfaceError("no surface found: the field has no zero crossing inside the grid. "
                             "Check the normals' orientation, or add padding.")
    cube_mask = np.zeros(tuple(shape - 1), dtype=bool)
    cube_mask[tuple(ijk.T)] = True
    progress.update("meshing", 0.0)
    t0 = time.perf_counter()
    mesh = _marching_cubes(volume, grid, cube_mask)
    stats.seconds_mc = time.perf_counter() - t0
    return mesh, stats


def extract_volume(volume: np.ndarray, grid: Grid, progress: Progress | None = None
                   ) -> tuple[Mesh, ExtractionStats]:
    """A field already known on every lattice point (a spectral solve): mask the cubes that
    change sign and run the same marching cubes."""
    progress = ensure(progress)
    stats = ExtractionStats(dense_points=grid.num_points, levels=1)
    neg = volume < 0
    cube_neg = np.zeros(tuple(s - 1 for s in volume.shape), dtype=np.uint8)
    for off in _CORNERS:
        cube_neg += neg[off[0]:volume.shape[0] - 1 + off[0], off[1]:volume.shape[1] - 1 + off[1],
                        off[2]:volume.shape[2] - 1 + off[2]]
    cube_mask = (cube_neg > 0) & (cube_neg < 8)
    progress.update("meshing", 0.0)
    t0 = time.perf_counter()
    mesh = _marching_cubes(volume, grid, cube_mask)
    stats.seconds_mc = time.perf_counter() - t0
    return mesh, stats


def extract_surface(field, grid: Grid, adaptive: bool = True, progress: Progress | None = None,
                    **kwargs) -> tuple[Mesh, ExtractionStats]:
    """Dispatch to :func:`extract_adaptive` or :func:`extract_dense`; a field that already
    holds its values on this grid's lattice (``field.lattice_values(grid)``) skips evaluation."""
    own = getattr(field, "extract", None)
    if own is not None:  # a field that meshes itself (the sparse Poisson solve's blocks)
        return own(grid, progress)
    lattice = getattr(field, "lattice_values", None)
    volume = lattice(grid) if lattice is not None else None
    if volume is not None:
        return extract_volume(volume, grid, progress)
    if adaptive:
        return extract_adaptive(field, grid, progress, **kwargs)
    return extract_dense(field, grid, progress, **kwargs)
