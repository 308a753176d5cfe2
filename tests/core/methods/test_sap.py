"""The differentiable Poisson solver (core/fields/dpsr.py) and the Shape As Points method (core, no
bpy; needs torch)."""

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.eval import metrics as M
from blender_sdf_recon.core.fields import poisson
from blender_sdf_recon.core.meshing import extract
from blender_sdf_recon.core.meshing.grid import make_grid

torch = pytest.importorskip("torch")
from blender_sdf_recon.core.fields import dpsr  # noqa: E402
from blender_sdf_recon.core.methods import sap  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread):
    """Every test here runs torch on one thread (see conftest)."""


def test_the_torch_solver_gives_the_numpy_indicator():
    p, n = shapes.sample("torus", 1500, seed=1)
    areas = poisson.point_areas(p)
    grid = make_grid(p, 40, 0.1)
    shape = poisson.fft_shape(grid, pad=4)
    v = poisson.splat(p, n * areas[:, None], grid, shape)
    want = poisson.solve_numpy(v, grid.spacing, 1.5)[: grid.shape[0], : grid.shape[1],
                                                      : grid.shape[2]]
    tp, tv = torch.from_numpy(p), torch.from_numpy(n * areas[:, None])
    assert np.abs(dpsr.splat(tp, tv, grid, shape).numpy() - v).max() < 1e-12
    got = dpsr.indicator(tp, tv, grid, shape, 1.5).numpy()
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-6 * np.abs(want).max()
    # the optimisation's solver (its kernel computed once), on even and odd domains
    for domain in (shape, (45, 45, 27)):
        solver = dpsr.Solver(domain, grid.spacing, 1.5, torch.float64)
        ref = poisson.solve_numpy(poisson.splat(p, n * areas[:, None], grid, domain),
                                  grid.spacing, 1.5)[: grid.shape[0], : grid.shape[1],
                                                     : grid.shape[2]]
        mine = dpsr.indicator(tp, tv, grid, domain, 1.5, solver=solver).numpy()
        assert np.abs(mine - ref).max() < 1e-6 * np.abs(ref).max()
    # float32, the optimisation's precision, too
    got32 = dpsr.indicator(tp.float(), tv.float(), grid, shape, 1.5).numpy()
    assert np.abs(got32 - want).max() < 1e-4 * np.abs(want).max()
    # trilinear sampling (off the lattice and beyond its border) and the lattice gradient
    chi = np.ascontiguousarray(want).astype(np.float64)
    q = np.vstack([p + 0.02 * np.random.default_rng(0).normal(size=p.shape),
                   [[5.0, 5.0, 5.0], [-5.0, 0.0, 0.0]]])
    assert np.allclose(dpsr.sample(torch.from_numpy(chi), grid, torch.from_numpy(q)).numpy(),
                       poisson.sample_trilinear(chi, grid, q), rtol=0, atol=1e-12)
    assert np.allclose(dpsr.gradient(torch.from_numpy(chi), grid.spacing).numpy(),
                       np.stack(np.gradient(chi, grid.spacing)), rtol=0, atol=1e-9)


@pytest.mark.parametrize("domain", [(16, 14, 12), (15, 13, 21)])
@pytest.mark.parametrize("own_solver", [False, True])
def test_gradients_match_finite_differences(domain, own_solver):
    """d(loss)/d(positions) and d(loss)/d(normals) of a loss through splat, solve and
    sampling, against central differences in float64 (torch.autograd.gradcheck): autograd
    through :func:`dpsr.solve`, and :class:`dpsr.Solver`'s own backward pass (the mirrored
    kernel), on an even and an odd periodic domain."""
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.6, 0.6, size=(12, 3))
    n = rng.normal(size=(12, 3))
    grid = make_grid(np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), 10, 0.0, multiple=1)
    solver = dpsr.Solver(domain, grid.spacing, 1.0, torch.float64) if own_solver else None
    q = torch.from_numpy(rng.uniform(-0.9, 0.9, size=(30, 3)))
    w = torch.from_numpy(rng.normal(size=30))

    def loss(points, normals):
        chi = dpsr.indicator(points, normals, grid, domain, 1.0, solver=solver)
        return (w * dpsr.sample(chi, grid, q)).sum() + dpsr.sample(chi, grid, points).sum()

    points = torch.from_numpy(p).requires_grad_(True)
    normals = torch.from_numpy(n).requires_grad_(True)
    assert torch.autograd.gradcheck(loss, (points, normals), eps=1e-6, atol=1e-7, rtol=1e-5)
    # the gradient is not trivially zero in either argument
    gp, gn = torch.autograd.grad(loss(points, normals), (points, normals))
    assert gp.abs().max() > 1e-3 and gn.abs().max() > 1e-3


def noisy_sphere(count=2000, seed=1):
    """Points on the unit sphere, positions only, noise 0.5 % of the diameter."""
    p, _ = shapes.sample("sphere", count, seed=seed)
    return p + np.random.default_rng(seed + 7).normal(scale=0.005 * 2.0, size=p.shape)


def chamfer_to_sphere(points, vectors, grid, sigma_world):
    field, flipped = sap.indicator_field(points, vectors, grid, sigma_world)
    mesh, _ = extract.extract_surface(field, grid)
    return M.evaluate(mesh, M.Sphere((0.0, 0.0, 0.0), 1.0), samples=20_000,
                      emd_samples=0)["chamfer_l1"], field, flipped


@pytest.mark.slow
def test_optimisation_brings_a_noisy_sphere_closer_and_keeps_it_outward():
    p = noisy_sphere()
    ss = sap.SapSettings(iterations=60, samples=4000, threads=1)
    r = sap.optimise(p, None, ss, 48, 0.1, seed=0)
    grid = make_grid(p, 48, 0.1)
    start, _, _ = chamfer_to_sphere(r.start_points, r.start_vectors, grid,
                                    r.start_sigma_world)
    end, field, flipped = chamfer_to_sphere(r.points, r.vectors, grid, r.sigma_world)
    assert end < 0.9 * start, (start, end)
    assert end < 0.003  # 0.3 % of the radius, with noise of 1 %
    assert not flipped
    values, _ = field(np.array([[0.0, 0.0, 0.0], [1.15, 0.0, 0.0], [0.0, -1.15, 0.0]]))
    assert values[0] < 0 and (values[1:] > 0).all()
    assert len(r.losses) == 60 and all(np.isfinite(r.losses))


@pytest.mark.slow
def test_reconstruct_and_the_cli_run_on_positions_only(tmp_path):
    p = noisy_sphere(800, seed=2)
    s = core.ReconstructionSettings(method="sap", resolution=32)
    s.sap.iterations, s.sap.samples, s.sap.threads = 20, 2000, 1
    r = core.reconstruct(p, None, s)
    radius = np.linalg.norm(r.mesh.vertices, axis=1)
    assert np.abs(radius - 1).max() < 0.05
    assert r.mesh.is_closed() and r.mesh.signed_volume() > 0
    assert r.stats["sap"]["init"] == "pca" and not r.stats["sap"]["flipped"]
    src = tmp_path / "cloud.xyz"
    core.write_points_text(src, p, None)
    out = tmp_path / "out.ply"
    proc = subprocess.run([sys.executable, "-m", "blender_sdf_recon", "reconstruct", str(src),
                           "--method", "sap", "-o", str(out), "--resolution", "32",
                           "--sap-iterations", "20", "--sap-samples", "2000",
                           "--sap-threads", "1", "-q"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    mesh = core.read_mesh(out)
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.05


def test_cancel_stops_the_optimisation_promptly():
    from blender_sdf_recon.core import jobs

    p = noisy_sphere(2000, seed=4)
    s = core.ReconstructionSettings(method="sap", resolution=128)
    s.sap.iterations, s.sap.threads = 10_000, 1
    job = jobs.start("sap-cancel-test", lambda progress: core.reconstruct(p, None, s, progress))
    deadline = time.time() + 60
    while "step 3 " not in job.progress.snapshot()[1].detail and time.time() < deadline:
        time.sleep(0.05)
    assert "step 3 " in job.progress.snapshot()[1].detail
    t0 = time.time()
    assert job.cancel(timeout=5.0)
    assert time.time() - t0 < 1.0
    assert job.cancelled and job.result is None
    assert not [t for t in threading.enumerate() if t.name == "sdf_recon:sap-cancel-test"]
    jobs.forget(job)
