"""The neural decoder, its reference recipe, training mechanics and safe model files."""

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

torch = pytest.importorskip("torch")

from blender_sdf_recon import core  # noqa: E402
from blender_sdf_recon.core import settings as S  # noqa: E402
from blender_sdf_recon.core.data import shapes  # noqa: E402
from blender_sdf_recon.core.errors import ModelFileError, SDFReconError  # noqa: E402
from blender_sdf_recon.core.eval import metrics as M  # noqa: E402
from blender_sdf_recon.core.fields import neural


def tiny_settings(**kw):
    """A small network for mechanics tests (seconds, not minutes)."""
    s = core.ReconstructionSettings(method="neural", resolution=kw.pop("resolution", 24))
    values = dict(hidden_dim=32, num_layers=4, skip_layer=2, epochs=2, samples_per_point=10,
                  batch_size=256, lr=1e-3, lr_milestones="")
    values.update(kw)
    s.neural = S.neural_preset("reference", **values)
    s.neural.preset = "custom"
    return s


def test_reference_architecture_shapes_and_parameter_count():
    model = neural.build_decoder(S.neural_preset("reference"))
    shapes_ = [(lay.in_features, lay.out_features) for lay in model.layers]
    assert shapes_ == [(3, 512), (512, 512), (512, 512), (512, 509), (512, 512), (512, 512),
                       (512, 512), (512, 1)]
    # layers 1-7: weight norm (g: out x 1, v: out x in) + bias, and one PReLU slope each;
    # layer 8: plain linear
    expected = sum(o + o * i + o for i, o in shapes_[:7]) + (512 + 1) + 7
    assert sum(p.numel() for p in model.parameters()) == expected == 1_580_546
    for lay in model.layers[:7]:
        assert hasattr(lay, "parametrizations") and hasattr(lay.parametrizations, "weight")
    assert not hasattr(model.layers[7], "parametrizations")
    assert all(a.weight.numel() == 1 for a in model.acts) and len(model.acts) == 7
    assert model.drop.p == pytest.approx(0.1)
    x = torch.rand(16, 3) * 2 - 1
    y = model.eval()(x)
    assert y.shape == (16, 1) and float(y.detach().abs().max()) <= 1.0  # tanh output


def test_skip_connection_feeds_the_input():
    model = neural.build_decoder(S.neural_preset("reference")).eval()
    seen = {}

    def hook(module, args):
        seen["x"] = args[0]  # returning None keeps the input unchanged

    handle = model.layers[4].register_forward_pre_hook(hook)
    x = torch.rand(8, 3)
    model(x)
    handle.remove()
    assert seen["x"].shape == (8, 512)
    assert torch.equal(seen["x"][:, -3:], x)
    # and the output really depends on x through that path alone
    for lay in model.layers[:4]:
        torch.nn.init.zeros_(lay.bias)
        lay.parametrizations.weight.original0.data.zero_()
    x = torch.rand(4, 3, requires_grad=True)
    model(x).sum().backward()
    assert float(x.grad.abs().sum()) > 0  # layers 1-4 pass nothing; x reaches layer 5 directly


def test_loss_is_clamped_l1():
    pred = torch.tensor([[0.05], [0.5], [-0.3], [0.02]])
    target = torch.tensor([[0.0], [0.2], [0.05], [-0.5]])
    # clamp at 0.1: |0.05-0| + |0.1-0.1| + |-0.1-0.05| + |0.02+0.1|
    expected = (0.05 + 0.0 + 0.15 + 0.12) / 4
    assert float(neural.clamped_l1(pred, target, 0.1)) == pytest.approx(expected)


def test_validation_never_changes_weights():
    model = neural.build_decoder(S.neural_preset("reference"))
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x, y = torch.rand(1000, 3), torch.rand(1000, 1) * 0.1
    first = neural.validate(model, x, y, 0.1)
    second = neural.validate(model, x, y, 0.1)
    assert first == second  # eval mode: no dropout noise
    assert model.training  # mode restored
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_samples_are_split_by_point_and_follow_the_normal(sphere_cloud):
    p, n = sphere_cloud
    ns = S.neural_preset("reference")
    (xt, yt), (xv, yv) = neural.make_samples(p, n, ns, seed=0)
    assert len(xt) == 480 * 100 and len(xv) == 120 * 100
    # each sample lies on its point's normal line at signed distance = target
    radius = np.linalg.norm(xt, axis=1)
    np.testing.assert_allclose(radius - 1.0, yt[:, 0], atol=1e-5)
    assert abs(np.std(yt) - 0.05) < 0.002


def test_space_samples_follow_the_surface_samples_in_one_array(sphere_cloud):
    """The space samples are written after the surface samples into one allocation (joining
    30 M + 3 M rows by np.concatenate took 7.9 s no cancel could stop): the same rows as the
    surface samples alone followed by the space sampler's own draw, blocks or not."""
    p, n = sphere_cloud
    ns = S.neural_preset("fast", space_samples=0.3)
    x, y = neural.Samples(p, n, ns, 5).draw_train()
    alone = neural.Samples(p, n, S.neural_preset("fast", space_samples=0.0), 5)
    xs_near, ys_near = alone.draw_train()
    space = neural.SpaceSampler(alone.points[alone.train_idx], alone.normals[alone.train_idx],
                                bounds=alone.space_bounds)
    space.BLOCK = 100  # many blocks: the same numbers as one draw
    xs, ys = space.draw(int(round(0.3 * len(xs_near))), alone.rng, min_distance=ns.clamp)
    assert 0 < len(xs) < int(round(0.3 * len(xs_near)))  # some dropped near the surface
    assert x.dtype == xs.dtype == np.float32 and y.shape == (len(x), 1)
    np.testing.assert_array_equal(x, np.concatenate([xs_near, xs]))
    np.testing.assert_array_equal(y, np.concatenate([ys_near, ys]))


@pytest.mark.slow
def test_sphere_trains_to_within_three_percent():
    p, n = shapes.sample("sphere", 400, seed=0)
    s = core.ReconstructionSettings(method="neural", resolution=32)
    # the reference network, trained for fewer (larger-rate) steps to keep the test short
    s.neural = S.neural_preset("reference", epochs=40, samples_per_point=10, lr=5e-4,
                               lr_milestones="30", batch_size=256)
    r = core.reconstruct(p, n, s)
    radius = np.linalg.norm(r.mesh.vertices, axis=1)
    assert np.abs(radius - 1.0).max() < 0.03
    assert r.mesh.is_closed()
    assert r.stats["training"]["best_epoch"] >= 1


def test_same_seed_same_mesh_on_cpu(sphere_cloud):
    p, n = sphere_cloud
    a = core.reconstruct(p, n, tiny_settings()).mesh
    b = core.reconstruct(p, n, tiny_settings()).mesh
    np.testing.assert_array_equal(a.vertices, b.vertices)
    other = tiny_settings()
    other.seed = 7
    c = core.reconstruct(p, n, other).mesh
    assert c.num_vertices != a.num_vertices or not np.array_equal(c.vertices, a.vertices)


def test_best_validation_checkpoint_is_kept(sphere_cloud):
    p, n = sphere_cloud
    r = core.reconstruct(p, n, tiny_settings(epochs=4))
    hist = r.stats["loss_history"]["val"]
    assert r.stats["training"]["best_val"] == pytest.approx(min(hist))
    assert r.stats["training"]["best_epoch"] == int(np.argmin(hist)) + 1


def test_save_then_remesh_gives_the_same_surface(sphere_cloud, tmp_path):
    p, n = sphere_cloud
    s = tiny_settings(epochs=3)
    s.neural.save_model = str(tmp_path / "m.pt")
    r = core.reconstruct(p, n, s)
    assert r.model_path and os.path.exists(r.model_path)
    again = core.remesh(r.model_path, resolution=s.resolution, padding=s.padding)
    np.testing.assert_allclose(again.mesh.vertices, r.mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(again.mesh.faces, r.mesh.faces)
    finer = core.remesh(r.model_path, resolution=48, padding=s.padding)
    assert finer.mesh.num_faces > 2 * r.mesh.num_faces
    # --load-model path through reconstruct skips training
    s2 = tiny_settings()
    s2.neural.load_model = r.model_path
    loaded = core.reconstruct(p, n, s2)
    assert "training" not in loaded.timings and loaded.stats["loaded"]


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {_Evil.marker}",))


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    _Evil.marker = str(tmp_path / "pwned")
    path = tmp_path / "evil.pt"
    with open(path, "wb") as fh:
        pickle.dump({"meta": {"format": neural.MODEL_FORMAT}, "state_dict": _Evil()}, fh)
    with pytest.raises(ModelFileError, match="refused"):
        neural.load(path)
    assert not os.path.exists(_Evil.marker)
    # the same object inside a torch.save zip archive
    path2 = tmp_path / "evil2.pt"
    torch.save({"meta": {"format": neural.MODEL_FORMAT}, "payload": _Evil()}, path2)
    with pytest.raises(ModelFileError, match="refused"):
        neural.load(path2)
    assert not os.path.exists(_Evil.marker)


def test_truncated_and_mismatched_files(sphere_cloud, tmp_path):
    p, n = sphere_cloud
    s = tiny_settings(epochs=1)
    s.neural.save_model = str(tmp_path / "m.pt")
    core.reconstruct(p, n, s)
    data = (tmp_path / "m.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        neural.load(tmp_path / "cut.pt")
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["meta"]["settings"] = blob["meta"]["settings"].replace('"hidden_dim": 32',
                                                                '"hidden_dim": 64')
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(ModelFileError, match="do not match"):
        neural.load(tmp_path / "mismatch.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ModelFileError, match="not a decoder"):
        neural.load(tmp_path / "other.pt")
    with pytest.raises(ModelFileError, match="not found"):
        neural.load(tmp_path / "missing.pt")


def test_unavailable_device_is_a_clear_error(sphere_cloud, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    s = tiny_settings()
    s.neural.device = "cuda"
    with pytest.raises(SDFReconError, match="cuda"):
        core.reconstruct(*sphere_cloud, s)


def test_bf16_falls_back_to_float32_where_unsupported(sphere_cloud, monkeypatch):
    from blender_sdf_recon.core import runtime

    monkeypatch.setattr(runtime, "bf16_supported", lambda device: False)
    s = tiny_settings(precision="bf16")
    r = core.reconstruct(*sphere_cloud, s)
    assert r.stats["training"]["precision"] == "fp32"
    assert runtime.autocast_dtype("bf16", torch.device("cpu")) is None


@pytest.mark.slow
def test_cancel_stops_training_promptly(sphere_cloud):
    import threading
    import time

    from blender_sdf_recon.core import jobs

    p, n = sphere_cloud
    s = core.ReconstructionSettings(method="neural", resolution=32)
    s.neural = S.neural_preset("reference", epochs=50)
    job = jobs.start("cancel-test", lambda progress: core.reconstruct(p, n, s, progress))
    deadline = time.time() + 120
    while "epoch 2" not in job.progress.snapshot()[1].detail and time.time() < deadline:
        time.sleep(0.05)
    assert "epoch 2" in job.progress.snapshot()[1].detail  # training, not before or after it
    t0 = time.time()
    assert job.cancel(timeout=5.0)
    assert time.time() - t0 < 1.5
    assert job.cancelled and job.result is None
    assert not [t for t in threading.enumerate() if t.name == "sdf_recon:cancel-test"]
    jobs.forget(job)


@pytest.mark.slow
def test_cli_neural_save_load_and_remesh(shared_data, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    model = tmp_path / "m.pt"

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "blender_sdf_recon", *map(str, args)],
                              capture_output=True, text=True, env=env, timeout=600)

    proc = cli("reconstruct", shared_data("sphere.pts"), "--method", "neural", "--preset",
               "reference", "--epochs", 10, "--samples-per-point", 20, "--hidden-dim", 64,
               "--num-layers", 4, "--skip-layer", 2, "--lr", 1e-3, "--lr-milestones", "",
               "--resolution", 24, "--seed", 3, "--device", "cpu", "--save-model", model,
               "--out", tmp_path / "a.ply", "-q")
    assert proc.returncode == 0, proc.stderr
    assert model.exists()
    proc = cli("remesh", model, "--resolution", 40, "--out", tmp_path / "b.ply", "-q")
    assert proc.returncode == 0, proc.stderr
    assert core.read_mesh(tmp_path / "b.ply").num_faces > core.read_mesh(
        tmp_path / "a.ply").num_faces
    proc = cli("reconstruct", shared_data("sphere.pts"), "--method", "neural", "--load-model",
               model, "--resolution", 24, "--out", tmp_path / "c.ply", "-q")
    assert proc.returncode == 0, proc.stderr
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    proc = cli("remesh", tmp_path / "junk.pt", "--out", tmp_path / "d.ply")
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("error: junk.pt: refused to load")


def test_fast_is_the_default_everywhere():
    assert S.NeuralSettings() == S.neural_preset("fast")
    # the fast preset is the field defaults by construction, so check the values docs/methods.md
    # says it has: a 4x128 MLP (five linear layers with the output), x sigmoid(30x) started as a
    # sphere SDF, no weight norm or dropout, half the samples within 0.01, tangent-plane targets
    # away from the surface, 10 % free-space samples, every point trains, batches of 512, one
    # cycle over 2,400 steps, float32
    fast = S.neural_preset("fast")
    assert (fast.hidden_dim, fast.num_layers, fast.skip_layer) == (128, 5, 0)
    assert fast.activation == "ssilu30" and fast.geometric_init and not fast.output_tanh
    assert not fast.weight_norm and fast.dropout == 0.0
    assert (fast.near_fraction, fast.near_noise_std, fast.target) == (0.5, 0.01, "mixed")
    assert fast.space_samples == 0.1 and fast.val_fraction == 0.0
    assert (fast.batch_size, fast.lr_schedule, fast.max_steps) == (512, "onecycle", 2400)
    assert fast.precision == "fp32"
    assert core.ReconstructionSettings().neural.preset == "fast"
    ref = S.neural_preset("reference")
    assert ref.hidden_dim == 512 and ref.epochs == 100 and ref.lr == 1e-4  # unchanged
    assert ref.target == "normal" and ref.space_samples == 0 and ref.val_fraction == 0.2


@pytest.mark.slow
def test_fast_reconstructs_the_sphere_within_one_percent(shared_data):
    """152 points: every vertex within 1% of the radius (bench/run_all.py prints the worst and
    mean radius error), and as smooth as the exact sphere."""
    cloud = core.read_points(shared_data("sphere.pts"))
    r = core.reconstruct(cloud.points, cloud.normals,
                         core.ReconstructionSettings(method="neural", resolution=128))
    err = np.abs(np.linalg.norm(r.mesh.vertices, axis=1) - 1.0)
    assert err.max() < 0.01
    assert err.mean() < 0.003
    assert r.mesh.is_closed()
    nc = M.evaluate(r.mesh, M.Sphere(radius=1.0), samples=20_000, emd_samples=0)
    assert nc["normal_consistency"] > 0.9995


@pytest.mark.slow
def test_adaptive_extraction_of_a_trained_decoder_equals_dense(shared_data):
    from scipy.spatial import cKDTree

    from blender_sdf_recon.core.meshing import extract
    from blender_sdf_recon.core.meshing import grid as gridmod

    cloud = core.read_points(shared_data("bunny-1000.pts"))
    s = core.ReconstructionSettings(method="neural", resolution=128)
    r = core.reconstruct(cloud.points, cloud.normals, s)
    # the decoder works in its points' local frame (world = local + origin)
    g = gridmod.make_grid(cloud.points - r.decoder.origin, s.resolution, s.padding)
    dense, dstats = extract.extract_dense(r.decoder.field(), g)
    dense.vertices += r.decoder.origin
    d1 = cKDTree(dense.vertices).query(r.mesh.vertices)[0].max()
    d2 = cKDTree(r.mesh.vertices).query(dense.vertices)[0].max()
    assert max(d1, d2) < g.spacing
    assert r.stats["evaluations"] < 0.25 * dstats.evaluations


@pytest.mark.slow
def test_fast_same_seed_same_mesh(shared_data):
    cloud = core.read_points(shared_data("bunny-500.pts"))
    s = core.ReconstructionSettings(method="neural", resolution=64)
    a = core.reconstruct(cloud.points, cloud.normals, s).mesh
    b = core.reconstruct(cloud.points, cloud.normals, s).mesh
    np.testing.assert_array_equal(a.vertices, b.vertices)


@pytest.mark.parametrize("activation", ["relu", "ssilu10", "ssilu30", "ssilu50", "softplus"])
def test_geometric_init_starts_as_the_sphere_through_the_radius(activation):
    """SAL's initialisation assumes ReLU; for smooth activations the output bias is corrected so
    the initial zero level set still passes through the requested radius (inside negative)."""
    torch.manual_seed(1)
    model = neural.build_decoder(S.neural_preset("fast", activation=activation), 0.6)
    d = torch.randn(2000, 3)
    d = d / d.norm(dim=1, keepdim=True)
    with torch.no_grad():
        on = model(0.6 * d).squeeze(-1)
        inside, outside = model(0.2 * d).squeeze(-1), model(1.2 * d).squeeze(-1)
    assert abs(float(on.mean())) < 0.02
    assert float(inside.max()) < 0 < float(outside.min())
