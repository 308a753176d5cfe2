"""Spectral Poisson on a narrow band of blocks: memory that follows the surface.

The dense solver (:mod:`.poisson`) holds the whole lattice, about 96 bytes a lattice point, so a
1024^3 grid would need ~100 GB. This one splits the same indicator into two parts:

* a **coarse** part: the dense spectral solve on a grid ``r`` times coarser (spacing H = r h)
  with a wider Gaussian (``COARSE_SIGMA`` coarse voxels), interpolated to the fine lattice by
  tricubic B-splines. Its spectrum is (nearly) zero beyond the coarse Nyquist frequency, so it
  interpolates almost exactly and carries every far-reaching (low-frequency) part of the field;
* a **local** part: the rest, solved block by block. In the Fourier domain it is the dense
  solve's multiplier minus the coarse one's, ``-i w/|w|^2 (g_f(w) - g_c(w) T_H(w)/T_h(w))``
  (``g``: the two Gaussians, ``T``: the trilinear splat's transfer functions at the two
  spacings). That kernel falls off like a Gaussian of the coarse width away from each point
  (a wide and a narrow Gaussian blur of 1/r agree beyond a few widths), so each block is solved
  alone in a periodic box padded by a margin of ``MARGIN_SIGMAS`` coarse widths, from the points
  within that box only.

Only blocks within a few voxels of a point, or where the coarse surface passes (where Poisson
closes a hole), are solved and kept. The Gaussian of the solve moves the surface off the points
by an amount that follows the curvature; :func:`fit_blocks` then pulls it back onto dense
points (``poisson.fit``: a local iso level from the points' own residuals). Each block is
meshed by marching cubes on its own lattice, whose last planes are taken from the neighbouring
block so that shared vertices are computed from the same values, and the blocks' vertices are
welded. tests/core/fields/test_sparse_poisson.py checks the field against the dense solve on
grids where both fit.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from ..meshing.grid import AUTO_VOXELS_PER_SPACING, Grid
from ..meshing.mesh import Mesh
from ..progress import ensure

#: cells per block side (a multiple of every coarsening ratio used)
BLOCK = 32
#: the coarse level's Gaussian, in coarse voxels
COARSE_SIGMA = 1.0
#: the margin around a block, in coarse Gaussian widths (tests check the error it leaves)
MARGIN_SIGMAS = 2.0
#: grids up to this many cells a side are solved densely: the automatic resolution's floor
#: for Poisson, where sparse clouds are; the dense solve there is the one bench/sweep_bench.py
#: measured (at 256 cells the sparse solve scored worse than 128 on a sparse rounded box, the
#: dense one better: where points are far apart, the field between them depends on the
#: periodic domain, which the two solvers size differently; docs/benchmarks.md, *Sparse clouds*)
DENSE_CELLS = 192
#: the coarse grid's cells along its longest side stay at or under this: a finer coarse grid
#: means a narrower margin per block (2 coarse widths) but a larger dense solve; on a dense
#: scan, ratio 4 spent far less time in the blocks than ratio 8 did (docs/benchmarks.md,
#: *Measurements quoted in the code*)
COARSE_CELLS = 256
#: coarse cells added to the coarse grid's periodic domain (the dense solve adds 4 fine
#: cells): where Poisson closes a hole, the surface depends on how near the shape's periodic
#: images are, so the two solvers' closing surfaces differ by about a voxel there unless their
#: domains match (tests/core/fields/test_sparse_poisson.py matches them)
COARSE_PAD = 8
#: points splatted at once onto the coarse grid (their (N, 8) indices and weights: 128 MB)
SPLAT_CHUNK = 1 << 20
#: bytes per point the sparse solve holds beside the job's own copy (cell keys and their
#: sort, the points' lattice coordinates, weighted normals and areas in cell order, the
#: fit's values, gradients and residuals; the areas' neighbour query is the k-d tree's stage)
POINT_BYTES = 134
#: voxels per side of the cells the points are sorted by (divides BLOCK): a padded box's points
#: are read from the cells it overlaps
CELL = 8
#: threads solving blocks at once (at most the CPU count)
THREADS = 4
#: a block is solved when a point lies within this many fine voxels of it
POINT_REACH = 4
#: the fit to the points (``poisson.fit``): the largest distance, in fine voxels, one point's
#: residual may move the surface (the residuals of a dense cloud are the Gaussian's bias, a
#: small fraction of a voxel, and the clamp sits below their 99th percentile (docs/benchmarks.md,
#: *Dense scans*, "How the fit was set"); larger ones sit where Poisson closes a hole, and
#: pulling the closing surface onto the hole's rim folds it)
FIT_CLAMP = 0.2
#: the 8-neighbour areas (pi r^2, r the mean distance to 8 neighbours) sum to about this many
#: times the surface's area for a uniform random sample (E[r] = 1.97 / sqrt(pi density)):
#: it sets the weight density a point of a densely sampled surface sees
FIT_AREA_OVERLAP = 4.0
#: the fit is faded out where the blurred weights fall below this share of their density on
#: the surface (about 2 fit widths from the points; 3 widths out it is gone): it acts on the
#: sampled surface and leaves the surface Poisson invents across holes alone
FIT_FADE = 0.125


def coarsening(grid: Grid, coarse_cells: int | None = None) -> int:
    """The ratio r (a power of two dividing :data:`BLOCK`) between the fine and the coarse
    grid: 1 (the dense solve) up to :data:`DENSE_CELLS` cells a side, else at least 2 and
    enough to bring the coarse grid to ``coarse_cells`` (default :data:`COARSE_CELLS`) a side."""
    coarse_cells = COARSE_CELLS if coarse_cells is None else coarse_cells
    longest = max(grid.cells)
    if longest <= min(DENSE_CELLS, coarse_cells):
        return 1
    r = 2
    while longest / r > coarse_cells and r < BLOCK:
        r *= 2
    return r


def margin_cells(ratio: int) -> int:
    return int(math.ceil(MARGIN_SIGMAS * COARSE_SIGMA * ratio)) + 1


def _tent_transfer(w, spacing):
    # 1D trilinear splat (a tent of half-width ``spacing``): sinc^2(w spacing / 2)
    return np.sinc(w * spacing / (2 * np.pi)) ** 2


def local_multiplier(n: int, spacing: float, ratio: int, sigma_voxels: float) -> np.ndarray:
    """The local part's Fourier multiplier on an n^3 periodic box (rfft layout): a
    (3, n, n, n // 2 + 1) complex64 array, one per component of the splatted vector field."""
    h, big = spacing, spacing * ratio
    ox = 2 * np.pi * np.fft.fftfreq(n, d=h)[:, None, None]
    oy = 2 * np.pi * np.fft.fftfreq(n, d=h)[None, :, None]
    oz = 2 * np.pi * np.fft.rfftfreq(n, d=h)[None, None, :]
    w2 = ox**2 + oy**2 + oz**2
    g_f = np.exp(-0.5 * (sigma_voxels * h) ** 2 * w2)
    g_c = np.exp(-0.5 * (COARSE_SIGMA * big) ** 2 * w2)
    t_ratio = 1.0
    for o in (ox, oy, oz):
        t_ratio = t_ratio * (_tent_transfer(o, big) / _tent_transfer(o, h))
    band = g_f - g_c * t_ratio
    w2[0, 0, 0] = 1.0
    common = band / w2
    common[0, 0, 0] = 0.0
    # chi^ = -i (w . V^) / |w|^2 * band  ->  per component -i w_a band / |w|^2
    return np.stack([np.broadcast_to(-1j * o * common, common.shape) for o in (ox, oy, oz)]
                    ).astype(np.complex64)


def _bspline_weights(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic B-spline weights (M, 4) and first indices (M,) at coordinates u."""
    i = np.floor(u).astype(np.int64)
    t = u - i
    w = np.stack([(1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6,
                  (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6, t**3 / 6], axis=1)
    return w, i - 1


def _interp_matrix(block: int, ratio: int) -> np.ndarray:
    """(block + 1, block // ratio + 4): coarse coefficients (from the block's first coarse
    index minus 1) -> the block's fine lattice points along one axis."""
    u = np.arange(block + 1) / ratio
    w, first = _bspline_weights(u)
    k = block // ratio + 4
    m = np.zeros((block + 1, k))
    for j in range(4):
        np.add.at(m, (np.arange(block + 1), first + j + 1), w[:, j])
    return m


def _splat_weights(u: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Flat lattice indices (N, 8) and trilinear weights (N, 8) of fractional indices u, all
    at least one cell inside ``shape`` on the high side (the weights of :func:`.poisson.splat`)."""
    i0 = np.floor(u).astype(np.int64)
    t = u - i0
    base = (i0[:, 0] * shape[1] + i0[:, 1]) * shape[2] + i0[:, 2]
    w = np.empty((len(u), 8))
    offs = np.empty(8, dtype=np.int64)
    c = 0
    for dx in (0, 1):
        wx = t[:, 0] if dx else 1 - t[:, 0]
        for dy in (0, 1):
            wxy = wx * (t[:, 1] if dy else 1 - t[:, 1])
            for dz in (0, 1):
                w[:, c] = wxy * (t[:, 2] if dz else 1 - t[:, 2])
                offs[c] = (dx * shape[1] + dy) * shape[2] + dz
                c += 1
    return base[:, None] + offs[None, :], w


def _splat_box(u: np.ndarray, vectors: np.ndarray, n: int) -> np.ndarray:
    """Trilinear splat of vectors at fractional box indices u (all in [0, n-1)) onto a
    (3, n, n, n) float32 array."""
    idx, w = _splat_weights(u, (n, n, n))
    idx = idx.ravel()
    out = np.empty((3, n**3), dtype=np.float32)
    for a in range(3):
        out[a] = np.bincount(idx, weights=(w * vectors[:, a:a + 1]).ravel(), minlength=n**3)
    return out.reshape(3, n, n, n)


def coarse_solve(points, vectors, cgrid: Grid, sigma_voxels: float, pad: int | None = None,
                 progress=None) -> np.ndarray:
    """The dense spectral solve (:func:`.poisson.solve_numpy`'s formula, the same splat) in
    single precision, one vector component at a time: about 24 bytes a lattice point at the
    peak instead of 96. Returns chi on the periodic domain (crop it to ``cgrid.shape``)."""
    from scipy import fft

    from . import poisson

    shape = poisson.fft_shape(cgrid, pad=COARSE_PAD if pad is None else pad)
    ox, oy, oz = (o.astype(np.float32) for o in poisson._omegas(shape, cgrid.spacing))
    size = int(np.prod(shape))
    # the three components splatted together, chunk by chunk ((N, 8) indices and weights once)
    comps = np.zeros((3, size), dtype=np.float32)
    for s in range(0, len(points), SPLAT_CHUNK):
        if progress is not None:
            progress.check()
        u = (points[s:s + SPLAT_CHUNK] - np.asarray(cgrid.origin)) / cgrid.spacing
        idx, w = _splat_weights(u, shape)
        idx = idx.ravel()
        for a in range(3):
            comps[a] += np.bincount(idx, weights=(w * vectors[s:s + SPLAT_CHUNK, a:a + 1])
                                    .ravel(), minlength=size)
        del idx, w
    acc = None
    for a, o in enumerate((ox, oy, oz)):
        spec = fft.rfftn(comps[a].reshape(shape), workers=-1)
        spec *= o * np.complex64(-1j)
        if acc is None:
            acc = spec
        else:
            acc += spec
        del spec
    del comps
    w2 = ox**2 + oy**2 + oz**2
    w2[0, 0, 0] = 1.0
    acc *= (np.exp(-0.5 * (sigma_voxels * cgrid.spacing) ** 2 * w2) / w2).astype(np.float32)
    del w2
    acc[0, 0, 0] = 0.0  # acc is now chi^ = -i (w . V^) / |w|^2, smoothed
    return fft.irfftn(acc, s=shape, workers=-1)


def _trilinear(volume: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Trilinear samples of ``volume`` at fractional indices u (M, 3), each at least one cell
    inside it on the high side (a block's own points: 0 <= u < B)."""
    idx, w = _splat_weights(u, volume.shape)
    return (np.ravel(volume)[idx] * w).sum(axis=1)


class SparsePoissonField:
    """The indicator on the active blocks (each (B+1)^3, float32, minus nothing: ``iso`` and
    ``scale`` are applied on reading), the coarse part elsewhere. Meshed block by block
    (:meth:`extract`); also callable at any points like every other field."""

    def __init__(self, grid, blocks, block, coarse_coeffs, ratio, iso, scale, stats):
        self.grid = grid
        self.blocks = blocks  # {(bi, bj, bk): (B+1)^3 float32}
        self.block = block
        self.coeffs = coarse_coeffs  # cubic B-spline coefficients, padded by 2 on every side
        self.ratio = ratio
        self.iso = float(iso)
        self.scale = float(scale)
        self.stats = stats

    def _coarse(self, u_fine: np.ndarray) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        return map_coordinates(self.coeffs, (u_fine / self.ratio + 2).T, order=3,
                               prefilter=False, mode="nearest")

    def __call__(self, q: np.ndarray):
        u = (np.asarray(q, dtype=np.float64) - np.asarray(self.grid.origin)) / self.grid.spacing
        b = np.floor(u / self.block).astype(np.int64)
        values = self._coarse(u)
        keys = b[:, 0] * 1_000_003 ** 2 + b[:, 1] * 1_000_003 + b[:, 2]
        order = np.argsort(keys, kind="stable")
        uniq, start = np.unique(keys[order], return_index=True)
        ends = np.append(start[1:], len(order))
        for s, e in zip(start, ends, strict=True):
            sel = order[s:e]
            key = tuple(int(v) for v in b[sel[0]])
            arr = self.blocks.get(key)
            if arr is not None:
                values[sel] = _trilinear(arr, u[sel] - np.asarray(key) * self.block)
        return ((values - self.iso) / self.scale).astype(np.float32), None

    def extract(self, grid: Grid, progress=None):
        """Marching cubes on every block (its last planes from the neighbours), welded."""
        from skimage.measure import marching_cubes

        from ..errors import NoSurfaceError
        from ..meshing.extract import ExtractionStats

        progress = ensure(progress)
        stats = ExtractionStats(dense_points=grid.num_points, levels=1)
        B = self.block
        limit = np.asarray(grid.shape) - 1  # last lattice index per axis
        verts, faces, count = [], [], 0
        t0 = time.perf_counter()
        keys = sorted(self.blocks)
        offsets = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)][1:]
        for n, key in enumerate(keys):
            if n % 16 == 0:
                progress.check()
                progress.update("meshing", n / max(1, len(keys)),
                                detail=f"block {n:,} of {len(keys):,}")
            vol = self.blocks[key].copy()
            for d in offsets:
                nb = self.blocks.get((key[0] + d[0], key[1] + d[1], key[2] + d[2]))
                if nb is None:
                    continue
                dst = tuple(slice(B, B + 1) if d[a] else slice(0, B) for a in range(3))
                src = tuple(slice(0, 1) if d[a] else slice(0, B) for a in range(3))
                vol[dst] = nb[src]
            lo = np.asarray(key) * B
            hi = np.minimum(lo + B, limit)
            if (hi <= lo).any():
                continue
            vol = vol[: hi[0] - lo[0] + 1, : hi[1] - lo[1] + 1, : hi[2] - lo[2] + 1]
            vol = vol - np.float32(self.iso)
            if min(vol.shape) < 2 or not (vol.min() < 0 < vol.max()):
                continue
            v, f, _, _ = marching_cubes(vol, level=0.0, gradient_direction="descent")
            verts.append(v + lo)
            faces.append(f.astype(np.int64) + count)
            count += len(v)
        stats.seconds_mc = time.perf_counter() - t0
        if not verts:
            raise NoSurfaceError("no surface found: the field does not change sign in the band "
                                 "around the points. Check the normals' orientation.")
        v = np.concatenate(verts)
        f = np.concatenate(faces)
        # shared vertices lie on block faces (a lattice coordinate that is a multiple of B)
        # and were computed from the same two values by both blocks: exactly equal. Only
        # those are welded (a block's own vertices are unique already).
        shared = np.nonzero((np.mod(v, B) == 0).any(axis=1))[0]
        remap = np.arange(len(v))
        if len(shared):
            _, first, inverse = np.unique(v[shared], axis=0, return_index=True,
                                          return_inverse=True)
            remap[shared] = shared[first][inverse.reshape(-1)]
        used = np.zeros(len(v), dtype=bool)
        used[remap] = True
        number = np.cumsum(used) - 1
        f = number[remap][f]
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        stats.evaluations = len(self.blocks) * (B + 1) ** 3
        v = v[used]
        v *= grid.spacing  # in place: fresh pages cost more than the arithmetic on this scale
        v += np.asarray(grid.origin)
        return Mesh(v, f[keep]), stats


#: active blocks per (blocks along the longest side)^2 when no points are given (the panel's
#: estimate): a closed surface filling the padded box, a little above what the bunny's dense
#: scans flag at 1,024 and 2,048 cells (their block counts: docs/benchmarks.md, *Dense scans*)
BLOCKS_PER_AREA = 3.5


def estimate_bytes(grid: Grid, points: np.ndarray | None = None, block: int = BLOCK) -> int:
    """Peak bytes of :func:`prepare_field` plus the extraction: the coarse solve, the kept
    blocks (counted from ``points`` when given, else :data:`BLOCKS_PER_AREA`), one block's
    temporaries and the mesh (two triangles per band cell crossing the surface)."""
    ratio = coarsening(grid)
    cshape = [math.ceil((s - 1) / ratio) + 1 for s in grid.shape]
    coarse = float(np.prod([c + 8 for c in cshape], dtype=np.float64))
    # the coarse solve: float64 bincount output + float32 component + two complex64 half
    # spectra, then the float64 crop and its spline coefficients
    coarse_bytes = coarse * (8 + 4 + 4 + 4) + 2 * 8 * float(np.prod(cshape, dtype=np.float64))
    if points is not None and len(points):
        # every 4th point of a dense cloud flags the same blocks in a fraction of the time
        # (docs/benchmarks.md, *Measurements quoted in the code*), and the estimate is asked
        # several times a job
        stride = max(1, len(points) // 250_000)
        active = len(point_blocks(points[::stride], grid, block)) * 1.08  # + coarse surface
    else:
        nb = max(math.ceil((s - 1) / block) for s in grid.shape)
        active = BLOCKS_PER_AREA * nb**2
    band = active * (block + 1) ** 3 * 4
    n = _box(block, ratio)
    per_block_tmp = n**3 * (4 * 3 + 8 * 3 + 8 + 8)
    # the mesh: surface cells ~ active * block^2 / 1.6; two triangles each; the per-block pieces
    # and the welded copy (vertices float64 x3 + faces int64 x3, and np.unique's sort)
    surface_cells = active * block**2 / 1.6
    mesh = surface_cells * (2 * 24 + 24) * 2.6
    coeffs = 8.0 * float(np.prod([c + 4 for c in cshape], dtype=np.float64))
    return int(max(coarse_bytes, coeffs + band + max(per_block_tmp, mesh)))


def _box(block: int, ratio: int) -> int:
    from scipy.fft import next_fast_len

    return int(next_fast_len(block + 1 + 2 * margin_cells(ratio), real=True))


def point_blocks(points: np.ndarray, grid: Grid, block: int = BLOCK,
                 reach: int = POINT_REACH) -> np.ndarray:
    """(K, 3) indices of the blocks within ``reach`` voxels of a point (by a flag per block,
    no sort over the points)."""
    u = (points - np.asarray(grid.origin)) / grid.spacing
    nb = np.asarray([math.ceil((s - 1) / block) for s in grid.shape])
    flags = np.zeros(tuple(nb), dtype=bool)
    for dx in (-reach, reach):
        for dy in (-reach, reach):
            for dz in (-reach, reach):
                b = np.floor((u + np.array([dx, dy, dz])) / block).astype(np.int64)
                np.clip(b, 0, nb - 1, out=b)
                flags[b[:, 0], b[:, 1], b[:, 2]] = True
    return np.argwhere(flags)


def prepare_field(points, normals, grid: Grid, settings, progress=None, areas=None,
                  mean_distance=None):
    """The narrow-band solve; returns (SparsePoissonField, info)."""
    from scipy import fft, ndimage

    from . import poisson

    progress = ensure(progress)
    t_start = time.perf_counter()
    ps = settings.poisson
    sigma = float(ps.sigma)
    B = BLOCK
    h = grid.spacing
    origin = np.asarray(grid.origin)
    ratio = coarsening(grid)
    if areas is None:
        areas = poisson.point_areas(points, progress=progress, mean_distance=mean_distance)
    vectors = normals * areas[:, None]

    # the coarse level: the dense solve on a grid r times coarser, same origin
    progress.update("solving", 0.05, detail=f"coarse solve (1/{ratio})")
    cshape = tuple(int(math.ceil((s - 1) / ratio)) + 1 for s in grid.shape)
    cgrid = Grid(grid.origin, h * ratio, cshape)
    chi_c = coarse_solve(points, vectors, cgrid, COARSE_SIGMA, progress=progress)
    # the splat sums vectors per node (a density times the cell volume): at r times the
    # spacing it is r^3 times the fine one's
    chi_c = np.ascontiguousarray(chi_c[: cshape[0], : cshape[1], : cshape[2]], dtype=np.float64)
    chi_c /= float(ratio) ** 3
    iso_c = float(poisson.sample_trilinear(chi_c, cgrid, points).mean())
    coeffs = np.pad(ndimage.spline_filter(chi_c, order=3, mode="mirror"), 2, mode="edge")
    progress.check()

    # the active blocks: near a point, or where the coarse surface passes
    nb = np.asarray([math.ceil((s - 1) / B) for s in grid.shape])
    flags = np.zeros(tuple(nb), dtype=bool)
    flags[tuple(point_blocks(points, grid, B).T)] = True
    neg = chi_c < iso_c
    cross = np.zeros(tuple(s - 1 for s in cshape), dtype=np.uint8)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                cross += neg[dx:cshape[0] - 1 + dx, dy:cshape[1] - 1 + dy, dz:cshape[2] - 1 + dz]
    cells = np.argwhere((cross > 0) & (cross < 8))
    del neg, cross, chi_c
    if len(cells):
        for lo_off in (-1, 0, 1, 2):  # the cell, dilated by one coarse cell
            for a_off in np.array([[lo_off, 0, 0], [0, lo_off, 0], [0, 0, lo_off]]):
                b = ((cells + a_off) * ratio) // B
                np.clip(b, 0, nb - 1, out=b)
                flags[b[:, 0], b[:, 1], b[:, 2]] = True
    active = np.argwhere(flags)
    del flags

    # the points reordered by cell (their lattice coordinates, weighted normals and areas), so
    # that a padded box's points are contiguous runs of a few more than it holds; from the
    # input order, a block's 27 neighbours' points were many times the cloud and cost a large
    # share of the fit (docs/benchmarks.md, *Dense scans*)
    u_all = (points - origin) / h
    cells = _PointCells(u_all, nb * (B // CELL))
    u_all = u_all[cells.order]
    vectors = vectors[cells.order]
    areas = areas[cells.order]
    cells.order = None
    m = margin_cells(ratio)
    n = _box(B, ratio)
    mult = local_multiplier(n, h, ratio, sigma)
    interp = _interp_matrix(B, ratio)
    kc = B // ratio + 4
    fit = fit_width(float(ps.fit), areas, h)
    if fit > 0:  # each point's value and gradient, for the fit's residuals
        point_values = np.zeros(len(points))
        point_grads = np.zeros(len(points))

    def solve_block(bidx):
        """One block: the coarse part interpolated, plus the local solve of the points in its
        padded box; with the sums over the points it owns for the iso level and the scale."""
        start = bidx * B - m  # the padded box's first fine lattice index
        # the points whose splat stencil falls in the box
        sel, u_box = cells.within(u_all, start, start + n - 1)
        c0 = bidx * B // ratio - 1  # first coarse coefficient index the block's spline uses
        csub = coeffs[c0[0] + 2: c0[0] + 2 + kc, c0[1] + 2: c0[1] + 2 + kc,
                      c0[2] + 2: c0[2] + 2 + kc]
        if csub.shape != (kc, kc, kc):
            csub = np.pad(csub, [(0, kc - s) for s in csub.shape], mode="edge")
        # separable: x, then y (batched over x), then z (matmul: far faster than tensordot
        # here; docs/benchmarks.md, *Measurements quoted in the code*)
        vol = (interp @ csub.reshape(kc, kc * kc)).reshape(B + 1, kc, kc)
        vol = np.matmul(interp, vol) @ interp.T
        if len(sel):
            field = _splat_box(u_box, vectors[sel], n)
            spec = fft.rfftn(field, axes=(1, 2, 3), workers=1)
            del field
            spec *= mult
            acc = spec.sum(axis=0)
            del spec
            local = fft.irfftn(acc, s=(n, n, n), workers=1)
            vol += local[m: m + B + 1, m: m + B + 1, m: m + B + 1]
        vol = vol.astype(np.float32)
        own = cells.among(bidx * (B // CELL), (bidx + 1) * (B // CELL) - 1)
        iso_part = grad_part = 0.0
        if len(own):
            ul = u_all[own] - bidx * B
            idx, w = _splat_weights(ul, vol.shape)  # one stencil for the value and gradient
            values = (np.ravel(vol)[idx] * w).sum(axis=1)
            g = np.gradient(vol, h)
            grads = np.sqrt(sum(((np.ravel(gc)[idx] * w).sum(axis=1)) ** 2 for gc in g))
            iso_part, grad_part = values.sum(), grads.sum()
            if fit > 0:
                point_values[own] = values
                point_grads[own] = grads
        return vol, iso_part, grad_part, len(own), bool(len(sel))

    blocks = {}
    iso_sum = 0.0
    grad_sum = 0.0
    owned_total = 0
    solved = 0
    t_loop = time.perf_counter()
    # blocks in a few threads (the FFTs and the large numpy operations release the GIL); the
    # results are gathered in order, so the sums and the field do not depend on the threads
    threads = max(1, min(THREADS, os.cpu_count() or 1))
    share = 0.75 if fit > 0 else 0.85  # of the solve's progress (the fit takes the rest)

    def report(done):
        progress.update("solving", 0.15 + share * done / len(active),
                        detail=f"block {done:,} of {len(active):,}")

    for done, result in _in_order(solve_block, active, threads, progress, 8, report):
        vol, iso_part, grad_part, owned, had_points = result
        blocks[tuple(int(x) for x in active[done])] = vol
        iso_sum += iso_part
        grad_sum += grad_part
        owned_total += owned
        solved += had_points
    if owned_total != len(points):  # cannot happen: every point's block is active
        raise RuntimeError(f"sparse Poisson: {owned_total} of {len(points)} points in blocks")
    iso = iso_sum / owned_total
    scale = grad_sum / owned_total if grad_sum > 0 else 1.0
    seconds_fit = 0.0
    if fit > 0:
        t_fit = time.perf_counter()
        residual = (point_values - iso) / np.maximum(point_grads, 1e-3 * scale)
        del point_values
        fit_blocks(blocks, grid, B, u_all, areas, residual, fit, cells,
                   progress, (0.9, 1.0))
        del residual, point_grads
        seconds_fit = time.perf_counter() - t_fit
    progress.update("solving", 1.0)
    info = {"poisson": {"iso": iso, "solver": "sparse", "coarse_ratio": ratio,
                        "coarse_shape": list(cshape), "block": B,
                        "coarse_fft_shape": list(poisson.fft_shape(cgrid, pad=COARSE_PAD)),
                        "margin": m, "box": n, "threads": threads,
                        "active_blocks": len(active), "solved_blocks": solved,
                        "band_bytes": len(active) * (B + 1) ** 3 * 4,
                        "sigma_voxels": sigma, "fit_voxels": fit, "device": "cpu",
                        "seconds_fit": round(seconds_fit, 3),
                        "seconds_blocks": round(time.perf_counter() - t_loop - seconds_fit, 3),
                        "seconds": round(time.perf_counter() - t_start, 3)}}
    return SparsePoissonField(grid, blocks, B, coeffs, ratio, iso, scale, info), info


def fit_width(fit: float, areas, h: float) -> float:
    """The fit's Gaussian width in voxels: ``fit`` (the setting) on the grid the points'
    spacing calls for (:data:`.grid.AUTO_VOXELS_PER_SPACING` voxels a typical spacing, the
    spacing from the points' areas, pi r^2 with r the mean distance to 8 neighbours, as
    cleaning measures it), narrowed in proportion where the grid is coarser than that: the
    automatic resolution stops at 2,048 cells, so 10 M bunny points get a voxel of about 1
    spacing instead of 1/1.4. There, 0.75 voxels averaged each residual over more points than
    it does at 1 M and smoothed away the detail they carry: a narrower width raised normal
    consistency and lowered Chamfer (docs/benchmarks.md, *Dense scans*, "What closed the 10 M
    gap"). A finer grid than that keeps ``fit``."""
    if not fit > 0 or not len(areas):
        return fit
    typical = math.sqrt(float(np.median(areas)) / math.pi)
    return fit * min(1.0, typical / (AUTO_VOXELS_PER_SPACING * h))


def fit_blocks(blocks, grid: Grid, block: int, u_all, areas, residual, width: float,
               cells, progress=None, span=(0.0, 1.0)) -> None:
    """Pull the blocks' surface onto the points, in place: a local iso-level.

    ``residual`` is each point's signed distance to the surface as solved (its field value
    minus the iso level, over its gradient; positive outside). The Gaussian of the solve
    leaves a bias there that follows the curvature (before the fit, the mesh's distance to the
    truth along the points was well above Open3D's screened solve's: docs/benchmarks.md,
    *Dense scans*).
    The residuals, clamped to :data:`FIT_CLAMP` voxels, are averaged around every lattice
    point with area weights and a Gaussian of ``width`` voxels (a normalised convolution:
    splat ``a r`` and ``a``, blur both, divide), faded out away from the points
    (:data:`FIT_FADE`), and the field there is lowered by that distance times its own gradient
    (so the surface moves by the distance, also where the field is flat). Meshing takes every
    plane two blocks share from one of them only, so the welding is unaffected.
    The points (``u_all``, ``areas``, ``residual``) come in the order of ``cells`` (a
    :class:`_PointCells`), as :func:`prepare_field` sorts them.
    """
    progress = ensure(progress)
    h = grid.spacing
    B = block
    ms = int(math.ceil(3 * width))  # the Gaussian's reach, in voxels (< B)
    L = B + 1 + 2 * ms
    # one axis of the blur: from the block's padded lattice (L) to its own (B + 1)
    x = np.arange(B + 1)[:, None] + ms
    offset = x - np.arange(L)[None, :]
    # truncated at its reach, so that lattice points farther from every point keep their
    # values exactly
    gauss = np.where(np.abs(offset) <= ms, np.exp(-0.5 * (offset / width) ** 2), 0.0
                     ).astype(np.float32)
    surface_density = FIT_AREA_OVERLAP * 2 * np.pi * width**2 * h**2
    threshold = FIT_FADE * surface_density
    r = np.clip(residual, -FIT_CLAMP * h, FIT_CLAMP * h)
    weighted = areas * r

    def blur(sel, idx, w):
        """The splats of ``a r`` and ``a`` blurred: (2, B + 1, B + 1, B + 1), in one pass."""
        v = np.bincount(np.concatenate([idx, idx + L**3]),
                        weights=np.concatenate([(w * weighted[sel, None]).ravel(),
                                                (w * areas[sel, None]).ravel()]),
                        minlength=2 * L**3).astype(np.float32)
        v = np.matmul(gauss, v.reshape(2, L, L * L)).reshape(2 * (B + 1), L, L)
        return (np.matmul(gauss, v) @ gauss.T).reshape(2, B + 1, B + 1, B + 1)

    def correction(key):
        bidx = np.asarray(key)
        sel, ul = cells.within(u_all, bidx * B - ms, bidx * B - ms + L - 1)
        if not len(sel):
            return None
        idx, w = _splat_weights(ul, (L, L, L))
        num, den = blur(sel, idx.ravel(), w)
        # distance = num / den * min(1, den / threshold)^2 * |grad chi|, in place (a few
        # temporaries of a block's size instead of a dozen)
        fade = np.multiply(den, np.float32(1.0 / threshold))
        np.minimum(fade, np.float32(1.0), out=fade)
        np.multiply(fade, fade, out=fade)
        np.maximum(den, np.float32(1e-30), out=den)
        np.divide(num, den, out=num)
        np.multiply(num, fade, out=num)
        g = np.gradient(blocks[key], h)
        np.multiply(g[0], g[0], out=fade)
        for gc in g[1:]:
            np.multiply(gc, gc, out=gc)
            np.add(fade, gc, out=fade)
        np.sqrt(fade, out=fade)
        return np.multiply(num, fade, out=num)

    keys = list(blocks)

    def report(done):
        progress.update("solving", span[0] + (span[1] - span[0]) * done / len(keys),
                        detail=f"fitting block {done:,} of {len(keys):,}")

    # one thread: its matrix products use the BLAS's own threads, and two Python threads made
    # the pass slower (docs/benchmarks.md, *Dense scans*)
    for done, delta in _in_order(correction, keys, 1, progress, 16, report):
        if delta is not None:  # in place: each correction reads its own block only
            block_values = blocks[keys[done]]
            np.subtract(block_values, delta, out=block_values, casting="unsafe")


class _PointCells:
    """Points sorted by the :data:`CELL`-voxel cell they lie in (``u``: lattice coordinates,
    ``nc`` cells a side; points outside are counted in the nearest cell), to find the points of
    a box of the lattice as contiguous runs of the sorted order. ``order`` sorts the points
    (the caller reorders its arrays by it); the indices returned are into the sorted arrays."""

    def __init__(self, u: np.ndarray, nc):
        self.nc = np.asarray(nc, dtype=np.int64)
        pc = np.floor(u / CELL).astype(np.int64)
        np.clip(pc, 0, self.nc - 1, out=pc)
        self.steps = np.array([self.nc[1] * self.nc[2], self.nc[2], 1], dtype=np.int64)
        key = pc @ self.steps
        del pc
        self.order = np.argsort(key, kind="stable")
        self.keys = key[self.order]

    def among(self, c0, c1) -> np.ndarray:
        """Indices of the points in cells ``c0`` to ``c1`` (inclusive, (3,) each), ascending."""
        c0 = np.maximum(c0, 0)
        c1 = np.minimum(c1, self.nc - 1)
        if (c1 < c0).any():
            return np.empty(0, dtype=np.int64)
        xs, ys = np.meshgrid(np.arange(c0[0], c1[0] + 1), np.arange(c0[1], c1[1] + 1),
                             indexing="ij")
        row = xs.ravel() * self.steps[0] + ys.ravel() * self.steps[1]
        lo = np.searchsorted(self.keys, row + c0[2], side="left")
        hi = np.searchsorted(self.keys, row + c1[2], side="right")
        parts = [np.arange(a, b) for a, b in zip(lo.tolist(), hi.tolist(), strict=True) if b > a]
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)

    def within(self, u: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the points whose (sorted) coordinates ``u`` lie in ``[lo, hi)`` on every
        axis (lattice units), ascending, and their coordinates relative to ``lo``."""
        lo, hi = np.asarray(lo), np.asarray(hi)
        sel = self.among(np.floor_divide(lo, CELL), np.floor_divide(hi - 1, CELL))
        ul = u[sel] - lo  # the box's own coordinates: the splat takes these very values
        inside = ((ul >= 0) & (ul < hi - lo)).all(axis=1)
        return sel[inside], ul[inside]


def _in_order(fn, items, threads: int, progress, every: int, report):
    """``fn`` over ``items`` in ``threads`` threads, yielding (index, result) in the items'
    order with at most 4 per thread in flight (memory stays bounded); every ``every`` results
    a cancel check (the pending ones are dropped) and ``report(index)``."""
    from concurrent.futures import ThreadPoolExecutor

    window = 4 * threads
    with ThreadPoolExecutor(threads) as pool:
        pending = {}
        for count in range(len(items) + window):
            if count < len(items):
                pending[count] = pool.submit(fn, items[count])
            done = count - window
            if done < 0:
                continue
            if done % every == 0:
                try:
                    progress.check()
                except BaseException:
                    for f in pending.values():
                        f.cancel()
                    raise
                report(done)
            yield done, pending.pop(done).result()
