"""Poisson reconstruction, normal estimation and repair, PLY/XYZ clouds (core, no bpy)."""

import numpy as np
import pytest
from conftest import write_text
from scipy.spatial import cKDTree

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import normals as N
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import InputFileError, MissingNormalsError
from blender_sdf_recon.core.eval import metrics as M
from blender_sdf_recon.core.fields import poisson
from blender_sdf_recon.core.fields.tangent import mean_spacing


def poisson_mesh(points, normals, **kw):
    s = core.ReconstructionSettings(method="poisson", resolution=kw.pop("resolution", 128))
    for key, value in kw.items():
        setattr(s.poisson, key, value)
    return core.reconstruct(points, normals, s)


def test_poisson_sphere_within_one_percent_and_outward(shared_data):
    sparse = core.read_points(shared_data("sphere.pts"))
    # 3,000 points: every vertex within 1%; the 152-point file: mean within 1%, and the
    # surface bulges at most 1.5% between points 0.29 rad apart
    for (points, normals), worst in [(shapes.sample("sphere", 3000, seed=2), 0.01),
                                     ((sparse.points, sparse.normals), 0.015)]:
        r = poisson_mesh(points, normals)
        radius = np.linalg.norm(r.mesh.vertices, axis=1)
        assert np.abs(radius - 1.0).max() < worst
        assert abs(radius.mean() - 1.0) < 0.01
        assert r.mesh.is_closed() and r.mesh.signed_volume() > 0
        centres = r.mesh.triangles().mean(axis=1)
        assert (np.einsum("ij,ij->i", r.mesh.face_normals(), centres) > 0).all()


def test_iso_level_is_the_mean_indicator_at_the_points():
    p, n = shapes.sample("torus", 2000, seed=3)
    s = core.ReconstructionSettings(method="poisson", resolution=96)
    g = core.make_grid(p, s.resolution, s.padding)
    field, info = poisson.prepare_field(p, n, g, s)
    values, _ = field(p + 1e-7)  # off-lattice: trilinear
    assert abs(float(values.mean())) < 1e-3
    assert info["poisson"]["iso"] == pytest.approx(field.iso)
    # inside negative, outside positive, like an SDF
    inside = np.array([[0.7, 0.0, 0.0]])
    outside = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    assert field(inside)[0][0] < 0 and (field(outside)[0] > 0).all()


@pytest.mark.slow
def test_poisson_on_the_bunny_beats_the_open3d_figures(shared_data):
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    gt = core.read_mesh(shared_data("bunny_gt.ply"))
    r = poisson_mesh(cloud.points, cloud.normals)
    m1 = M.evaluate(r.mesh, gt, samples=50_000, emd_samples=0)
    m05 = M.evaluate(r.mesh, gt, samples=50_000, emd_samples=0, tau_rel=0.005)
    # Open3D screened Poisson (depth 8), as measured when the method landed: 0.23 %, 0.956,
    # 0.91. The bound is what this code measures (0.1106 %, 0.9762, 0.9872 at resolution 128,
    # seeded sampling), with a small margin, so a regression well short of the Open3D figures
    # already fails
    assert m1["chamfer_l1_rel"] <= 0.00125
    assert m1["normal_consistency"] >= 0.972
    assert m05["fscore"] >= 0.98


def test_trimming_removes_the_invented_cap_of_an_open_cloud():
    p, n = shapes.sample("sphere", 3000, seed=4)
    keep = p[:, 2] > 0
    p, n = p[keep], n[keep]
    spacing = mean_spacing(p)
    closed = poisson_mesh(p, n, resolution=96).mesh
    trimmed = poisson_mesh(p, n, resolution=96, trim=True, trim_distance=3.0).mesh
    far = cKDTree(p).query(closed.triangles().mean(axis=1))[0]
    assert far.max() > 10 * spacing  # Poisson closes the hemisphere with a cap
    left = cKDTree(p).query(trimmed.triangles().mean(axis=1))[0]
    assert left.max() <= 3.0 * spacing + 1e-9
    assert trimmed.num_faces < closed.num_faces and trimmed.boundary_edge_count() > 0
    # the measured surface is kept
    assert trimmed.vertices[:, 2].min() > -0.1


def test_torch_fft_path_matches_numpy():
    torch = pytest.importorskip("torch")
    assert torch is not None
    p, n = shapes.sample("torus", 1500, seed=5)
    g = core.make_grid(p, 48, 0.1)
    shape = poisson.fft_shape(g, 4)
    v = poisson.splat(p, n, g, shape)
    a = poisson.solve_numpy(v, g.spacing, 1.0)
    b = poisson.solve_torch(v.astype(np.float32), g.spacing, 1.0, "cpu")
    assert np.abs(a - b).max() < 1e-4 * np.abs(a).max()


@pytest.mark.parametrize("hermite, count", [(False, 2000), (True, 1000)])
@pytest.mark.slow
def test_estimated_normals_on_a_sphere_within_five_degrees(hermite, count):
    p, truth = shapes.sample("sphere", count, seed=6)
    est, report = N.estimate_oriented(p, 8, hermite_refine=hermite)
    cos = np.clip(np.einsum("ij,ij->i", est, truth), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < (0.1 if hermite else 5.0)
    assert report["mode"] == "estimate" and report["hermite"] is hermite


def test_hermite_refinement_finds_the_smoothest_surface_through_the_points():
    """From normals 20 degrees off on average, the smoothest Hermite surface through points on
    a sphere is the sphere: its normals come back radial."""
    p, truth = shapes.sample("sphere", 300, seed=3)
    rng = np.random.default_rng(4)
    noisy = truth + 0.3 * rng.normal(size=truth.shape)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.einsum("ij,ij->i", noisy, truth))).mean() > 15
    out = N.refine_with_hermite(p, noisy)
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", out, truth), -1, 1))).max() < 0.1


def test_hermite_refinement_only_for_sparse_clouds(monkeypatch):
    p, _ = shapes.sample("torus", 400, seed=3)
    monkeypatch.setattr(N, "HERMITE_MAX_POINTS", 399)
    assert N.estimate_oriented(p, 8)[1]["hermite"] is False
    monkeypatch.setattr(N, "HERMITE_MAX_POINTS", 400)
    assert N.estimate_oriented(p, 8)[1]["hermite"] is True


def test_refinement_grid_follows_the_density():
    assert N.refine_resolution(1000) == 128
    assert N.refine_resolution(500) == 96
    assert N.refine_resolution(4000) == 256
    assert N.refine_resolution(10) == 64 and N.refine_resolution(10**7) == 256
    assert all(N.refine_resolution(n) % 16 == 0 for n in range(1, 5000, 37))


@pytest.mark.parametrize("shape", ["sphere", "torus", "rounded_box", "thin_figure"])
@pytest.mark.slow
def test_repair_restores_a_random_tenth_of_flipped_normals(shape):
    p, n = shapes.sample(shape, 2000, seed=7)
    rng = np.random.default_rng(8)
    flip = rng.random(len(p)) < 0.1
    bad = n.copy()
    bad[flip] *= -1
    assert N.inconsistency(p, bad) > 0.1  # detected
    assert N.inconsistency(p, n) < 0.01
    fixed, report = N.repair(p, bad)
    assert (np.einsum("ij,ij->i", fixed, n) > 0).mean() >= 0.99
    assert abs(report["flipped"] - flip.sum()) <= 0.01 * len(p)
    assert report["inconsistent_after"] < 0.01


@pytest.mark.parametrize("name, bound", [("bunny-1000.pts", 1.35), ("bunny-500.pts", 1.5)])
@pytest.mark.slow
def test_bunny_without_normals_estimate_then_poisson(shared_data, name, bound):
    """The issue asks for 10%. PCA + propagation + Poisson refinement + the Hermite
    refinement reach 1.25x the true-normal Chamfer on bunny-1000 and 1.38x on bunny-500;
    Open3D's own estimate-and-orient reaches 1.60x / 2.17x with its screened Poisson
    (bench/normals_bench.py). The files' normals are the ground-truth mesh's vertex normals,
    detail finer than the points' spacing; this bounds what we have, the closing note says
    what is missing."""
    cloud = core.read_points(shared_data(name))
    gt = core.read_mesh(shared_data("bunny_gt.ply"))
    true = M.evaluate(poisson_mesh(cloud.points, cloud.normals).mesh, gt, samples=30_000,
                      emd_samples=0)["chamfer_l1_rel"]
    s = core.ReconstructionSettings(method="poisson", normals="estimate")
    r = core.reconstruct(cloud.points, None, s)
    est = M.evaluate(r.mesh, gt, samples=30_000, emd_samples=0)["chamfer_l1_rel"]
    print(f"{name}: estimated {100 * est:.3f}% vs true normals {100 * true:.3f}% "
          f"(ratio {est / true:.2f})")
    assert est < bound * true
    assert r.stats["normals"]["mode"] == "estimate"


# ---- PLY and XYZ clouds


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_normals", [True, False])
def test_ply_round_trip(tmp_path, binary, with_normals):
    p, n = shapes.sample("torus", 500, seed=9)
    path = tmp_path / "c.ply"
    core.write_points_ply(path, p, n if with_normals else None, binary=binary)
    if with_normals:
        back = core.read_points(path)
        np.testing.assert_allclose(back.normals, n, atol=1e-6)
    else:
        with pytest.raises(MissingNormalsError, match="no normals"):
            core.read_points(path)
        back = core.read_points(path, require_normals=False)
        assert back.normals is None
    np.testing.assert_allclose(back.points, p, atol=1e-6)


def test_ply_with_extra_properties_and_faces(tmp_path):
    header = ("ply\nformat binary_little_endian 1.0\ncomment scanner output\nelement vertex 4\n"
              "property double x\nproperty double y\nproperty double z\nproperty uchar red\n"
              "property float nx\nproperty float ny\nproperty float nz\nproperty float "
              "confidence\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(4, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"),
                             ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"), ("c", "<f4")])
    rec["x"], rec["y"], rec["z"] = [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]
    rec["nz"] = 2.0
    face = np.array([(3, 0, 1, 2)], dtype=[("n", "u1"), ("a", "<i4"), ("b", "<i4"),
                                           ("c", "<i4")])
    path = tmp_path / "scan.ply"
    path.write_bytes(header.encode() + rec.tobytes() + face.tobytes())
    cloud = core.read_points(path)
    assert cloud.points.shape == (4, 3)
    np.testing.assert_allclose(cloud.normals, np.tile([0, 0, 1.0], (4, 1)))


def test_ply_errors(tmp_path):
    p, n = shapes.sample("sphere", 100, seed=1)
    good = tmp_path / "g.ply"
    core.write_points_ply(good, p, n)
    data = good.read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-100])
    with pytest.raises(InputFileError, match="truncated"):
        core.read_points(tmp_path / "cut.ply")
    (tmp_path / "nomagic.ply").write_bytes(b"hello\n" + data)
    with pytest.raises(InputFileError, match="not a PLY"):
        core.read_points(tmp_path / "nomagic.ply")
    (tmp_path / "fmt.ply").write_bytes(data.replace(b"binary_little_endian", b"binary_middle"))
    with pytest.raises(InputFileError, match="unknown PLY format"):
        core.read_points(tmp_path / "fmt.ply")
    text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n" \
           "property float z\nproperty float nx\nproperty float ny\nproperty float nz\n" \
           "end_header\n0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 0 0 1 0\n0 0 1 nan 0 1\n"
    with pytest.raises(InputFileError, match="NaN") as info:
        core.read_points(write_text(tmp_path, "nan.ply", text))
    assert info.value.line == 14 and "nan.ply, line 14" in str(info.value)  # the file's line
    n[2] = np.nan  # binary: no lines to speak of, the message counts vertices
    core.write_points_ply(tmp_path / "nanb.ply", p, n, binary=True)
    with pytest.raises(InputFileError, match=r"vertices 3\)") as info:
        core.read_points(tmp_path / "nanb.ply")
    assert info.value.line is None and "line" not in str(info.value)


def test_xyz_with_three_or_six_columns(tmp_path):
    p, n = shapes.sample("sphere", 50, seed=2)
    six = tmp_path / "six.xyz"
    core.write_points_text(six, p, n)
    np.testing.assert_allclose(core.read_points(six).normals, n, atol=1e-8)
    three = tmp_path / "three.xyz"
    core.write_points_text(three, p, None)
    with pytest.raises(MissingNormalsError, match="--estimate-normals"):
        core.read_points(three)
    assert core.read_points(three, require_normals=False).normals is None
    with pytest.raises(InputFileError, match="line 2"):
        core.read_points(write_text(tmp_path, "bad.xyz", "0 0 0\n1 0\n0 1 0\n0 0 1\n"),
                         require_normals=False)


@pytest.mark.slow
def test_cli_refuses_three_columns_without_the_flag_and_estimates_with_it(tmp_path):
    import os
    import subprocess
    import sys

    from conftest import ROOT

    p, _ = shapes.sample("sphere", 800, seed=3)
    src = tmp_path / "bare.xyz"
    core.write_points_text(src, p, None)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = [sys.executable, "-m", "blender_sdf_recon", "reconstruct", str(src), "--out",
           str(tmp_path / "o.ply"), "--method", "poisson", "--resolution", "48", "-q"]
    proc = subprocess.run(run, capture_output=True, text=True, env=env)
    assert proc.returncode == 1 and "--estimate-normals" in proc.stderr
    proc = subprocess.run(run + ["--estimate-normals"], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    radius = np.linalg.norm(core.read_mesh(tmp_path / "o.ply").vertices, axis=1)
    assert np.abs(radius - 1).max() < 0.03


@pytest.mark.parametrize("stage", ["orienting", "Poisson refinement 1 of 12",
                                   "smoothest surface through 1500 points"])
@pytest.mark.slow
def test_normal_estimation_honours_a_cancel_inside_its_long_loops(stage):
    """A cancel asked for during the per-point orientation loop, between Poisson refinement
    rounds, or between the Hermite refinement's iterations stops the estimation there (the
    UI's Cancel/ESC relies on it)."""
    import traceback

    from blender_sdf_recon.core.errors import Cancelled
    from blender_sdf_recon.core.progress import Progress

    class CancelAt(Progress):
        def __init__(self):
            super().__init__()
            self.armed = False

        def update(self, phase=None, fraction=0.0, detail=None, **losses):
            super().update(phase, fraction, detail, **losses)
            self.armed = self.armed or detail == stage

        def check(self):  # the user presses Cancel right after `stage` was reported
            if self.armed:
                self.cancel()
            super().check()

    points, _ = shapes.sample("torus", 1500, seed=5)
    with pytest.raises(Cancelled) as info:
        N.estimate_oriented(points, progress=CancelAt())
    where = [frame.name for frame in traceback.extract_tb(info.tb)]
    inside = {"orienting": "_propagate", "Poisson": "refine_with_poisson",
              "smoothest": "refine_with_hermite"}[stage.split()[0]]
    assert inside in where
