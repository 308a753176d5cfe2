"""Shape spaces end to end through the CLI: a generated collection, a DeepSDF space trained on
it, reconstruction with the prior (sparse and partial clouds), interpolation, set metrics, and
clear errors for what a user can get wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest

from blender_sdf_recon import cli, core
from blender_sdf_recon.core import spaces
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.meshing.mesh import sample_surface

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """4 sofas (3 train, 1 test) and a small space trained on them for a few epochs."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("space")
    coll_dir = root / "coll"
    assert cli.main(["collection", "generate", "--family", "sofa", "--count", "4", "--seed",
                     "3", "--test-fraction", "0.25", "--resolution", "64", "--out",
                     str(coll_dir), "--quiet"]) == 0
    space = root / "space.safetensors"
    assert cli.main(["space", "train", str(coll_dir), "--out", str(space), "--epochs", "150",
                     "--latent-dim", "16", "--hidden-dim", "96", "--num-layers", "4",
                     "--skip-layer", "2", "--samples-per-shape", "1024",
                     "--shapes-per-batch", "3", "--threads", "1", "--quiet"]) == 0
    return coll_dir, space


def _cloud(tmp_path, mesh, n, seed=0, keep=None):
    p, nrm = sample_surface(mesh, n, seed=seed)
    if keep is not None:
        p, nrm = p[keep(p)], nrm[keep(p)]
    path = tmp_path / f"cloud{seed}.pts"
    core.write_points(path, p, nrm)
    return path


@pytest.mark.slow
def test_prior_reconstructs_a_training_shape_better_than_another_shape(trained, tmp_path,
                                                                        capsys):
    coll_dir, space = trained
    coll = collection.load(coll_dir)
    name = coll.train[0]
    mesh = coll.mesh(name)
    src = _cloud(tmp_path, mesh, 300, seed=1)
    out = tmp_path / "prior.ply"
    capsys.readouterr()
    assert cli.main(["reconstruct", str(src), "--method", "prior", "--space", str(space),
                     "--frame", "space", "--iterations", "150", "--resolution", "48",
                     "--out", str(out), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["prior"]["residual"] < 0.05 and report["prior"]["nearest"] in coll.train
    result = core.read_mesh(out)
    own = metrics.evaluate(result, mesh, samples=20000, emd_samples=0)["chamfer_l1"]
    others = [metrics.evaluate(result, coll.mesh(o), samples=20000, emd_samples=0)
              ["chamfer_l1"] for o in coll.train[1:]]
    assert own < min(others), (own, others)


@pytest.mark.slow
def test_the_fit_frame_places_a_cloud_in_any_coordinates(trained):
    """A training shape's cloud scaled by 3 and moved far away, in the fit frame, gives the
    reconstruction of the cloud in the space's own frame, scaled and moved alike: the fit
    frame puts the farthest point at the collection's radius (0.97), where the shapes were."""
    coll_dir, space = trained
    coll = collection.load(coll_dir)
    p, n = sample_surface(coll.mesh(coll.train[0]), 600, seed=4)
    shift = np.array([120.0, -40.0, 7.0])
    made = {}
    for frame, cloud in (("space", p), ("fit", 3.0 * p + shift)):
        settings = core.ReconstructionSettings(method="prior", resolution=48)
        settings.prior.space, settings.prior.iterations = str(space), 150
        settings.prior.frame = frame
        made[frame] = core.reconstruct(cloud, n, settings)
    assert made["fit"].stats["prior"]["scale"] == pytest.approx(3.0, rel=0.02)
    lo, hi = made["space"].mesh.bounds()
    flo, fhi = made["fit"].mesh.bounds()
    size = 3.0 * np.linalg.norm(hi - lo)
    assert np.abs(flo - (3.0 * lo + shift)).max() < 0.03 * size
    assert np.abs(fhi - (3.0 * hi + shift)).max() < 0.03 * size


@pytest.mark.slow
def test_a_cloud_far_from_the_space_is_warned_about(trained):
    """Points scattered through a ball have no surface a sofa space can pass through them: the
    residual says so and the result carries the warning; a training shape's cloud does not."""
    coll_dir, space = trained
    rng = np.random.default_rng(5)
    ball = rng.normal(size=(400, 3))
    ball *= (rng.random(400) ** (1 / 3) / np.linalg.norm(ball, axis=1))[:, None]
    settings = core.ReconstructionSettings(method="prior", resolution=32)
    settings.prior.space, settings.prior.iterations = str(space), 100
    settings.remove_outliers = False
    far = core.reconstruct(ball, None, settings)
    assert far.stats["prior"]["residual"] > 0.01
    assert any("far from the shape space" in w for w in far.warnings)
    p, n = sample_surface(collection.load(coll_dir).mesh(collection.load(coll_dir).train[0]),
                          400, seed=6)
    near = core.reconstruct(p, n, settings)
    assert near.stats["prior"]["residual"] < 0.01 and not near.warnings


@pytest.mark.slow
def test_interpolation_endpoints_are_the_training_shapes(trained, tmp_path, capsys):
    coll_dir, space = trained
    coll = collection.load(coll_dir)
    a, b = coll.train[0], coll.train[1]
    out = tmp_path / "interp"
    capsys.readouterr()
    assert cli.main(["space", "interpolate", str(space), "--from", a, "--to", b, "--steps",
                     "3", "--resolution", "40", "--out", str(out), "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert [r["step"] for r in summary["steps"]] == [0, 1, 2]
    model, sp = spaces.load(space)
    first = spaces.mesh_of(model, sp, sp.code(a), 40)
    step0 = core.read_mesh(out / "step_000.ply")
    assert np.allclose(np.sort(first.vertices, axis=0), np.sort(step0.vertices, axis=0),
                       atol=1e-5)
    assert json.loads((out / "interpolation.json").read_text())["steps"][2]["t"] == 1.0


@pytest.mark.slow
def test_evaluate_set_of_a_collection_against_itself(trained, capsys):
    coll_dir, _ = trained
    capsys.readouterr()
    assert cli.main(["evaluate-set", str(coll_dir), "--reference", str(coll_dir), "--samples",
                     "256", "--json", "--quiet"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["cov_l1"] == 1.0 and result["samples"] == 256


@pytest.mark.slow
def test_space_info_and_damaged_files(trained, tmp_path, capsys):
    coll_dir, space = trained
    capsys.readouterr()
    assert cli.main(["space", "info", str(space), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "deepsdf" and info["shapes"] == 3
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(space.read_bytes()[:200])
    src = _cloud(tmp_path, collection.load(coll_dir).mesh(info["names"][0]), 100)
    assert cli.main(["reconstruct", str(src), "--method", "prior", "--space", str(bad),
                     "--out", str(tmp_path / "x.ply")]) == 1
    assert "bad.safetensors" in capsys.readouterr().err
    assert not (tmp_path / "x.ply").exists()


def test_prior_without_a_space_is_refused_before_any_work(tmp_path, capsys, sphere_cloud):
    p, n = sphere_cloud
    src = tmp_path / "s.pts"
    core.write_points(src, p, n)
    assert cli.main(["reconstruct", str(src), "--method", "prior", "--out",
                     str(tmp_path / "o.ply")]) == 1
    assert "needs a shape space" in capsys.readouterr().err
    assert cli.main(["reconstruct", str(src), "--method", "prior", "--space",
                     str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "o.ply")]) == 1
    assert "no shape-space file" in capsys.readouterr().err
    # a per-shape decoder is not a space
    assert cli.main(["reconstruct", str(src), "--method", "tangent", "--space", "x.pt",
                     "--out", str(tmp_path / "o.ply")]) == 1
    assert "apply to --method prior only" in capsys.readouterr().err


def test_space_train_refuses_a_folder_that_is_not_a_collection(tmp_path, capsys):
    assert cli.main(["space", "train", str(tmp_path), "--out",
                     str(tmp_path / "s.safetensors")]) == 1
    assert "collection.json" in capsys.readouterr().err
    assert cli.main(["space", "train", str(tmp_path), "--out", str(tmp_path / "s.safetensors"),
                     "--preset", "nope"]) == 1
    assert "preset" in capsys.readouterr().err


def _train_once(trained, tmp_path):
    """The small training both torchrun tests compare with: its arguments, environment and
    one process's run (tmp_path/one.safetensors)."""
    import os
    import subprocess
    import sys

    coll_dir, _ = trained
    args = ["space", "train", str(coll_dir), "--epochs", "3", "--latent-dim", "16",
            "--hidden-dim", "96", "--num-layers", "4", "--skip-layer", "2",
            "--samples-per-shape", "512", "--shapes-per-batch", "2", "--json", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    one = subprocess.run([sys.executable, "-m", "blender_sdf_recon", *args, "--out",
                          str(tmp_path / "one.safetensors")], capture_output=True, text=True,
                         env=env, timeout=300)
    return args, env, one


@pytest.mark.slow
def test_space_train_under_torchrun_writes_one_file(trained, tmp_path):
    """Two CPU processes (gloo): rank 0 writes the space and prints the summary; the loss
    matches one process with the same global batch (the trajectory test is in
    test_autodecoder.py)."""
    import subprocess
    import sys

    args, env, one = _train_once(trained, tmp_path)
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc-per-node", "2", "--tee", "2",  # workers' stderr too
                          "-m", "blender_sdf_recon", *args, "--out",
                          str(tmp_path / "two.safetensors")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert one.returncode == 0 and two.returncode == 0, two.stderr[-4000:]
    lines = [json.loads(x) for x in two.stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 1 and lines[0]["world_size"] == 2
    single = json.loads(one.stdout.strip().splitlines()[-1])
    assert lines[0]["final_loss"] == pytest.approx(single["final_loss"], rel=1e-4)
    assert sorted(p.name for p in tmp_path.glob("*.safetensors")) == ["one.safetensors",
                                                                      "two.safetensors"]


@pytest.mark.slow
def test_space_train_across_two_nodes_under_torchrun(trained, tmp_path):
    """Two "nodes" on this machine (two torchrun launchers, --nnodes 2, one process each, a
    c10d rendezvous on localhost, as on two machines): one space file, from global rank 0,
    the same loss as one process."""
    import socket
    import subprocess
    import sys

    args, env, one = _train_once(trained, tmp_path)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    nodes = []
    for rank in (0, 1):
        out = tmp_path / f"node{rank}"
        out.mkdir()
        nodes.append(subprocess.Popen(
            [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node-rank",
             str(rank), "--nproc-per-node", "1", "--rdzv-backend", "c10d", "--rdzv-endpoint",
             f"127.0.0.1:{port}", "--rdzv-id", "sdf-two-nodes", "-m", "blender_sdf_recon",
             *args, "--out", str(out / "space.safetensors")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    results = [p.communicate(timeout=300) for p in nodes]
    assert one.returncode == 0, one.stderr[-2000:]
    assert all(p.returncode == 0 for p in nodes), results[0][1][-3000:] + results[1][1][-3000:]
    lines = [json.loads(x) for out, _ in results for x in out.splitlines() if x.startswith("{")]
    assert len(lines) == 1 and lines[0]["world_size"] == 2  # only global rank 0 reports
    single = json.loads(one.stdout.strip().splitlines()[-1])
    assert lines[0]["final_loss"] == pytest.approx(single["final_loss"], rel=1e-4)
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("space.*"))
    assert len(written) == 1, written  # one file, on the node of rank 0


def test_specks_are_dropped_and_the_largest_piece_kept():
    from blender_sdf_recon.core.meshing.mesh import Mesh, icosphere

    body, speck = icosphere(3), icosphere(0)
    speck = Mesh(0.05 * speck.vertices + 2.0, speck.faces)
    both = Mesh(np.vstack([body.vertices, speck.vertices]),
                np.vstack([body.faces, speck.faces + body.num_vertices]))
    assert both.component_count() == 2
    cleaned, dropped = both.drop_small_pieces(0.005)
    assert dropped == 1 and cleaned.component_count() == 1 and cleaned.is_closed()
    assert cleaned.num_faces == body.num_faces
    assert both.drop_small_pieces(0.0) == (both, 0)
    # two pieces of a similar size are both kept, and a lone speck is never removed
    assert both.drop_small_pieces(0.5)[0].num_faces == body.num_faces
    assert speck.drop_small_pieces(0.9) == (speck, 0)
