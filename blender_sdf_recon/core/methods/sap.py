"""Shape As Points, optimisation-based (Peng et al. 2021): a cloud of oriented source points
whose Poisson indicator (:mod:`..dpsr`) is fitted to the input positions; needs torch, no
normals.

The model
    Source points x_i with free normal vectors n_i, started at unit length and multiplied by
    the area each point stands for in the solve (as in :mod:`..poisson`; the optimisation may
    change their lengths, and so the weights). The indicator chi is their spectral Poisson
    solve on a grid, and the surface its level through the source points (iso = mean chi(x_i)).

One iteration
    Solve chi (differentiably), mesh its level set by marching cubes (not differentiable),
    draw points s on that mesh, and move each onto the surface as a function of chi:
    q = s - (chi(s) - iso) grad chi(s) / |grad chi(s)|^2 (equal to s in value: s already lies on
    the level; its derivative says how the surface moves where chi changes, the trick that makes
    marching cubes' output differentiable without differentiating marching cubes). The loss is
    the two-sided squared Chamfer distance between the q and the input points; Adam moves the
    source positions and normals.

Coarse to fine
    ``stages`` grids, each twice as fine as the last, ending at the extraction's resolution
    (at most ``max_resolution``); at each new stage the source points are redrawn uniformly on
    the current surface with its normals (SAP's resampling), so they stay spread over the shape
    however the optimisation moved them.

The defaults (measured on the clouds of bench/sap_bench.py; its --sap option reruns a variant)
    PCA normals to start with (the whole normal estimate is a better start on the thinnest
    shapes but costs more than the optimisation); normals stepping forty times faster than the
    positions (at the positions' rate they barely turn in 150 steps, and the wrongly oriented
    normals of thin legs and plates stay wrong); smoothing of 3 voxels (4 is closer on the
    analytic shapes and loses sofa and chair detail, 2 leaves noise bumps); one stage (a coarse
    first stage, resampled, dropped thin parts before the fine one could fit them).

The field
    The final source points solved by the numpy solver on the extraction grid with the last
    stage's smoothing (in world units): a :class:`..poisson.PoissonField`, negative inside. The
    sign is checked against the grid's border (outside), so a run whose normals all turned
    around still meshes the right way out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import NoSurfaceError
from ..runtime import load_torch, resolve_device, set_threads
from ..spec import device_spec, spec, threads_spec
from . import Method, Prepared

INITS = [
    ("pca", "PCA", "Normals of each point's neighbours' best plane, oriented by propagation "
                   "(no refinement)"),
    ("poisson", "Refined", "PCA, then the normal estimate's Poisson refinement rounds"),
    ("estimate", "Estimate", "The whole normal estimate (PCA, orientation, Poisson and, for "
                             "small clouds, Hermite refinement): the slowest start"),
    ("centroid", "Centroid", "Pointing away from the cloud's centre (star-shaped objects "
                             "only)"),
]


@dataclass
class SapSettings:
    iterations: int = spec(150, "Optimisation steps over all stages (each a Poisson solve, a "
                           "coarse mesh of it and a step of Adam)", min=1, max=100000,
                           label="Iterations", cli="--sap-iterations")
    stages: int = spec(1, "Coarse-to-fine grids, each twice as fine as the one before, the last "
                       "at the extraction resolution (or Max Grid)", min=1, max=6,
                       label="Stages", cli="--sap-stages")
    max_resolution: int = spec(128, "Finest grid the optimisation runs on; a finer extraction "
                               "grid meshes the final points with the same smoothing", min=16,
                               max=1024, label="Max Grid", advanced=True,
                               cli="--sap-max-resolution")
    sigma: float = spec(3.0, "Width of the Gaussian smoothing of the solve, in voxels of each "
                        "stage's grid; larger is smoother (for noisier points)", min=0.0,
                        max=50.0, label="Smoothing", cli="--sap-sigma")
    lr: float = spec(5e-4, "Adam step size of the positions, in units of the cloud's half "
                     "size", min=1e-6, max=1.0, label="Step Size", advanced=True,
                     cli="--sap-lr")
    normal_lr: float = spec(2e-2, "Adam step size of the normals (unit vectors to start with)",
                            min=1e-6, max=1.0, label="Normal Step", advanced=True,
                            cli="--sap-normal-lr")
    source_points: int = spec(0, "Source points; 0: as many as the input points", min=0,
                              max=10_000_000, label="Points", advanced=True,
                              cli="--sap-points")
    samples: int = spec(10000, "Points drawn on the current surface each step for the Chamfer "
                        "distance", min=100, max=10_000_000, label="Samples", advanced=True,
                        cli="--sap-samples")
    resample: bool = spec(True, "Redraw the source points on the surface at each new stage",
                          label="Resample", advanced=True, cli="--sap-resample")
    init: str = spec("pca", "Normals the source points start with when the cloud has none",
                     choices=INITS, label="Init Normals", advanced=True, cli="--sap-init")
    device: str = device_spec("Where the optimisation runs", cli="--sap-device")
    threads: int = threads_spec("CPU threads torch uses", cli="--sap-threads")


# ----------------------------------------------------------------------------------------------
# the optimisation


@dataclass
class Optimised:
    """Source points before and after the optimisation, in the caller's coordinates."""

    points: np.ndarray  #: (n, 3) final source positions
    vectors: np.ndarray  #: (n, 3) final normal vectors (length: the area a point stands for)
    sigma_world: float  #: the last stage's smoothing width, in world units
    start_points: np.ndarray
    start_vectors: np.ndarray
    start_sigma_world: float
    losses: list = field(default_factory=list)  #: Chamfer loss of every step (unit frame)
    stages: list = field(default_factory=list)  #: [{"resolution", "iterations", "seconds"}]


def stage_resolutions(resolution: int, ss) -> list[int]:
    """The grid of each stage: halving back from min(resolution, max_resolution), at least 16."""
    top = min(int(resolution), int(ss.max_resolution))
    return [max(16, top >> (ss.stages - 1 - i)) for i in range(ss.stages)]


def stage_iterations(total: int, n_stages: int) -> list[int]:
    """Steps per stage: equal shares, the remainder to the last (the finest)."""
    share = total // n_stages
    out = [share] * n_stages
    out[-1] += total - share * n_stages
    return out


def initial_normals(points: np.ndarray, mode: str, k: int, progress) -> np.ndarray:
    from ..cloud import normals as N

    if mode == "centroid":
        d = points - points.mean(axis=0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    if mode == "estimate":
        return N.estimate_oriented(points, k, progress)[0]
    if mode == "poisson":
        return N.estimate_oriented(points, k, progress, hermite_refine=False)[0]
    return N.estimate_oriented(points, k, progress, refine=0)[0]


def _march(chi: np.ndarray, grid, iso: float):
    """(vertices, faces) of chi's ``iso`` level on ``grid`` (world coordinates)."""
    from skimage.measure import marching_cubes

    if not (float(chi.min()) < iso < float(chi.max())):
        raise NoSurfaceError("no surface found: the optimised indicator has no level set in "
                             "the grid. Try fewer iterations or a smaller step size.")
    verts, faces, _, _ = marching_cubes(chi, level=iso, spacing=(grid.spacing,) * 3)
    return verts + np.asarray(grid.origin), faces


def _sample_mesh(verts, faces, count: int, rng):
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    total = float(areas.sum())
    if not total > 0:
        raise NoSurfaceError("no surface found: the optimised indicator's level set is empty.")
    face = rng.choice(len(faces), size=count, p=areas / total)
    u = rng.random((count, 2))
    flip = u.sum(axis=1) > 1.0
    u[flip] = 1.0 - u[flip]
    t = tri[face]
    return t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0]), total


def optimise(points: np.ndarray, normals: np.ndarray | None, ss, resolution: int,
             padding: float, k: int = 12, seed: int = 0, progress=None) -> Optimised:
    """Fit source points to ``points`` (positions only; ``normals``, when given, start them)
    with the settings ``ss`` (:class:`SapSettings`); the finest grid has ``resolution`` cells
    (capped by ``ss.max_resolution``) along the longest padded side."""
    from scipy.spatial import cKDTree

    from ..fields import dpsr
    from ..fields.poisson import fft_shape, point_areas
    from ..meshing.grid import make_grid
    from ..progress import ensure
    from ..runtime.training import Loop

    torch = load_torch()
    progress = ensure(progress)
    threads = set_threads(ss.threads)
    device = resolve_device(ss.device)
    dtype = torch.float32
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)

    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    target = (points - centre) / half  # the unit frame: steps and losses do not depend on scale
    n_src = ss.source_points or len(points)
    pick = (np.sort(rng.choice(len(points), n_src, replace=False)) if n_src < len(points)
            else np.arange(len(points)))
    if normals is None:
        progress.update("normals", 0.0, detail=f"initial normals ({ss.init})")
        normals = initial_normals(points, ss.init, k, progress)
    start = target[pick]
    start_n = normals[pick] / np.maximum(np.linalg.norm(normals[pick], axis=1, keepdims=True),
                                         1e-300)
    # every source point stands for the same share of the surface (the cloud's total, as the
    # Poisson method measures it); the optimisation then sets each one's own weight
    area = start_area = float(point_areas(target, progress=progress).sum()) / len(start)
    tree = cKDTree(target)
    target_t = torch.as_tensor(target, dtype=dtype, device=device)

    resolutions = stage_resolutions(resolution, ss)
    iterations = stage_iterations(ss.iterations, len(resolutions))
    total = max(1, sum(iterations))
    x = torch.as_tensor(start, dtype=dtype, device=device)
    # the normals are optimised as directions of length about one (so one step size suits
    # positions and normals); each stands for ``area`` of the surface in the solve
    nv = torch.as_tensor(start_n, dtype=dtype, device=device)
    losses, stages = [], []
    loop = Loop(progress, total, phase="optimising")
    sigma_world = 0.0
    start_sigma = None
    for stage, (res, steps) in enumerate(zip(resolutions, iterations, strict=True)):
        t0 = time.perf_counter()
        grid = make_grid(target, res, padding)
        shape = fft_shape(grid, pad=4)
        solver = dpsr.Solver(shape, grid.spacing, ss.sigma, dtype, device)
        if start_sigma is None:
            start_sigma = ss.sigma * grid.spacing
        if stage > 0 and ss.resample:
            x, nv, area = _resample(x, nv * area, grid, shape, solver, n_src, rng, dpsr,
                                    torch)
        x = x.detach().clone().requires_grad_(True)
        nv = nv.detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([{"params": [x], "lr": ss.lr},
                                {"params": [nv], "lr": ss.normal_lr}])
        # cosine decay to a tenth within each stage: Adam's steps are about lr long whatever
        # the gradient, so without it the points keep jittering by lr around their optimum
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda i, n=max(1, steps): 0.1 + 0.45 * (1 + np.cos(np.pi * min(i, n) / n)))
        for _ in range(steps):
            loss = _step(x, nv * area, grid, shape, solver, ss.samples, tree, target_t, rng,
                         dpsr, torch, progress)
            opt.zero_grad()
            loss.backward()
            loop.check()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            loop.stepped(losses[-1], detail=f"grid {res}, step {loop.step + 1} of {total}",
                         shown=losses[-1])
        sigma_world = ss.sigma * grid.spacing
        stages.append({"resolution": res, "iterations": steps,
                       "seconds": time.perf_counter() - t0})
    progress.update("optimising", 1.0, train_loss=losses[-1] if losses else None)
    final = x.detach().cpu().double().numpy() * half + centre
    vectors = nv.detach().cpu().double().numpy() * area * half**2
    return Optimised(points=final, vectors=vectors, sigma_world=sigma_world * half,
                     start_points=start * half + centre,
                     start_vectors=start_n * start_area * half**2,
                     start_sigma_world=start_sigma * half, losses=losses,
                     stages=[dict(s, threads=threads) for s in stages])


def _step(x, nv, grid, shape, solver, samples, tree, target_t, rng, dpsr, torch, progress):
    """One forward pass: the Chamfer loss of the current indicator's surface."""
    from scipy.spatial import cKDTree

    chi = dpsr.indicator(x, nv, grid, shape, solver.sigma_voxels, solver)
    iso = dpsr.sample(chi, grid, x).mean()
    chi_np = chi.detach().cpu().numpy()
    progress.check()
    verts, faces = _march(chi_np, grid, float(iso.detach()))
    s_np, _ = _sample_mesh(verts, faces, samples, rng)
    progress.check()
    s = torch.as_tensor(s_np, dtype=x.dtype, device=x.device)
    with torch.no_grad():
        step = _direction(chi, grid, s, torch, dpsr, unit=False)
    q = s - (dpsr.sample(chi, grid, s) - iso)[:, None] * step
    _, to_target = tree.query(s_np)
    _, to_surface = cKDTree(s_np).query(target_t.cpu().numpy())
    near = target_t[torch.as_tensor(to_target, device=x.device)]
    back = q[torch.as_tensor(to_surface, device=x.device)]
    return ((q - near) ** 2).sum(dim=1).mean() + ((target_t - back) ** 2).sum(dim=1).mean()


def _direction(chi, grid, s, torch, dpsr, unit: bool):
    """grad chi / |grad chi| (``unit``) or grad chi / |grad chi|^2 at the points ``s``, by
    central differences of the trilinear indicator one voxel apart (only where it is needed,
    not over the whole lattice)."""
    h = grid.spacing
    chi = chi.detach()
    g = torch.empty_like(s)
    for a in range(3):
        e = torch.zeros(3, dtype=s.dtype, device=s.device)
        e[a] = h
        g[:, a] = (dpsr.sample(chi, grid, s + e) - dpsr.sample(chi, grid, s - e)) / (2 * h)
    g2 = (g * g).sum(dim=1, keepdim=True).clamp(min=1e-30)
    return g / g2.sqrt() if unit else g / g2


def _resample(x, nv, grid, shape, solver, count, rng, dpsr, torch):
    """Source points redrawn uniformly on the current surface (on ``grid``), with its unit
    unit normals (the indicator's gradient), and the equal share of its area each stands
    for."""
    with torch.no_grad():
        chi = dpsr.indicator(x, nv, grid, shape, solver.sigma_voxels, solver)
        iso = float(dpsr.sample(chi, grid, x).mean())
        verts, faces = _march(chi.cpu().numpy(), grid, iso)
        s_np, area = _sample_mesh(verts, faces, count, rng)
        s = torch.as_tensor(s_np, dtype=x.dtype, device=x.device)
        n = _direction(chi, grid, s, torch, dpsr, unit=True)
    return s, n, area / count


def indicator_field(points: np.ndarray, vectors: np.ndarray, grid, sigma_world: float):
    """(PoissonField on ``grid``, flipped) of oriented source points: the numpy solve, the iso
    at the points, the scale of the mean gradient there, negative inside (the border of the
    grid is outside; ``flipped`` says whether the sign had to be turned to make it so)."""
    from ..fields.poisson import PoissonField, fft_shape, sample_trilinear, solve_numpy, splat

    shape = fft_shape(grid, pad=4)
    v = splat(points, vectors, grid, shape)
    chi = solve_numpy(v, grid.spacing, sigma_world / grid.spacing)
    del v
    chi = np.ascontiguousarray(chi[: grid.shape[0], : grid.shape[1], : grid.shape[2]])
    iso = float(sample_trilinear(chi, grid, points).mean())
    border = np.concatenate([chi[[0, -1]].ravel(), chi[:, [0, -1]].ravel(),
                             chi[:, :, [0, -1]].ravel()])
    flipped = bool(np.median(border) < iso)
    if flipped:
        chi, iso = -chi, -iso
    gx, gy, gz = np.gradient(chi, grid.spacing)
    gmag = np.sqrt(sample_trilinear(gx, grid, points) ** 2 + sample_trilinear(gy, grid, points)
                   ** 2 + sample_trilinear(gz, grid, points) ** 2)
    del gx, gy, gz
    scale = float(np.mean(gmag)) if np.mean(gmag) > 0 else 1.0
    return PoissonField(chi, grid, iso, scale), flipped


# ----------------------------------------------------------------------------------------------
# the method record

#: bytes per lattice point of the optimisation's periodic domain at its peak: the splat, its
#: half spectrum, the three transfer functions, the indicator and the gradients of the backward
#: pass (peak RSS of a run at grids 128 and 192 stayed under this, with some margin)
OPT_BYTES = 120
#: what loading torch and its kernels takes by itself
TORCH_BYTES = 300 << 20


def memory(n_points: int, grid_bytes: int, settings) -> dict:
    from ..meshing.grid import NORMALS_BYTES, TREE_BYTES

    ss = settings.sap
    res = min(settings.resolution, ss.max_resolution)
    lattice = (res + 9) ** 3  # the padded FFT domain (a cube at most)
    n_src = ss.source_points or n_points
    per_point = TREE_BYTES * n_points + 200 * (n_src + ss.samples)
    stages = {"optimisation": OPT_BYTES * lattice + per_point + TORCH_BYTES,
              "grid": grid_bytes + TREE_BYTES * n_points}
    if settings.normals == "given":  # the initial normals are estimated here
        stages["initial normals"] = NORMALS_BYTES * n_points
        if ss.init in ("poisson", "estimate"):  # as budget.estimate_job counts the estimate
            from ..cloud.normals import HERMITE_MAX_POINTS, refine_resolution

            stages["initial normals"] += 96 * (refine_resolution(n_points) + 1) ** 3
            if ss.init == "estimate" and n_points <= HERMITE_MAX_POINTS:
                stages["initial normals"] += 2 * 8 * (4 * n_points + 4) ** 2
    return stages


def prepare(job) -> Prepared:
    ss = job.settings.sap
    t0 = time.perf_counter()
    job.progress.update("optimising", 0.0)
    result = optimise(job.points, job.normals, ss, job.settings.resolution,
                      job.settings.padding, k=job.settings.normal_neighbors,
                      seed=job.settings.seed, progress=job.progress)
    t_opt = time.perf_counter() - t0
    field_fn, flipped = indicator_field(result.points, result.vectors, job.grid,
                                        result.sigma_world)
    stats = {"sap": {"loss_start": result.losses[0] if result.losses else None,
                     "loss_end": result.losses[-1] if result.losses else None,
                     "stages": result.stages, "source_points": len(result.points),
                     "init": "given" if job.normals is not None else ss.init,
                     "flipped": flipped, "iso": field_fn.iso}}
    return Prepared(field=field_fn, stats=stats,
                    timings={"optimise": t_opt, "solve": time.perf_counter() - t0 - t_opt})


METHOD = Method(
    id="sap", label="Shape As Points",
    description="Oriented points fitted to the cloud through a differentiable Poisson solve "
                "(needs torch, no normals)",
    settings=SapSettings, prepare=prepare, memory=memory, requires=("torch",),
    needs_normals=False, grid_bytes=96,
    phases={"cleaning": 0.01, "normals": 0.04, "optimising": 0.85, "evaluating grid": 0.06,
            "meshing": 0.04},
)
