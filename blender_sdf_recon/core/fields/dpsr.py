"""The spectral Poisson solver of :mod:`.poisson` in torch, differentiable with respect to the
points' positions and their normals (Shape As Points' DPSR).

The same three steps as the numpy solver, each written so autograd sees through it:

- :func:`splat`: the trilinear splat, ``scatter_add`` of the vectors times weights that are
  products of the points' fractional cell coordinates (so d chi / d position exists everywhere
  except on cell faces, where the weights have kinks);
- :func:`solve`: ``torch.fft.rfftn``, the shared spectral division :func:`.poisson._chi_hat`
  (one formula for both solvers), ``irfftn``;
- :func:`sample`: trilinear sampling of a volume at world points, clamped at the border like
  ``scipy.ndimage.map_coordinates(mode="nearest")``, differentiable in the volume and the
  points.

Everything takes the project's :class:`.grid.Grid` (world origin, cubic spacing) and the
periodic FFT domain ``shape`` (:func:`.poisson.fft_shape`), so on the same input it gives the
numpy solver's indicator (tests/core/methods/test_sap.py). ``import torch`` happens inside the
functions.
"""

from __future__ import annotations

import numpy as np

from ..meshing.grid import Grid
from ..runtime import load_torch

#: the eight corners of a cell, (8, 3) offsets
_CORNERS = np.array([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])




def splat(points, vectors, grid: Grid, shape):
    """Trilinear splat of (N, 3) ``vectors`` at (N, 3) world ``points`` onto a (3, *shape)
    tensor over the periodic domain ``shape`` (indices wrap, as :func:`.poisson.splat`)."""
    torch = load_torch()
    origin = torch.as_tensor(grid.origin, dtype=points.dtype, device=points.device)
    u = (points - origin) / grid.spacing
    base = torch.floor(u.detach())
    t = u - base  # carries the gradient with respect to the positions
    i0 = base.long()
    flat, weights = [], []
    for dx, dy, dz in _CORNERS:
        weights.append((t[:, 0] if dx else 1 - t[:, 0]) * (t[:, 1] if dy else 1 - t[:, 1])
                       * (t[:, 2] if dz else 1 - t[:, 2]))
        ix = torch.remainder(i0[:, 0] + int(dx), shape[0])
        iy = torch.remainder(i0[:, 1] + int(dy), shape[1])
        iz = torch.remainder(i0[:, 2] + int(dz), shape[2])
        flat.append((ix * shape[1] + iy) * shape[2] + iz)
    # one scatter of all eight corners: the lattice is written (and its gradient read) once
    values = (torch.cat(weights)[:, None] * vectors.repeat(8, 1)).T
    out = torch.zeros((3, int(np.prod(shape))), dtype=vectors.dtype, device=points.device)
    out = out.index_add(1, torch.cat(flat), values)
    return out.reshape((3, *shape))


def solve(field, spacing: float, sigma_voxels: float):
    """chi with lap(chi) = div(field), Gaussian-smoothed; ``field`` is a (3, nx, ny, nz)
    tensor (float32 or float64); the result has its real dtype."""
    from .poisson import _chi_hat, _omegas

    torch = load_torch()
    shape = tuple(field.shape[1:])
    fhat = torch.fft.rfftn(field, dim=(1, 2, 3))
    omegas = [torch.from_numpy(o).to(field.device, dtype=field.dtype)
              for o in _omegas(shape, spacing)]
    chi_hat = _chi_hat(fhat, *omegas, sigma_voxels * spacing, torch.exp)
    return torch.fft.irfftn(chi_hat, s=shape, dim=(0, 1, 2))


def indicator(points, vectors, grid: Grid, shape, sigma_voxels: float, solver=None):
    """The indicator on ``grid``'s lattice: splat on the periodic ``shape``, solve (with
    ``solver``, a :class:`Solver` for this domain, when given), crop."""
    field = splat(points, vectors, grid, shape)
    chi = solver(field) if solver is not None else solve(field, grid.spacing, sigma_voxels)
    return chi[: grid.shape[0], : grid.shape[1], : grid.shape[2]]


class Solver:
    """The spectral solve on one periodic domain, for repeated use (the optimisation): the
    transfer function of each channel, K_c = :func:`.poisson._chi_hat` of a unit spectrum in
    channel c (the same formula), computed once; chi = irfft(sum_c K_c rfft(V_c)).

    The solve is a real circular convolution, so its backward pass is the convolution with the
    mirrored kernel, conj(K_c): two real FFTs where autograd through :func:`solve` pays for
    complex ones and every intermediate (tests/core/methods/test_sap.py checks it against both
    autograd and finite differences)."""

    def __init__(self, shape, spacing: float, sigma_voxels: float, dtype, device=None):
        from .poisson import _chi_hat, _omegas

        torch = load_torch()
        self.shape = tuple(int(v) for v in shape)
        self.spacing, self.sigma_voxels = float(spacing), float(sigma_voxels)
        half = (self.shape[0], self.shape[1], self.shape[2] // 2 + 1)
        one = np.ones(half)
        omegas = _omegas(self.shape, spacing)
        kernels = [_chi_hat([one if a == c else 0.0 for a in range(3)], *omegas,
                            sigma_voxels * spacing, np.exp) for c in range(3)]
        complex_dtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.kernel = torch.from_numpy(np.stack(kernels)).to(device, dtype=complex_dtype)
        self._function = _spectral_function(torch)

    def __call__(self, field):
        return self._function.apply(field, self.kernel, self.shape)


_FUNCTION = None


def _spectral_function(torch):
    global _FUNCTION
    if _FUNCTION is not None:
        return _FUNCTION

    class SpectralSolve(torch.autograd.Function):
        @staticmethod
        def forward(ctx, field, kernel, shape):
            ctx.save_for_backward(kernel)
            ctx.shape = shape
            fhat = torch.fft.rfftn(field, dim=(1, 2, 3))
            return torch.fft.irfftn((kernel * fhat).sum(dim=0), s=shape, dim=(0, 1, 2))

        @staticmethod
        def backward(ctx, grad):
            (kernel,) = ctx.saved_tensors
            ghat = torch.fft.rfftn(grad, dim=(0, 1, 2))
            field_grad = torch.fft.irfftn(kernel.conj() * ghat[None], s=ctx.shape,
                                          dim=(1, 2, 3))
            return field_grad, None, None

    _FUNCTION = SpectralSolve
    return _FUNCTION


def sample(volume, grid: Grid, points):
    """Trilinear values of ``volume`` (indexed like ``grid``'s lattice, axis 0 = x) at (N, 3)
    world points, coordinates clamped to the lattice; differentiable in both."""
    torch = load_torch()
    origin = torch.as_tensor(grid.origin, dtype=points.dtype, device=points.device)
    u = (points - origin) / grid.spacing
    n = torch.as_tensor(volume.shape, dtype=points.dtype, device=points.device)
    u = torch.minimum(torch.clamp(u, min=0.0), n - 1)
    base = torch.minimum(torch.floor(u.detach()), n - 2).clamp(min=0)
    t = u - base
    i0 = base.long()
    out = 0.0
    for dx, dy, dz in _CORNERS:
        w = ((t[:, 0] if dx else 1 - t[:, 0]) * (t[:, 1] if dy else 1 - t[:, 1])
             * (t[:, 2] if dz else 1 - t[:, 2]))
        out = out + w * volume[i0[:, 0] + int(dx), i0[:, 1] + int(dy), i0[:, 2] + int(dz)]
    return out


def gradient(volume, spacing: float):
    """(3, *volume.shape): the central-difference gradient of a lattice volume (one-sided at
    the border), like ``numpy.gradient``."""
    torch = load_torch()
    return torch.stack(torch.gradient(volume, spacing=spacing, dim=(0, 1, 2)))
