"""Spectral Poisson surface reconstruction, Shape As Points' solver (implementation:
``core/fields/poisson.py``)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from ..fields.poisson import DEFAULT_SIGMA
from ..spec import device_spec, spec
from . import Method, Prepared


@dataclass
class PoissonSettings:
    sigma: float = spec(DEFAULT_SIGMA, "Width of the Gaussian smoothing of the spectral solve, "
                        "in voxels; larger is smoother (for noisy points), smaller keeps thin "
                        "parts",
                        label="Smoothing (voxels)", min=0.0, max=50.0)
    trim: bool = spec(False, "Remove surface farther than the trim distance from every input "
                      "point (Poisson closes holes with invented surface)", label="Trim")
    trim_distance: float = spec(3.0, "Trim distance, in mean point spacings", min=0.1,
                                max=1000.0, label="Trim Distance")
    solver: str = spec("auto", "How the indicator is solved: 'dense' holds the whole grid "
                       "(about 96 bytes a lattice point), 'sparse' a coarse grid plus blocks "
                       "along the surface (memory grows with the surface, not the volume); "
                       "'auto' is dense up to 192 cells a side and sparse above",
                       choices=(("auto", "Auto", "Dense up to 192 cells a side, sparse above"),
                                ("dense", "Dense", "The whole grid in one spectral solve"),
                                ("sparse", "Sparse", "A coarse solve plus blocks along the "
                                 "surface")),
                       label="Solver", advanced=True, cli="--poisson-solver")
    fit: float = spec(0.75, "Pull the surface onto the points: the sparse solver (dense "
                      "scans) averages each point's distance to the solved surface over this "
                      "many voxels and moves the surface by it, at most 0.2 voxels (0: off; the "
                      "dense solver, for sparse clouds, does not fit). The voxels are those "
                      "of the grid the points' spacing calls for: on a coarser grid (10 M "
                      "points, where the automatic resolution stops at 2,048) the width "
                      "narrows in proportion",
                      label="Fit to Points (voxels)", min=0.0, max=4.0, advanced=True,
                      cli="--poisson-fit")
    smooth: int = spec(1, "Taubin smoothing passes over the mesh (0: off): one pass takes the "
                       "lattice's facet noise out of the face normals without shrinking the "
                       "surface (bench/dense_bench.py: normal consistency at 1 M points)",
                       label="Mesh Smoothing", min=0, max=100, advanced=True,
                       cli="--poisson-smooth")
    device: str = device_spec("Where the spectral solve runs: numpy/scipy on the CPU, torch.fft "
                              "on CUDA",
                              cli="--poisson-device")



#: the automatic resolution's floor for Poisson (bench/sweep_bench.py: sparse clouds)
AUTO_MIN = 192


def use_sparse(grid, settings) -> bool:
    """Whether the sparse solver runs: chosen, or 'auto' on a grid above
    ``sparse_poisson.DENSE_CELLS`` cells a side (on the CPU; torch's dense solve is kept
    for CUDA)."""
    from ..fields import sparse_poisson

    ps = settings.poisson
    if ps.solver == "sparse":
        return True
    if ps.solver == "dense" or ps.device not in ("cpu",):
        return False
    return sparse_poisson.coarsening(grid) > 1


#: bytes per lattice point the dense solve holds: the float64 splat (3 channels), its half
#: spectrum, the divergence, the indicator and its gradient
DENSE_BYTES = 96


def grid_memory(grid, adaptive, settings=None, points=None) -> int:
    """Peak bytes of the solve and the extraction on ``grid``: the dense solve's
    :data:`DENSE_BYTES` a lattice point, or the sparse one's coarse grid and band (the blocks
    counted from ``points`` when given, else from a closed surface filling the box)."""
    from ..fields import sparse_poisson
    from ..meshing import grid as gridmod

    if settings is not None and use_sparse(grid, settings):
        return sparse_poisson.estimate_bytes(grid, points)
    return int(grid.num_points * DENSE_BYTES + gridmod.mesh_bytes(grid))


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    from ..fields import sparse_poisson
    from ..meshing.grid import TREE_BYTES

    per_point = TREE_BYTES
    if settings.poisson.solver != "dense":  # the sparse solve's own point arrays (an upper bound)
        per_point += sparse_poisson.POINT_BYTES
    return {"grid": grid_bytes + per_point * n_points}


def prepare(job) -> Prepared:
    from ..fields import poisson, sparse_poisson
    from ..meshing.mesh import taubin_smooth

    t0 = time.perf_counter()
    job.progress.update("solving", 0.0)
    solver = sparse_poisson if use_sparse(job.grid, job.settings) else poisson
    field_fn, info = solver.prepare_field(job.points, job.normals, job.grid, job.settings,
                                          job.progress,
                                          mean_distance=job.mean_neighbour_distance)
    ps = job.settings.poisson
    trim = poisson.trimmer(job.points, ps.trim_distance, job.progress) if ps.trim else None

    def post(mesh):
        # smoothed before the trim, so the trim's distances are those of the final surface
        mesh = taubin_smooth(mesh, ps.smooth, progress=job.progress, in_place=True)
        return trim(mesh) if trim is not None else (mesh, 0)

    return Prepared(field=field_fn, stats=info, timings={"solve": time.perf_counter() - t0},
                    post=post)


METHOD = Method(
    id="poisson", label="Poisson",
    description="Spectral Poisson surface reconstruction (Shape As Points)",
    settings=PoissonSettings, prepare=prepare,
    # the solve holds the field on the lattice, so there is no "evaluating grid" phase; shares
    # as measured on a dense scan (docs/benchmarks.md, *Measurements quoted in the code*)
    phases={"cleaning": 0.25, "normals": 0.05, "solving": 0.57, "evaluating grid": 0.0,
            "meshing": 0.13},
    grid_memory=grid_memory, memory=memory, auto_resolution=(AUTO_MIN, 2048),
)
