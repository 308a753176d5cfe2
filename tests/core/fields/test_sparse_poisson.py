"""The narrow-band Poisson solver (core/fields/sparse_poisson.py) and the automatic resolution: the
sparse field agrees with the dense solve where both fit, its mesh is closed, it is chosen by
'auto' above 256 cells, the resolution follows the point spacing and the memory limit, and the
memory estimate is close to the measured peak."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT, SHARED

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import Cancelled, SDFReconError
from blender_sdf_recon.core.fields import poisson
from blender_sdf_recon.core.fields import sparse_poisson as sp
from blender_sdf_recon.core.meshing import budget, extract
from blender_sdf_recon.core.meshing import grid as gridmod
from blender_sdf_recon.core.progress import Progress


def _bunny():
    cloud = core.read_points(SHARED / "bunny-1000.pts")
    return cloud.points - cloud.points.mean(axis=0), cloud.normals


def _open_edges(mesh) -> int:
    f = mesh.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts != 2).sum())


@pytest.fixture(scope="module")
def both(request):
    """Dense and sparse solves of bunny-1000 on one 192 grid, the sparse one coarsened 4x (the
    solve alone: the sparse solver's fit to the points is tested below)."""
    p, n = _bunny()
    g = gridmod.make_grid(p, 192, 0.1)
    s = core.ReconstructionSettings(method="poisson", resolution=192)
    s.poisson.fit = 0.0
    dense, _ = poisson.prepare_field(p, n, g, s)
    old = sp.COARSE_CELLS
    sp.COARSE_CELLS = 48
    try:
        sparse, info = sp.prepare_field(p, n, g, s)
    finally:
        sp.COARSE_CELLS = old
    return p, n, g, dense, sparse, info


def test_the_sparse_field_agrees_with_the_dense_solve_near_the_surface(both):
    p, n, g, dense, sparse, info = both
    assert info["poisson"]["coarse_ratio"] == 4 and info["poisson"]["solver"] == "sparse"
    values = dense.lattice_values(g)
    B = sparse.block
    diffs = []
    for key, arr in sparse.blocks.items():
        lo = np.asarray(key) * B
        sl = tuple(slice(lo[a], min(lo[a] + B + 1, g.shape[a])) for a in range(3))
        d = values[sl]
        s = (arr[: d.shape[0], : d.shape[1], : d.shape[2]] - sparse.iso) / sparse.scale
        near = np.abs(d) < 2 * g.spacing
        diffs.append(np.abs(s - d)[near] / g.spacing)
    diffs = np.concatenate(diffs)
    assert len(diffs) > 10_000
    # in voxels: the zero level moves by these amounts at most (measured 0.002 / 0.03)
    assert diffs.mean() < 0.01 and diffs.max() < 0.1, (diffs.mean(), diffs.max())
    # the callable form gives the same values (off-lattice too)
    q = p[:200] + 0.3 * g.spacing
    a, _ = sparse(q)
    b, _ = dense(q)
    assert np.abs(a - b).max() / g.spacing < 0.1


def test_the_sparse_mesh_is_closed_and_matches_the_dense_one(both):
    p, n, g, dense, sparse, _ = both
    mesh, stats = sparse.extract(g)
    ref, _ = extract.extract_surface(dense, g)
    assert _open_edges(mesh) == 0
    assert abs(mesh.area() / ref.area() - 1) < 1e-3
    assert abs(mesh.signed_volume() / ref.signed_volume() - 1) < 1e-3
    assert mesh.signed_volume() > 0  # outward faces


@pytest.mark.slow
def test_a_hole_in_the_points_is_closed_like_the_dense_solve_closes_it(monkeypatch):
    """Blocks with no point nearby are solved where the coarse surface passes, so Poisson's
    closing surface is meshed there too (here: a sphere with a cap cut away)."""
    p, n = shapes.sample("sphere", 20_000, seed=0)
    keep = p[:, 2] < 0.6
    p, n = p[keep], n[keep]
    monkeypatch.setattr(sp, "COARSE_CELLS", 48)
    meshes = {}
    r = None
    for solver in ("sparse", "dense"):
        s = core.ReconstructionSettings(method="poisson", resolution=192)
        s.poisson.solver = solver
        s.poisson.fit = 0.0  # the solves compared alone
        if solver == "dense":
            # the closing surface is weakly determined: it depends on the periodic domain
            # (how near the shape's periodic images are), so the dense solve gets the coarse
            # level's domain, in fine cells
            coarse = r.stats["poisson"]["coarse_fft_shape"]
            ratio = r.stats["poisson"]["coarse_ratio"]
            domain = tuple(c * ratio for c in coarse)
            monkeypatch.setattr(poisson, "fft_shape", lambda grid, pad=0, d=domain: d)
        r = core.reconstruct(p, n, s)
        assert r.stats["poisson"]["solver"] == solver
        meshes[solver] = r.mesh
    sparse, dense = meshes["sparse"], meshes["dense"]
    assert _open_edges(sparse) == 0
    voxel = 2.4 / 192
    top = sparse.vertices[:, 2].max()
    assert top > 0.6 + voxel  # the hole is closed above the cut, not left open
    assert abs(top - dense.vertices[:, 2].max()) < 0.1 * voxel
    assert abs(sparse.area() / dense.area() - 1) < 1e-3


@pytest.mark.slow
def test_auto_picks_the_sparse_solver_above_192_cells_and_the_setting_overrides():
    p, n = shapes.sample("torus", 3000, seed=0)
    small = core.reconstruct(p, n, core.ReconstructionSettings(method="poisson",
                                                               resolution=192))
    assert small.stats["poisson"]["solver"] == "dense"
    big = core.reconstruct(p, n, core.ReconstructionSettings(method="poisson", resolution=320))
    assert big.stats["poisson"]["solver"] == "sparse"
    forced = core.ReconstructionSettings(method="poisson", resolution=320)
    forced.poisson.solver = "dense"
    assert core.reconstruct(p, n, forced).stats["poisson"]["solver"] == "dense"
    with pytest.raises(SDFReconError, match="solver"):
        bad = core.ReconstructionSettings(method="poisson")
        bad.poisson.solver = "octree"
        core.validate(bad)


@pytest.mark.parametrize("phase", ["coarse", "block", "fitting"])
@pytest.mark.slow
def test_cancel_stops_the_sparse_solve_within_a_second(phase):
    import threading

    p, n = shapes.sample("torus", 200_000, seed=0)
    g = gridmod.make_grid(p, 768, 0.1)
    s = core.ReconstructionSettings(method="poisson", resolution=768)
    progress = Progress()
    out = {}

    def run():
        try:
            sp.prepare_field(p, n, g, s, progress)
        except Cancelled:
            out["cancelled"] = time.perf_counter()

    worker = threading.Thread(target=run)
    worker.start()
    deadline = time.perf_counter() + 120
    while phase not in progress.snapshot()[1].detail and time.perf_counter() < deadline:
        time.sleep(0.01)
    assert phase in progress.snapshot()[1].detail  # the cancel lands in the phase named
    t0 = time.perf_counter()
    progress.cancel()
    worker.join(30)
    assert "cancelled" in out and out["cancelled"] - t0 < 1.0


# --- the automatic resolution ----------------------------------------------------------------

def test_auto_follows_the_point_spacing_and_the_method():
    s = core.ReconstructionSettings(method="poisson")
    assert s.resolution == 0  # the default
    box = np.array([[0, 0, 0], [1.0, 1.0, 0.8]])
    # the documented rule: 1.4 cells per typical spacing along the padded longest side
    assert budget.auto_resolution(box, 1000, s, spacing=1.2 / 1024 * 1.4) == 1024
    assert budget.auto_resolution(box, 1000, s, spacing=1.2 / 500 * 1.4) == 512
    assert budget.auto_resolution(box, 500, s, spacing=0.05) == 192  # Poisson's floor
    assert budget.auto_resolution(box, 10**9, s, spacing=1e-5,) <= 2048  # the ceiling
    # from the count alone (before cleaning has measured the spacing): denser, finer
    a, b = (budget.auto_resolution(box, k, s) for k in (100_000, 2_000_000))
    assert 192 <= a < b
    s.method = "tangent"
    assert budget.auto_resolution(box, 500, s, spacing=0.05) == 128
    s.method = "neural"
    assert budget.auto_resolution(box, 1000, s, spacing=1e-4) == 256  # a network's ceiling


def test_auto_stays_within_the_memory_limit():
    box = np.array([[0, 0, 0], [1.0, 1.0, 1.0]])
    s = core.ReconstructionSettings(method="tangent", max_memory_gb=0.5)
    res = budget.auto_resolution(box, 100_000, s, spacing=1e-4)
    assert 128 <= res < 1024
    s.resolution = res
    g = gridmod.make_grid(box, res, s.padding)
    assert gridmod.job_total(budget.estimate_job(100_000, g, s)) <= 0.5 * 1024**3


def test_a_reconstruction_reports_the_resolution_it_chose():
    p, n = shapes.sample("sphere", 2000, seed=0)
    r = core.reconstruct(p, n, core.ReconstructionSettings(method="poisson"))
    assert r.stats["resolution_auto"] == r.settings.resolution >= 128
    assert max(r.stats["grid_shape"]) - 1 >= r.settings.resolution


def test_the_command_line_takes_auto_and_refuses_tiny_grids(tmp_path):
    from blender_sdf_recon import cli

    src = tmp_path / "s.pts"
    p, n = shapes.sample("sphere", 500, seed=0)
    core.write_points(src, p, n)
    ns = cli.build_parser().parse_args(["reconstruct", str(src), "--resolution", "auto",
                                        "--out", str(tmp_path / "o.ply")])
    assert cli.settings_from_args(ns).resolution == 0
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["reconstruct", str(src), "--resolution", "fine",
                                       "--out", str(tmp_path / "o.ply")])
    bad = core.ReconstructionSettings(resolution=4)
    with pytest.raises(SDFReconError, match="0 .automatic. or 8 to 2048"):
        core.validate(bad)


# --- memory: the estimate within 25 % of the measured peak -----------------------------------

PEAK = """
import json, sys
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
n, res = int(sys.argv[1]), int(sys.argv[2])
p, normals = shapes.sample("torus", n, seed=0)
settings = core.ReconstructionSettings(method="poisson", resolution=res)
before = hwm()
result = core.reconstruct(p, normals, settings)
after = hwm()
print(json.dumps({"peak": after - before, "estimate": result.stats["memory_estimate_bytes"],
                  "points_bytes": p.nbytes + normals.nbytes,
                  "solver": result.stats["poisson"].get("solver")}))
"""


@pytest.mark.slow
def test_the_sparse_estimate_is_within_a_quarter_of_the_measured_peak():
    proc = subprocess.run([sys.executable, "-c", PEAK, "300000", "768"], capture_output=True,
                          text=True, timeout=600, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    measured = m["peak"] + m["points_bytes"]
    print(m, measured)
    assert m["solver"] == "sparse"
    assert abs(m["estimate"] - measured) <= 0.25 * measured, (m, measured)


@pytest.mark.slow
def test_cancel_stops_the_block_meshing_within_a_second():
    import threading

    p, n = shapes.sample("torus", 100_000, seed=0)
    g = gridmod.make_grid(p, 768, 0.1)
    s = core.ReconstructionSettings(method="poisson", resolution=768)
    field, _ = sp.prepare_field(p, n, g, s)
    progress = Progress()
    out = {}

    def run():
        try:
            field.extract(g, progress)
        except Cancelled:
            out["cancelled"] = time.perf_counter()

    worker = threading.Thread(target=run)
    worker.start()
    deadline = time.perf_counter() + 60
    while "block" not in progress.snapshot()[1].detail and time.perf_counter() < deadline:
        time.sleep(0.005)
    assert "block" in progress.snapshot()[1].detail  # meshing the blocks, not yet done
    t0 = time.perf_counter()
    progress.cancel()
    worker.join(30)
    assert "cancelled" in out and out["cancelled"] - t0 < 1.0


def _two_spheres():
    # the small one inside the large one's bounding box (cleaning keeps it: not detached)
    return shapes.union(shapes.sphere((0.0, 0.0, 0.0), 0.5), shapes.sphere(SMALL, 0.08))


SMALL = (0.4, 0.4, 0.25)


@pytest.fixture(scope="module")
def sphere_fits():
    """A dense cloud on a large and a small sphere: the solve's Gaussian moves a surface by
    an amount that grows with its curvature, so one iso level cannot serve both (it follows
    the large one, which has most of the points); sparse solver at 256, fit off and on."""
    p, n = shapes.sample(_two_spheres(), 50_000, seed=3, bound=1.0, resolution=256)
    out = {}
    for fit in (0.0, 0.75):
        s = core.ReconstructionSettings(method="poisson", resolution=256)
        s.poisson.solver = "sparse"
        s.poisson.fit = fit
        out[fit] = core.reconstruct(p, n, s)
    return out


@pytest.mark.slow
def test_the_fit_pulls_the_surface_onto_a_dense_cloud(sphere_fits):
    shape = _two_spheres()
    err = {}
    for fit, r in sphere_fits.items():
        v = r.mesh.vertices
        small = np.linalg.norm(v - np.asarray(SMALL), axis=1) < 0.15
        assert small.sum() > 1000
        err[fit] = float(np.abs(shape(v[small])).mean())
    voxel = sphere_fits[0.0].stats["voxel_size"]
    # the solve's bias, in voxels, and what the fit leaves of it (measured 0.044 -> 0.010)
    assert err[0.0] / voxel > 0.02, err
    assert err[0.75] < 0.5 * err[0.0], err
    fitted = sphere_fits[0.75]
    assert fitted.stats["poisson"]["fit_voxels"] == 0.75
    assert fitted.stats["poisson"]["seconds_fit"] > 0
    assert _open_edges(fitted.mesh) == 0  # the blocks still weld


@pytest.mark.slow
def test_the_fit_moves_the_surface_by_at_most_its_clamp(sphere_fits):
    from blender_sdf_recon.core.meshing.mesh import MeshDistance

    before, after = sphere_fits[0.0].mesh, sphere_fits[0.75].mesh
    voxel = sphere_fits[0.0].stats["voxel_size"]
    d, _, _ = MeshDistance(before).query(after.vertices)
    # FIT_CLAMP voxels, plus marching cubes' own linear interpolation between lattice values
    assert d.max() / voxel < sp.FIT_CLAMP + 0.05, d.max() / voxel


@pytest.mark.slow
def test_the_fit_leaves_the_surface_across_a_hole_alone(monkeypatch):
    """Where Poisson closes a hole there are no points to fit: the field more than the fit's
    reach from every point is the unfitted solve's, bit for bit."""
    from scipy.spatial import cKDTree

    p, n = shapes.sample("sphere", 40_000, seed=1)
    keep = p[:, 2] < 0.6
    p, n = p[keep], n[keep]
    fields = {}
    for fit in (0.0, 0.75):
        s = core.ReconstructionSettings(method="poisson", resolution=256)
        s.poisson.solver = "sparse"
        s.poisson.fit = fit
        g = gridmod.make_grid(p, 256, 0.1)
        fields[fit], _ = sp.prepare_field(p, n, g, s)
    plain, fitted = fields[0.0], fields[0.75]
    tree = cKDTree(p)
    B = plain.block
    far = moved_far = near_moved = 0
    for key, arr in plain.blocks.items():
        lo = np.asarray(key) * B
        idx = np.stack(np.meshgrid(*[np.arange(B + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        world = np.asarray(g.origin) + (lo + idx) * g.spacing
        # the blur is separable, truncated per axis: its reach is a cube (Chebyshev distance)
        dist, _ = tree.query(world, p=np.inf, distance_upper_bound=5 * g.spacing)
        diff = (fitted.blocks[key] - arr).ravel() != 0
        # the blur's reach (3 widths, whole voxels) and the splat's cell
        beyond = dist > (np.ceil(3 * 0.75) + 1) * g.spacing
        far += beyond.sum()
        moved_far += (diff & beyond).sum()
        near_moved += (diff & ~beyond).sum()
    assert far > 1000 and near_moved > 1000
    assert moved_far == 0


def test_the_point_cells_find_exactly_the_points_of_a_box():
    """The solver reads a padded box's points from the 8-voxel cells it overlaps (points
    sorted by cell once): the same points as testing every point, at the grid's edges and
    for points outside it (counted in the nearest cell) too."""
    rng = np.random.default_rng(4)
    nc = np.array([8, 6, 4])  # cells a side: 64 x 48 x 32 voxels
    u = rng.uniform(-5, 70, size=(20_000, 3)) * np.array([1.0, 0.75, 0.5])
    u[:50] = np.floor(u[:50])  # points exactly on cell faces
    cells = sp._PointCells(u, nc)
    us = u[cells.order]
    for lo, hi in [((-9, -9, -9), (44, 44, 44)), ((23, 7, 0), (62, 46, 31)),
                   ((56, 40, 24), (109, 93, 77)), ((8, 8, 8), (16, 16, 16)),
                   ((80, 0, 0), (90, 10, 10))]:
        lo, hi = np.array(lo), np.array(hi)
        got, _ = cells.within(us, lo, hi)
        ul = us - lo
        want = np.flatnonzero(((ul >= 0) & (ul < hi - lo)).all(axis=1))
        assert np.array_equal(got, want), (lo, hi)
    # a block's own points: the cells of the block, every point in exactly one block
    owned = [cells.among(np.array(b) * 4, np.array(b) * 4 + 3)
             for b in np.ndindex(2, 2, 1)]
    assert np.array_equal(np.sort(np.concatenate(owned)), np.arange(len(u)))


def test_the_fit_narrows_where_the_grid_is_coarser_than_the_spacing_calls_for():
    """The fit's width is in voxels of the grid the points' spacing calls for: the automatic
    resolution's grid keeps the setting, a coarser one (10 M points, where the automatic
    resolution stops at 2,048) narrows it in proportion, a finer one keeps it."""
    p, _ = shapes.sample("sphere", 200_000, seed=0)
    areas = poisson.point_areas(p)
    typical = float(np.median(np.sqrt(areas / np.pi)))
    s = core.ReconstructionSettings(method="poisson", max_memory_gb=64)
    res = budget.auto_resolution(p, len(p), s, typical)
    assert 256 < res < 2048  # not at a bound: the spacing chose it
    auto = gridmod.make_grid(p, res, s.padding).spacing
    assert sp.fit_width(0.75, areas, auto) == 0.75
    assert sp.fit_width(0.75, areas, auto / 2) == 0.75
    called_for = typical / gridmod.AUTO_VOXELS_PER_SPACING
    assert sp.fit_width(0.75, areas, 2 * called_for) == pytest.approx(0.375)
    assert sp.fit_width(0.75, areas, 1.5 * called_for) == pytest.approx(0.5)
    assert sp.fit_width(0.0, areas, 2 * called_for) == 0.0
