"""Spectral Poisson surface reconstruction (the differentiable Poisson solver of Shape As Points).

The oriented points' normals, weighted by the surface area each point stands for, are splatted
trilinearly onto the grid as a vector field V. In the Fourier domain the Poisson equation
lap(chi) = div(V) is a division: chi^ = -i (w . V^) / |w|^2, with a Gaussian of width sigma
(voxels) applied to smooth it. chi grows from inside to outside across the surface, so
chi - mean(chi at the points) is negative inside, like an SDF. It is scaled by its mean gradient
magnitude at the points, which makes it read as a distance near the surface, and then meshed
by the same extraction as every other method.

numpy/scipy FFT on the CPU; torch.fft when a CUDA device is chosen.
"""

from __future__ import annotations

import numpy as np

from ..cloud import neighbors
from ..meshing.grid import Grid
from ..progress import ensure
from .tangent import mean_spacing


def point_areas(points: np.ndarray, k: int = 8, progress=None, mean_distance=None
                ) -> np.ndarray:
    """Surface area each point stands for: pi r^2 with r the mean distance to its k nearest
    neighbours (so dense patches do not outweigh sparse ones); ``mean_distance``: that r,
    already known (cleaning's query, :attr:`.clean.Cleaned.mean_neighbour_distance`)."""
    if mean_distance is not None and len(mean_distance) == len(points):
        r = np.asarray(mean_distance, dtype=np.float64)
    else:
        d, _ = neighbors.knn(points, k, progress)
        r = d.mean(axis=1)
    r = np.maximum(r, 1e-12 + 1e-6 * r.max())
    return np.pi * r**2


def fft_shape(grid: Grid, pad: int = 0) -> tuple[int, int, int]:
    """A periodic domain at least as large as the grid (plus ``pad`` cells), of FFT-friendly
    sizes."""
    from scipy.fft import next_fast_len

    return tuple(int(next_fast_len(s + pad, real=True)) for s in grid.shape)


def splat(points: np.ndarray, vectors: np.ndarray, grid: Grid, shape) -> np.ndarray:
    """Trilinear splat of (N, 3) vectors at world points onto a (3, *shape) array."""
    u = (points - np.asarray(grid.origin)) / grid.spacing
    i0 = np.floor(u).astype(np.int64)
    t = u - i0
    out = np.zeros((3, int(np.prod(shape))), dtype=np.float64)
    for dx in (0, 1):
        wx = t[:, 0] if dx else 1 - t[:, 0]
        for dy in (0, 1):
            wy = t[:, 1] if dy else 1 - t[:, 1]
            for dz in (0, 1):
                wz = t[:, 2] if dz else 1 - t[:, 2]
                w = wx * wy * wz
                idx = np.ravel_multi_index(((i0[:, 0] + dx) % shape[0], (i0[:, 1] + dy) % shape[1],
                                            (i0[:, 2] + dz) % shape[2]), shape)
                for c in range(3):
                    out[c] += np.bincount(idx, weights=w * vectors[:, c], minlength=out.shape[1])
    return out.reshape((3, *shape))


def solve_numpy(field: np.ndarray, spacing: float, sigma_voxels: float) -> np.ndarray:
    """chi with lap(chi) = div(field), Gaussian-smoothed; field is (3, nx, ny, nz)."""
    from scipy import fft

    shape = field.shape[1:]
    workers = -1
    fhat = fft.rfftn(field, axes=(1, 2, 3), workers=workers)
    chi_hat = _chi_hat(fhat, *_omegas(shape, spacing), sigma_voxels * spacing, np.exp)
    del fhat
    return fft.irfftn(chi_hat, s=shape, axes=(0, 1, 2), workers=workers).astype(np.float32)


def _chi_hat(fhat, ox, oy, oz, sigma, exp):
    """The spectral solve itself, for numpy or torch arrays: chi^ = -i (w . V^) / |w|^2,
    times a Gaussian of width ``sigma`` (world units)."""
    div = 1j * (ox * fhat[0] + oy * fhat[1] + oz * fhat[2])
    w2 = ox**2 + oy**2 + oz**2
    w2[0, 0, 0] = 1.0
    chi_hat = -div / w2
    chi_hat[0, 0, 0] = 0.0
    if sigma > 0:
        chi_hat = chi_hat * exp(-0.5 * sigma**2 * w2)
    return chi_hat


def _omegas(shape, spacing):
    ox = 2 * np.pi * np.fft.fftfreq(shape[0], d=spacing)[:, None, None]
    oy = 2 * np.pi * np.fft.fftfreq(shape[1], d=spacing)[None, :, None]
    oz = 2 * np.pi * np.fft.rfftfreq(shape[2], d=spacing)[None, None, :]
    return ox, oy, oz


def solve_torch(field: np.ndarray, spacing: float, sigma_voxels: float, device: str
                ) -> np.ndarray:
    """The same solve with torch.fft (for CUDA)."""
    from ..runtime import load_torch, resolve_device

    torch = load_torch()
    dev = resolve_device(device)
    f = torch.from_numpy(field).to(dev, dtype=torch.float32)
    shape = field.shape[1:]
    fhat = torch.fft.rfftn(f, dim=(1, 2, 3))
    omegas = [torch.from_numpy(o).to(dev, dtype=torch.float32) for o in _omegas(shape, spacing)]
    chi_hat = _chi_hat(fhat, *omegas, sigma_voxels * spacing, torch.exp)
    chi = torch.fft.irfftn(chi_hat, s=shape, dim=(0, 1, 2))
    return chi.float().cpu().numpy()


def sample_trilinear(volume: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    u = ((points - np.asarray(grid.origin)) / grid.spacing).T
    return map_coordinates(volume, u, order=1, mode="nearest").astype(np.float64)


class PoissonField:
    """The solved indicator on the grid's lattice, as an extraction field."""

    def __init__(self, chi: np.ndarray, grid: Grid, iso: float, scale: float):
        self.chi = chi
        self.grid = grid
        self.iso = float(iso)
        self.scale = float(scale)

    def lattice_values(self, grid: Grid) -> np.ndarray | None:
        """The field on every lattice point of ``grid`` at once (it is already solved there)."""
        if grid != self.grid:
            return None
        return ((self.chi - self.iso) / self.scale).astype(np.float32)

    def __call__(self, q: np.ndarray):
        u = (q - np.asarray(self.grid.origin)) / self.grid.spacing
        idx = np.rint(u).astype(np.int64)
        on_lattice = np.abs(u - idx).max() < 1e-4 if len(u) else True
        if on_lattice:  # the extractor's case: a lookup, exact
            for a in range(3):
                np.clip(idx[:, a], 0, self.chi.shape[a] - 1, out=idx[:, a])
            values = self.chi[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
        else:
            values = sample_trilinear(self.chi, self.grid, q)
        return ((values - self.iso) / self.scale).astype(np.float32), None


#: the Gaussian's width in voxels, when nothing chooses one (the Poisson method's default)
DEFAULT_SIGMA = 1.0


def prepare_field(points, normals, grid: Grid, settings, progress=None, mean_distance=None):
    """Solve on ``grid``; return (field, info) for :func:`core.reconstruct` (``settings``: the
    reconstruction's; ``settings.poisson`` gives the width and the device)."""
    ps = settings.poisson
    return solve_field(points, normals, grid, sigma=ps.sigma,
                       device=getattr(ps, "device", "cpu"), progress=progress,
                       mean_distance=mean_distance)


def solve_field(points, normals, grid: Grid, sigma: float = DEFAULT_SIGMA, device: str = "cpu",
                progress=None, mean_distance=None):
    """The dense spectral solve on ``grid`` with a Gaussian of ``sigma`` voxels, on ``device``
    ('cpu', 'cuda', 'auto'); (field, info). What the normals' refinement and the neural
    sampler's signs use directly."""
    progress = ensure(progress)
    shape = fft_shape(grid, pad=4)
    areas = point_areas(points, progress=progress, mean_distance=mean_distance)
    progress.update("solving", 0.1, detail="splatting normals")
    v = splat(points, normals * areas[:, None], grid, shape)
    progress.update("solving", 0.3, detail="spectral solve")
    if device == "auto":
        device = _auto_device()
    if device != "cpu":
        chi = solve_torch(v.astype(np.float32), grid.spacing, sigma, device)
    else:
        chi = solve_numpy(v, grid.spacing, sigma)
    del v
    progress.check()
    chi = np.ascontiguousarray(chi[: grid.shape[0], : grid.shape[1], : grid.shape[2]])
    at_points = sample_trilinear(chi, grid, points)
    iso = float(at_points.mean())
    gx, gy, gz = np.gradient(chi, grid.spacing)
    gmag = np.sqrt(sample_trilinear(gx, grid, points) ** 2 + sample_trilinear(gy, grid, points)
                   ** 2 + sample_trilinear(gz, grid, points) ** 2)
    del gx, gy, gz
    scale = float(np.mean(gmag)) if np.mean(gmag) > 0 else 1.0
    progress.update("solving", 1.0)
    info = {"poisson": {"iso": iso, "solver": "dense", "fft_shape": list(shape),
                        "sigma_voxels": sigma, "device": device}}
    return PoissonField(chi, grid, iso, scale), info


def _auto_device() -> str:
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        return "cpu"
    from ..runtime import load_torch

    return "cuda" if load_torch().cuda.is_available() else "cpu"


def trimmer(points: np.ndarray, distance_spacings: float, progress=None):
    """A post-step that removes faces farther than ``distance_spacings`` mean point spacings
    from every input point (surface Poisson invented to close the shape)."""
    from scipy.spatial import cKDTree

    limit = distance_spacings * mean_spacing(points, progress)
    tree = cKDTree(points)

    def trim(mesh):
        centres = mesh.triangles().mean(axis=1)
        d, _ = neighbors.query(tree, centres, progress=progress,
                               distance_upper_bound=limit * 1.0001)
        keep = d <= limit
        removed = int((~keep).sum())
        if removed == 0:
            return mesh, 0
        return mesh.remove_faces(keep), removed

    return trim
