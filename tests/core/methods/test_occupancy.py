"""The Occupancy method: IM-NET's occupancy decoder fitted to one cloud. Registered beside
Neural, labels right on a sphere, a closed sphere back out of a sphere cloud, cancel within a
step, the CLI, its settings refused when wrong, its memory counted before it runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import cli, core
from blender_sdf_recon.core import jobs, methods
from blender_sdf_recon.core import settings as S
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.meshing import budget, extract
from blender_sdf_recon.core.meshing import grid as gridmod
from blender_sdf_recon.core.meshing.mesh import Mesh
from blender_sdf_recon.core.methods import occupancy as occ

torch = pytest.importorskip("torch")


def quick(**overrides) -> S.ReconstructionSettings:
    """A short run of the fast recipe: a few hundred steps on a coarse grid (seconds)."""
    s = S.ReconstructionSettings(method="occupancy", resolution=32)
    s.occupancy = occ.occupancy_preset("fast", **{"steps": 600, "samples_per_point": 40,
                                                  "threads": 1, **overrides})
    return s


def test_registered_after_neural_with_options_of_its_own():
    ids = list(methods.REGISTRY)
    assert ids.index("occupancy") == ids.index("neural") + 1
    method = methods.get("occupancy")
    assert method.requires == ("torch",) and method.settings is occ.OccupancySettings
    assert "occupancy" in S.GROUPS and S.METHOD_LABELS["occupancy"] == "Occupancy"
    options = methods._options(method)
    assert options and all(o.startswith("--occupancy-") for o in options)
    methods._check_options(method)  # no clash with any other method's options
    # the fast preset is every field a preset sets, at its default
    assert occ.occupancy_preset("fast") == occ.OccupancySettings()
    # ...which makes the line above true by construction: check the values the sweep chose
    # (bench/occupancy_bench.py) and docs/methods.md describes: IM-NET's halving widths from 128
    # to 64 over 4 hidden layers with skip connections, the Neural method's samples (half near,
    # tangent-plane labels away from the surface), 30 % free-space samples, far samples weighing
    # 0.5, Adam at 1e-2 over 6,000 one-cycle steps of 512, pieces far from the points dropped
    fast = occ.occupancy_preset("fast")
    assert (fast.width, fast.num_layers, fast.min_width, fast.skip) == (128, 4, 64, True)
    assert (fast.target, fast.samples_per_point, fast.noise_std) == ("mixed", 100, 0.05)
    assert (fast.near_fraction, fast.near_noise_std) == (0.5, 0.01)
    assert (fast.space_samples, fast.far_weight) == (0.3, 0.5)
    assert (fast.lr, fast.batch_size, fast.steps, fast.drop_far) == (1e-2, 512, 6000, True)


def _sphere_samples(oc, box=None):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(800, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return occ.labels(p, p.copy(), oc, seed=0, box=box)


@pytest.mark.parametrize("target", ["normal", "mixed"])
def test_labels_on_a_sphere_say_inside_is_one(target):
    oc = occ.OccupancySettings(target=target, samples_per_point=20, space_samples=0.5)
    box = (np.full(3, -1.3), np.full(3, 1.3))
    x, label, weight = _sphere_samples(oc, box)
    assert x.shape[1] == 3 and label.shape == weight.shape == (len(x), 1)
    assert set(np.unique(label)) == {0.0, 1.0}
    r = np.linalg.norm(x, axis=1)
    inside, outside = r < 0.98, r > 1.02
    assert inside.sum() > 1000 and outside.sum() > 1000
    assert (label[inside, 0] == 1).all()  # p - e n, and the space samples inside
    assert (label[outside, 0] == 0).all()
    if target == "normal":  # along the normal the label is exactly the side of the sphere
        surface = np.abs(r - 1) < 0.3
        assert (label[surface, 0] == (r[surface] < 1)).all()
    # the space samples fill the box given, its corners included
    assert (np.abs(x) <= 1.3 + 1e-6).all() and (r > 2.0).sum() > 10
    # the surface band weighs 1, the rest the far weight
    near = np.abs(r - 1) < 0.5 * oc.noise_std
    assert (weight[near, 0] == 1).all() and (weight[r > 1.2, 0] == oc.far_weight).all()


def test_a_sphere_cloud_gives_a_closed_sphere(sphere_cloud):
    points, normals = sphere_cloud
    r = core.reconstruct(points, normals, quick())
    mesh = r.mesh
    assert mesh.is_closed() and mesh.component_count() == 1
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(radius.mean() - 1.0) < 0.02 and radius.max() < 1.06 and radius.min() > 0.94
    m = metrics.evaluate(mesh, metrics.Sphere((0.0, 0.0, 0.0), 1.0), samples=20_000,
                         emd_samples=0)
    assert m["chamfer_l1_rel"] < 0.004, m
    # inside is negative: the faces point away from the centre
    outward = np.einsum("ij,ij->i", mesh.face_normals(), mesh.triangles().mean(axis=1))
    assert (outward > 0).mean() > 0.99
    st = r.stats
    assert st["training"]["steps"] == 600 and st["training"]["threads"] == 1
    # s = 2 x the sample noise x the cloud's radius (its farthest point from its mean)
    radius = np.linalg.norm(points - points.mean(axis=0), axis=1).max()
    assert st["occupancy"]["value_scale"] == pytest.approx(2 * 0.05 * radius, rel=1e-6)
    assert 0 < st["occupancy"]["transition_width_rel"] < 0.2
    assert r.timings["training"] > 0 and r.timings["sampling"] > 0


def test_same_seed_same_mesh_other_seed_other_mesh(sphere_cloud):
    points, normals = sphere_cloud
    a, b = (core.reconstruct(points, normals, quick(steps=80, samples_per_point=10))
            for _ in range(2))
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    other = quick(steps=80, samples_per_point=10)
    other.seed = 1
    c = core.reconstruct(points, normals, other)
    assert len(c.mesh.vertices) != len(a.mesh.vertices) or not np.array_equal(
        c.mesh.vertices, a.mesh.vertices)


def test_cancel_stops_training_promptly(sphere_cloud):
    p, n = sphere_cloud
    s = quick(steps=1_000_000)
    job = jobs.start("occupancy-cancel", lambda progress: core.reconstruct(p, n, s, progress))
    deadline = time.time() + 60
    while "step" not in job.progress.snapshot()[1].detail and time.time() < deadline:
        time.sleep(0.05)
    assert job.progress.snapshot()[1].phase == "training"
    t0 = time.time()
    assert job.cancel(timeout=5.0)
    assert time.time() - t0 < 1.5
    assert job.cancelled and job.result is None
    assert not [t for t in threading.enumerate() if t.name == "sdf_recon:occupancy-cancel"]
    jobs.forget(job)


def _sphere_mesh(centre, radius) -> Mesh:
    g = gridmod.make_grid(np.array([centre - radius, centre + radius]), 16, 0.2)
    mesh, _ = extract.extract_dense(
        lambda q: ((np.linalg.norm(q - centre, axis=1) - radius).astype(np.float32), None), g)
    return mesh


def test_far_pieces_are_dropped_and_counted():
    """A speck far from every point goes; the surface through the points stays."""
    a, b = _sphere_mesh(np.zeros(3), 1.0), _sphere_mesh(np.array([5.0, 0.0, 0.0]), 0.2)
    both = Mesh(np.concatenate([a.vertices, b.vertices]),
                np.concatenate([a.faces, b.faces + len(a.vertices)]))
    points = shapes.sample("sphere", 300, seed=0)[0]
    report = {}
    kept, removed = occ.far_pieces(points, 0.1, report)(both)
    assert report["dropped_pieces"] == 1 and removed == b.num_faces
    assert kept.num_faces == a.num_faces and kept.vertices.max(axis=0)[0] < 1.1
    report = {}
    assert occ.far_pieces(points, 0.1, report)(a)[1] == 0 and report["dropped_pieces"] == 0


@pytest.mark.parametrize("field, value, message", [
    ("width", 0, "occupancy.width"),
    ("noise_std", float("nan"), "occupancy.noise_std"),
    ("far_weight", 1.5, "occupancy.far_weight"),
    ("steps", 2.5, "occupancy.steps"),
    ("target", "inside", "occupancy.target"),
    ("min_width", 512, "Narrowest Layer"),
    ("num_layers", 16, "weights"),
])
def test_bad_settings_are_refused_by_name(field, value, message):
    s = S.ReconstructionSettings(method="occupancy")
    setattr(s.occupancy, field, value)
    if field == "num_layers":
        s.occupancy.width = s.occupancy.min_width = 4096
    with pytest.raises(core.SDFReconError, match=message):
        S.validate(s)


def test_an_unknown_preset_is_refused():
    with pytest.raises(core.SDFReconError, match="unknown occupancy preset 'slow'"):
        occ.occupancy_preset("slow")


def test_memory_is_counted_and_a_job_too_big_refused_up_front():
    g = gridmod.make_grid(np.array([[0.0, 0, 0], [1, 1, 1]]), 64, 0.1)
    s = S.ReconstructionSettings(method="occupancy")
    small = budget.estimate_job(100_000, g, s)
    s.occupancy.samples_per_point = 400
    big = budget.estimate_job(100_000, g, s)
    torch_alone = methods.neural.TORCH_BYTES
    assert (big["training samples"] - torch_alone) == pytest.approx(
        4 * (small["training samples"] - torch_alone), rel=1e-6)
    assert big["training samples"] > big["grid"]
    p, n = shapes.sample("torus", 200_000, seed=0)
    s = S.ReconstructionSettings(method="occupancy", max_memory_gb=0.5)
    t0 = time.perf_counter()
    with pytest.raises(core.ResourceError, match="training samples"):
        core.reconstruct(p, n, s)
    assert time.perf_counter() - t0 < 2.0


def test_the_cli_runs_it_with_its_own_options(tmp_path, capsys, sphere_cloud):
    points, normals = sphere_cloud
    src, out = tmp_path / "s.pts", tmp_path / "s.ply"
    core.write_points(src, points, normals)
    assert cli.main(["reconstruct", str(src), "--method", "occupancy", "--occupancy-steps",
                     "300", "--occupancy-samples", "30", "--occupancy-threads", "1",
                     "--resolution", "32", "-o", str(out), "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["faces"] > 500 and "training" in summary["timings"]
    mesh = core.read_mesh(out)
    assert mesh.is_closed()
    assert abs(np.linalg.norm(mesh.vertices, axis=1).mean() - 1.0) < 0.05
    # its options with another method, and another method's with it, are refused by name
    assert cli.main(["reconstruct", str(src), "--method", "neural", "--occupancy-steps", "5",
                     "-o", str(out)]) == 1
    assert "--occupancy-steps apply to --method occupancy only" in capsys.readouterr().err
    assert cli.main(["reconstruct", str(src), "--method", "occupancy", "--epochs", "5",
                     "-o", str(out)]) == 1
    assert "--epochs apply to --method neural only" in capsys.readouterr().err
    assert cli.main(["reconstruct", str(src), "--method", "occupancy", "--occupancy-width",
                     "0", "-o", str(out)]) == 1
    assert "occupancy.width" in capsys.readouterr().err


@pytest.mark.slow
def test_the_fast_preset_meets_its_target_on_bunny_1000(shared_data, tmp_path):
    """The preset's reason to be: F-score at 0.5% of the diagonal >= 0.90 on bunny-1000 (the
    bench, bench/occupancy_bench.py, measures 0.97), run as a user runs it."""
    out = tmp_path / "bunny.ply"
    proc = subprocess.run([sys.executable, "-m", "blender_sdf_recon", "reconstruct",
                           str(shared_data("bunny-1000.pts")), "--method", "occupancy", "-o",
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "training" in proc.stderr  # progress lines
    m = metrics.evaluate(core.read_mesh(out), core.read_mesh(shared_data("bunny_gt.ply")),
                         samples=50_000, tau_rel=0.005, emd_samples=0)
    assert m["fscore"] >= 0.90, m


PEAK = """
import json, sys
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
p, normals = shapes.sample("torus", int(sys.argv[1]), seed=0)
settings = core.ReconstructionSettings(method="occupancy", resolution=96)
settings.occupancy.steps = 20
before = hwm()
result = core.reconstruct(p, normals, settings)
after = hwm()
print(json.dumps({"peak": after - before, "estimate": result.stats["memory_estimate_bytes"],
                  "points_bytes": p.nbytes + normals.nbytes}))
"""


@pytest.mark.slow
def test_the_estimate_is_not_below_the_measured_peak():
    proc = subprocess.run([sys.executable, "-c", PEAK, "60000"], capture_output=True,
                          text=True, timeout=600, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    measured = m["peak"] + m["points_bytes"]
    assert measured <= m["estimate"] <= 3.0 * measured, m
