"""The DeepSDF auto-decoder: settings, training a space, its files, latent fitting, cancel,
interpolation and distributed training that follows the single-process trajectory."""

import json
import os
import pickle
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ROOT

torch = pytest.importorskip("torch")

from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import (
    Cancelled,
    InputFileError,
    ModelFileError,
    ResourceError,
    SDFReconError,
)
from blender_sdf_recon.core.io import modelfile
from blender_sdf_recon.core.meshing.extract import extract_surface
from blender_sdf_recon.core.meshing.grid import Grid
from blender_sdf_recon.core.progress import Progress
from blender_sdf_recon.core.spaces.deepsdf import model as A


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread):
    """Every test here runs torch on one thread (see conftest)."""


SDFS = {
    "small_sphere": shapes.sphere(radius=0.35),
    "box": shapes.rounded_box(half=(0.6, 0.4, 0.3), radius=0.05),
    "torus": shapes.torus(0.55, 0.18),
    "big_sphere": shapes.sphere(radius=0.75),
}
NAMES = list(SDFS)


def tiny(**kw):
    values = dict(latent_dim=16, hidden_dim=64, num_layers=4, skip_layer=2, epochs=250,
                  shapes_per_batch=4, samples_per_shape=1024, code_reg_ramp=10,
                  lr_decoder=5e-3, lr_codes=2e-2, threads=1)
    values.update(kw)
    return A.deepsdf_preset("custom", **values)


def clamped_error(pred, target, clamp=0.1):
    return float(np.abs(np.clip(pred, -clamp, clamp) - np.clip(target, -clamp, clamp)).mean())


def surface_points(f, count, seed):
    """Points on the exact zero set with unit outward normals (the SDF's gradient)."""
    p, _ = A.samples_from_sdf(f, count, seed=seed, near_std=(0.0,), uniform_fraction=0.0)
    p = p.astype(np.float64)
    for _ in range(3):
        g = shapes.gradient(f, p)
        p = p - (f(p) / (g * g).sum(axis=1))[:, None] * g
    n = shapes.gradient(f, p)
    return p, n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def collection():
    samples = [A.samples_from_sdf(f, 6000, seed=i) for i, f in enumerate(SDFS.values())]
    return samples, NAMES


@pytest.fixture(scope="module")
def space(collection):
    torch.set_num_threads(1)
    return A.train_space(*collection, tiny())


@pytest.fixture(scope="module")
def held_out():
    return {name: A.samples_from_sdf(f, 4000, seed=99) for name, f in SDFS.items()}


# --------------------------------------------------------------------------------------------
# settings


def test_reference_preset_is_deepsdfs_recipe():
    ds = A.deepsdf_preset("reference")
    assert (ds.latent_dim, ds.hidden_dim, ds.num_layers, ds.skip_layer) == (256, 512, 8, 4)
    assert ds.weight_norm and ds.dropout == 0.2 and ds.activation == "relu" and ds.output_tanh
    assert (ds.clamp, ds.code_std, ds.code_reg, ds.code_bound) == (0.1, 0.01, 1e-4, 1.0)
    assert (ds.lr_decoder, ds.lr_codes, ds.lr_schedule, ds.lr_interval, ds.lr_gamma) == (
        5e-4, 1e-3, "step", 500, 0.5)
    assert (ds.epochs, ds.shapes_per_batch, ds.samples_per_shape) == (2000, 64, 16384)
    model = A.build_decoder(ds)
    shapes_ = [(lay.in_features, lay.out_features) for lay in model.layers]
    # networks/deep_sdf_decoder.py: dims [259] + 8 x [512] + [1], latent_in [4]: lin3 outputs
    # 512 - 259 and lin4 takes the input back
    assert shapes_ == [(259, 512), (512, 512), (512, 512), (512, 253), (512, 512), (512, 512),
                       (512, 512), (512, 512)]
    assert (model.out.in_features, model.out.out_features) == (512, 1)
    count = sum(p.numel() for p in model.parameters())
    by_hand = sum(i * o + 2 * o for i, o in shapes_) + 512 + 1  # w, b, weight-norm g; output
    assert count == by_hand == A.decoder_parameters(ds)
    assert all(hasattr(lay, "parametrizations") for lay in model.layers)
    # step schedule: x0.5 every 500 epochs
    assert A.lr_factor(ds, 499 * 3, 6000, 3) == 1.0
    assert A.lr_factor(ds, 500 * 3, 6000, 3) == 0.5
    assert A.lr_factor(ds, 1999 * 3, 6000, 3) == 0.125


def test_fast_preset_is_small_and_custom_starts_from_it():
    fast, custom = A.deepsdf_preset("fast"), A.deepsdf_preset("custom", epochs=7)
    assert A.decoder_parameters(fast) < A.decoder_parameters(A.deepsdf_preset("reference")) / 8
    assert fast.lr_schedule == "onecycle" and custom.preset == "custom" and custom.epochs == 7
    assert custom.hidden_dim == fast.hidden_dim
    assert A.lr_factor(fast, 0, 1000, 10) == pytest.approx(0.1)
    assert A.lr_factor(fast, 50, 1000, 10) == pytest.approx(1.0)
    assert A.lr_factor(fast, 1000, 1000, 10) < 0.01


@pytest.mark.parametrize("kw, words", [
    (dict(clamp=float("nan")), "finite"),
    (dict(latent_dim=2.5), "whole number"),
    (dict(weight_norm=1), "true or false"),
    (dict(activation="tanh"), "choose one of"),
    (dict(epochs=0), "at least 1"),
    (dict(skip_layer=5, num_layers=5), "skip_layer"),
    (dict(latent_dim=200, hidden_dim=128, skip_layer=2), "must exceed latent_dim"),
])
def test_settings_are_checked(kw, words):
    with pytest.raises(SDFReconError, match=words):
        A.deepsdf_preset("custom", **kw)


def test_oversized_decoder_and_unknown_names_are_refused():
    with pytest.raises(ResourceError, match="weights"):
        A.deepsdf_preset("custom", hidden_dim=4096, num_layers=32)
    with pytest.raises(SDFReconError, match="unknown DeepSDF preset"):
        A.deepsdf_preset("slow")
    with pytest.raises(SDFReconError, match="unknown DeepSDF setting"):
        A.deepsdf_preset("fast", widht=3)


def test_command_line_options_come_from_the_settings():
    args = A.build_parser().parse_args(
        ["train", "--demo", "3", "--out", "x.safetensors", "--preset", "reference",
         "--latent-dim", "32", "--no-weight-norm", "--lr-schedule", "onecycle"])
    ds = A.settings_from_args(args)
    assert ds.preset == "reference" and ds.latent_dim == 32 and not ds.weight_norm
    assert ds.lr_schedule == "onecycle" and ds.hidden_dim == 512  # the rest: the preset's


def test_collection_is_checked():
    xyz = np.zeros((10, 3), np.float32)
    sdf = np.zeros(10, np.float32)
    with pytest.raises(SDFReconError, match="one name per shape"):
        A.train_space([(xyz, sdf)], ["a", "b"], tiny())
    with pytest.raises(SDFReconError, match="same name"):
        A.train_space([(xyz, sdf), (xyz, sdf)], ["a", "a"], tiny())
    with pytest.raises(SDFReconError, match="NaN"):
        A.train_space([(xyz, sdf * np.nan)], ["a"], tiny())
    with pytest.raises(SDFReconError, match="unit sphere"):
        A.train_space([(xyz + 5, sdf)], ["a"], tiny())
    with pytest.raises(SDFReconError, match=r"\(M, 3\)"):
        A.train_space([(xyz[:, :2], sdf)], ["a"], tiny())


# --------------------------------------------------------------------------------------------
# training and the space


@pytest.mark.slow
def test_trained_codes_reconstruct_their_own_shapes(space, held_out):
    assert space.names == NAMES and space.codes.shape == (4, 16)
    assert space.history["data_loss"][-1] < 0.5 * space.history["data_loss"][0]
    for i, name in enumerate(NAMES):
        x, y = held_out[name]
        constant = clamped_error(np.full_like(y, np.clip(y, -0.1, 0.1).mean()), y)
        errors = [clamped_error(space.evaluate(space.codes[j], x), y) for j in range(4)]
        own = errors[i]
        assert own < 0.6 * constant, (name, own, constant)
        assert own < 0.6 * min(e for j, e in enumerate(errors) if j != i), (name, errors)


def test_a_trained_code_meshes_into_its_shape(space):
    res = 32
    grid = Grid((-1.0, -1.0, -1.0), 2.0 / res, (res + 1,) * 3)
    mesh, _ = extract_surface(space.field(space.code("big_sphere")), grid, adaptive=True)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(np.median(radius) - 0.75) < 0.05
    mesh, _ = extract_surface(space.field(space.code("small_sphere")), grid, adaptive=True)
    assert abs(np.median(np.linalg.norm(mesh.vertices, axis=1)) - 0.35) < 0.05


def test_same_seed_same_space(collection):
    ds = tiny(epochs=4)
    a, b = A.train_space(*collection, ds), A.train_space(*collection, ds)
    assert a.history["loss"] == b.history["loss"]
    assert np.array_equal(a.codes, b.codes)
    c = A.train_space(*collection, tiny(epochs=4, seed=1))
    assert not np.array_equal(a.codes, c.codes)


def test_dropout_masks_follow_the_seed(collection):
    ds = tiny(epochs=3, dropout=0.2, chunk_samples=1024)
    a, b = A.train_space(*collection, ds), A.train_space(*collection, ds)
    assert a.history["loss"] == b.history["loss"]


# --------------------------------------------------------------------------------------------
# files


def test_saved_space_round_trips(space, tmp_path):
    path = space.save(tmp_path / "space")
    assert path.suffix == ".safetensors"
    meta, state = modelfile.read(path)
    assert meta["kind"] == "deepsdf" and meta["names"] == NAMES
    loaded = A.Space.load(path)
    assert loaded.names == NAMES and np.array_equal(loaded.codes, space.codes)
    assert loaded.settings == space.settings
    x = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    for name in NAMES:
        assert np.array_equal(loaded.evaluate(loaded.code(name), x),
                              space.evaluate(space.code(name), x))
    assert loaded.history["epoch_loss"] == pytest.approx(space.history["epoch_loss"])


def _small_space():
    ds = tiny(latent_dim=4, hidden_dim=16, num_layers=2, skip_layer=1)
    return A.Space(A.build_decoder(ds), np.zeros((2, 4), np.float32), ["a", "b"], ds)


def _rewrite(path, out, change_meta=None, change_state=None):
    meta, state = modelfile.read(path)
    if change_meta:
        change_meta(meta)
    if change_state:
        change_state(state)
    return modelfile.write(out, meta, state)


def _set_setting(key, value):
    def change(meta):
        values = json.loads(meta["settings"])
        values[key] = value
        meta["settings"] = json.dumps(values)
    return change


@pytest.mark.parametrize("change_meta, change_state, words", [
    (lambda m: m.update(kind="imnet"), None, "kind 'imnet'"),
    (lambda m: m.update(format="blender_sdf_recon.decoder"), None, "not a shape space"),
    (lambda m: m.update(version=99), None, "incompatible version"),
    (_set_setting("clamp", float("nan")), None, "finite"),
    (_set_setting("hidden_dim", "16"), None, "whole number"),
    (_set_setting("colour", "red"), None, "unknown setting"),
    (_set_setting("hidden_dim", 4096), None, "weights"),  # bounded before anything is built
    (lambda m: m.update(names=["a", "a"]), None, "same name"),
    (lambda m: m.update(names=["a", 7]), None, "not text"),
    (None, lambda s: s.update(codes=np.zeros((3, 4), np.float32)), "codes"),
    (None, lambda s: s.update(codes=np.full((2, 4), np.nan, np.float32)), "NaN"),
    (None, lambda s: s.pop("decoder.out.bias"), "do not match"),
])
def test_damaged_space_files_are_refused(tmp_path, change_meta, change_state, words):
    good = _small_space().save(tmp_path / "good.safetensors")
    bad = _rewrite(good, tmp_path / "bad.safetensors", change_meta, change_state)
    with pytest.raises(ModelFileError, match=words):
        A.Space.load(bad)


def test_truncated_and_foreign_files_are_refused(tmp_path):
    good = _small_space().save(tmp_path / "good.safetensors")
    data = good.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[:len(data) - 10])
    with pytest.raises(ModelFileError):
        A.Space.load(cut)
    foreign = tmp_path / "foreign.safetensors"  # a safetensors file from elsewhere
    header = json.dumps({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}).encode()
    foreign.write_bytes(len(header).to_bytes(8, "little") + header + b"\0\0\0\0")
    with pytest.raises(ModelFileError, match="not a decoder saved by"):
        A.Space.load(foreign)
    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps({"meta": {}, "state_dict": {}}))
    with pytest.raises(ModelFileError, match="refused"):
        A.Space.load(evil)
    with pytest.raises(ModelFileError, match="not found"):
        A.Space.load(tmp_path / "missing.safetensors")


def test_sample_files(tmp_path):
    xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 3)).astype(np.float32)
    sdf = np.linalg.norm(xyz, axis=1) - 0.3
    np.savez(tmp_path / "a.npz", xyz=xyz, sdf=sdf)
    got = A.read_samples(tmp_path / "a.npz")
    assert np.array_equal(got[0], xyz) and np.allclose(got[1], sdf)
    both = np.column_stack([xyz, sdf]).astype(np.float32)
    np.savez_compressed(tmp_path / "deepsdf.npz", pos=both[sdf >= 0], neg=both[sdf < 0])
    x2, s2 = A.read_samples(tmp_path / "deepsdf.npz")
    assert len(x2) == 100 and ((s2 < 0) == (np.linalg.norm(x2, axis=1) < 0.3)).all()
    np.savez(tmp_path / "obj.npz", xyz=np.array([None] * 3, dtype=object), sdf=sdf)
    with pytest.raises(InputFileError, match="not numbers"):
        A.read_samples(tmp_path / "obj.npz")
    np.savez(tmp_path / "other.npz", points=xyz)
    with pytest.raises(InputFileError, match="neither"):
        A.read_samples(tmp_path / "other.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(InputFileError, match="not a readable"):
        A.read_samples(tmp_path / "text.npz")


def test_declared_huge_sample_arrays_are_refused_before_reading(tmp_path):
    import io
    import zipfile

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False,
                                               "shape": (10**9, 3)})
    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as zf:
        zf.writestr("xyz.npy", buf.getvalue())
        zf.writestr("sdf.npy", buf.getvalue())
    with pytest.raises(InputFileError, match="declares"):
        A.read_samples(tmp_path / "huge.npz")


# --------------------------------------------------------------------------------------------
# fitting and interpolation


def _closest_shape(space, code, held_out):
    errors = {name: clamped_error(space.evaluate(code, x), y) for name, (x, y) in
              held_out.items()}
    return min(errors, key=errors.get), errors


@pytest.mark.parametrize("name", ["small_sphere", "torus"])
def test_fitting_200_points_recovers_the_training_shape(space, held_out, name):
    points, normals = surface_points(SDFS[name], 200, seed=5)
    code, info = A.fit_code(space, points, normals, iterations=150, batch=200)
    best, errors = _closest_shape(space, code, held_out)
    assert best == name, errors
    assert info["nearest"] == name and info["iterations"] == 150 and info["normals"]
    assert info["residual"] < 0.02 and info["seconds"] > 0


def test_fitting_without_normals_and_from_a_partial_cloud(space, held_out):
    points, normals = surface_points(SDFS["box"], 600, seed=6)
    code, _ = A.fit_code(space, points, None, iterations=150, batch=300)
    assert _closest_shape(space, code, held_out)[0] == "box"
    half = points[:, 0] > 0.1  # one side only
    code, info = A.fit_code(space, points[half], normals[half], iterations=150, batch=300)
    assert _closest_shape(space, code, held_out)[0] == "box"
    assert info["points"] == int(half.sum())


def test_residual_tells_a_cloud_the_space_cannot_explain(space):
    near, n_near = surface_points(SDFS["big_sphere"], 300, seed=7)
    rng = np.random.default_rng(1)  # points scattered through the ball: no surface holds them
    d = rng.normal(size=(300, 3))
    scattered = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.random((300, 1)) ** (1 / 3)
    _, good = A.fit_code(space, near, n_near, iterations=150, batch=300)
    _, bad = A.fit_code(space, 0.9 * scattered, None, iterations=150, batch=300)
    assert bad["residual"] > 2 * good["residual"], (good["residual"], bad["residual"])


def test_fit_code_inputs_are_checked(space):
    with pytest.raises(SDFReconError, match="finite points"):
        A.fit_code(space, np.full((5, 3), np.nan))
    with pytest.raises(SDFReconError, match="normals"):
        A.fit_code(space, np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(SDFReconError, match="zero length"):
        A.fit_code(space, np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(SDFReconError, match="16 finite numbers"):
        A.fit_code(space, np.zeros((5, 3)), init=np.zeros(3))
    before = [p.requires_grad for p in space.decoder.parameters()]
    A.fit_code(space, np.zeros((5, 3)), iterations=2, init="zero")
    assert [p.requires_grad for p in space.decoder.parameters()] == before


def test_interpolation_endpoints_are_the_codes(space):
    a, b = space.code(0), space.code(3)
    path = A.interpolate(a, b, 5)
    assert path.shape == (5, 16) and path.dtype == np.float32
    assert np.array_equal(path[0], a) and np.array_equal(path[-1], b)
    assert np.allclose(path[2], 0.5 * (a + b), atol=1e-7)
    with pytest.raises(SDFReconError, match="2 steps"):
        A.interpolate(a, b, 1)
    with pytest.raises(SDFReconError, match="cannot interpolate"):
        A.interpolate(a, b[:3], 3)


# --------------------------------------------------------------------------------------------
# cancel


def _cancel_after_start(target, phase):
    progress = Progress()
    outcome = {}

    def run():
        try:
            target(progress)
            outcome["result"] = "finished"
        except Cancelled:
            outcome["result"] = "cancelled"
        outcome["at"] = time.monotonic()

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 30
    while progress.snapshot()[1].fraction <= 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    # the cancel lands in the phase the test names, after its first step
    stage = progress.snapshot()[1]
    assert stage.phase == phase and stage.fraction > 0, (stage.phase, stage.fraction)
    asked = time.monotonic()
    progress.cancel()
    thread.join(10)
    assert not thread.is_alive()
    return outcome["result"], outcome["at"] - asked


def test_cancel_stops_training_within_a_second(collection):
    ds = tiny(epochs=100000, hidden_dim=128, samples_per_shape=4096, chunk_samples=4096)
    result, waited = _cancel_after_start(lambda p: A.train_space(*collection, ds, p), "training")
    assert result == "cancelled" and waited < 1.0


def test_cancel_stops_fitting_within_a_second(space):
    points, normals = surface_points(SDFS["torus"], 300, seed=8)
    result, waited = _cancel_after_start(
        lambda p: A.fit_code(space, points, normals, iterations=10**6, progress=p),
        "fitting")
    assert result == "cancelled" and waited < 1.0


# --------------------------------------------------------------------------------------------
# distributed


def _run_train(tmp_path, tag, nproc):
    out, hist = tmp_path / f"{tag}.safetensors", tmp_path / f"{tag}.json"
    args = ["-m", "blender_sdf_recon.core.spaces.deepsdf.model", "train", "--demo", "4",
            "--demo-samples", "3000", "--preset", "custom", "--latent-dim", "8",
            "--hidden-dim", "32", "--num-layers", "3", "--skip-layer", "2", "--dropout", "0.1",
            "--epochs", "6", "--shapes-per-batch", "2", "--samples-per-shape", "512",
            "--chunk-samples", "256", "--lr-decoder", "0.005", "--lr-codes", "0.02",
            "--code-reg-ramp", "2", "--threads", "1", "--seed", "3", "--quiet",
            "--out", str(out), "--history-json", str(hist)]
    if nproc > 1:
        args = ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                str(nproc)] + args
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable] + args, cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(hist.read_text()), A.Space.load(out)


#: the largest relative difference allowed between the per-step losses of one process and two
#: (same global batch, seed and dropout masks: only the order of floating-point sums differs)
DISTRIBUTED_RTOL = 1e-4


@pytest.mark.slow
def test_two_processes_follow_the_single_process_trajectory(tmp_path):
    one, space_one = _run_train(tmp_path, "one", 1)
    two, space_two = _run_train(tmp_path, "two", 2)
    assert two["world_size"] == 2 and one["world_size"] == 1
    a, b = np.array(one["loss"]), np.array(two["loss"])
    assert len(a) == len(b) == 12  # 6 epochs x (4 shapes / 2 per step)
    deviation = float(np.max(np.abs(a - b) / np.abs(a)))
    print(f"max relative loss deviation, 1 vs 2 processes: {deviation:.2e}")
    assert deviation < DISTRIBUTED_RTOL
    assert a[-1] < a[0]  # it did train
    assert space_two.names == space_one.names
    assert np.allclose(space_two.codes, space_one.codes, atol=1e-4, rtol=0)
    x = np.random.default_rng(0).uniform(-1, 1, (300, 3))
    assert np.allclose(space_two.evaluate(space_two.codes[1], x),
                       space_one.evaluate(space_one.codes[1], x), atol=1e-4)


def test_memory_estimate_and_samples_helper():
    ref = A.deepsdf_preset("reference", chunk_samples=16384)
    need = A.estimate_memory(ref, 64)
    # 16384 rows x 8 layers x 512 x 4 tensors x 4 bytes, plus 16 bytes per weight
    assert 0.9e9 < need < 1.3e9
    assert A.estimate_memory(A.deepsdf_preset("reference", chunk_samples=4096), 64) < need / 3
    # automatic chunks: about a third of a second of work on a CPU core, big ones on a GPU
    auto = A.deepsdf_preset("reference")
    assert A.chunk_rows(auto) == 1024 and A.chunk_rows(auto, "cuda") == 65536
    assert A.chunk_rows(A.deepsdf_preset("fast")) >= 8 * 1024  # one chunk per fast step
    f = SDFS["torus"]
    xyz, sdf = A.samples_from_sdf(f, 3000, seed=1)
    assert xyz.shape == (3000, 3) and sdf.shape == (3000,) and xyz.dtype == np.float32
    assert np.linalg.norm(xyz, axis=1).max() <= 1.0 + 1e-6
    assert np.allclose(sdf, f(xyz.astype(np.float64)), atol=1e-6)
    near = np.abs(sdf) < 0.1
    assert 0.7 < near.mean() < 0.98  # mostly near the surface, some far (DeepSDF's mix)
    assert 0.2 < (sdf < 0).mean() < 0.8
