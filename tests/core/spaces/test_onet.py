"""Occupancy Networks (core/spaces/onet/model.py): conditional batch normalisation, the PointNet
encoder's order invariance, exact labels of the uniform points and their cache, ONet on a few
shapes against chance, safe model files, cancel, and fitting as one encoder pass."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_autodecoder import _cancel_after_start  # noqa: E402

from blender_sdf_recon import cli  # noqa: E402
from blender_sdf_recon.core import spaces  # noqa: E402
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.errors import ModelFileError, SDFReconError  # noqa: E402
from blender_sdf_recon.core.io import modelfile
from blender_sdf_recon.core.spaces import onet as onet_model  # noqa: E402
from blender_sdf_recon.core.spaces.onet import model as onet

BOX_POINTS = 20_000


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread):
    """Every test here runs torch on one thread (see conftest)."""


def test_onet_is_a_built_in_space_model():
    assert spaces.get("onet") is onet_model.MODEL and not onet_model.MODEL.residual_warning


def tiny(**kw):
    values = dict(latent_dim=32, encoder_dim=32, hidden_dim=64, num_blocks=3, input_points=256,
                  box_points=BOX_POINTS, points_per_shape=512, batch_shapes=2, epochs=150,
                  lr=3e-3, noise=0.005)
    values.update(kw)
    return onet.onet_preset("fast", **values)


@pytest.fixture(scope="module")
def coll(tmp_path_factory):
    root = tmp_path_factory.mktemp("onet") / "coll"
    assert cli.main(["collection", "generate", "--family", "sofa", "--count", "5", "--seed",
                     "3", "--test-fraction", "0.2", "--resolution", "48", "--out", str(root),
                     "--quiet"]) == 0
    return collection.load(root)


@pytest.fixture(scope="module")
def data(coll):
    names = list(coll.train)
    by = onet.occupancy_samples(coll, names, BOX_POINTS)
    return [coll.mesh(n) for n in names], [by[n] for n in names], names


@pytest.fixture(scope="module")
def space(data):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return onet.train_space(*data, tiny())
    finally:
        torch.set_num_threads(before)


def _randomise(module, seed=0):
    """Non-zero weights everywhere (ONet starts the code's layers at zero: a fresh decoder
    ignores the code)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=g))
    return module


# --------------------------------------------------------------------------------------------
# the networks


def test_conditional_batch_norm_is_batch_norm_then_an_affine_map_of_the_code():
    torch.manual_seed(0)
    cbn = _randomise(onet.build_cbn(4, 6)).eval()
    cbn.bn.running_mean.copy_(torch.randn(6))
    cbn.bn.running_var.copy_(torch.rand(6) + 0.5)
    x = torch.randn(1, 50, 6).expand(2, 50, 6).contiguous()  # the same features twice
    c = torch.randn(1, 4).expand(2, 4).contiguous()
    with torch.no_grad():
        same = cbn(x, c)
        assert torch.equal(same[0], same[1])  # equal codes, equal output
        moved = c.clone()
        moved[1, 2] += 1.0
        out = cbn(x, moved)
        assert torch.equal(out[0], same[0])  # one shape's code does not touch another's
        assert (out[1] - same[1]).abs().max() > 1e-2
        bn = (x - cbn.bn.running_mean) / torch.sqrt(cbn.bn.running_var + cbn.bn.eps)
        want = cbn.gamma(moved)[:, None] * bn + cbn.beta(moved)[:, None]
        assert torch.allclose(out, want, atol=1e-5)
    # and through a whole decoder: the code changes the occupancy
    dec = _randomise(onet.build_decoder(4, 16, 2)).eval()
    q = torch.rand(1, 200, 3) * 2 - 1
    with torch.no_grad():
        a, b = dec(q, c[:1]), dec(q, moved[1:])
        assert (a - b).abs().max() > 1e-2 and torch.equal(a, dec(q, c[:1]))


def test_pointnet_encoder_ignores_the_order_of_the_points():
    torch.manual_seed(0)
    enc = _randomise(onet.build_encoder(16, 24)).eval()
    cloud = torch.rand(2, 700, 3) * 2 - 1
    perm = torch.randperm(700)
    with torch.no_grad():
        a = enc(cloud)
        b = enc(cloud[:, perm])
        assert a.shape == (2, 16)
        assert torch.allclose(a, b, rtol=0, atol=1e-5 * float(a.abs().max()))
        moved = cloud.clone()
        moved[0, 5] = torch.tensor([0.99, -0.99, 0.99])  # a new extreme point counts
        c = enc(moved)
        assert (c[0] - a[0]).abs().max() > 1e-4 and torch.equal(c[1], a[1])


def test_settings_presets_and_limits():
    ref = onet_model.MODEL.preset("reference")
    assert (ref.latent_dim, ref.encoder_dim, ref.hidden_dim, ref.num_blocks, ref.lr,
            ref.batch_shapes, ref.points_per_shape, ref.noise) == (512, 512, 256, 5, 1e-4, 64,
                                                                   2048, 0.005)
    assert onet_model.MODEL.preset("custom", epochs=3).preset == "custom"
    s = onet.onet_preset("fast")
    assert (s.input_points, s.noise) == (3000, 0.005)
    assert onet.parameters(s) == sum(p.numel() for net in onet.networks(s)
                                     for p in net.parameters())
    with pytest.raises(SDFReconError, match="points_per_shape"):
        onet.onet_preset("fast", box_points=100, points_per_shape=200)
    with pytest.raises(SDFReconError, match="unknown ONet setting"):
        onet.onet_preset("fast", shapes_per_batch=3)
    with pytest.raises(SDFReconError, match="noise"):
        onet.onet_preset("fast", noise=float("nan"))


# --------------------------------------------------------------------------------------------
# labelled points


def test_labels_equal_the_sign_of_the_distance_with_few_queries():
    centre = np.array([0.1, -0.05, 0.2])
    calls = []

    def sdf(p):
        calls.append(len(p))
        return np.linalg.norm(p - centre, axis=1) - 0.6

    pts = np.random.default_rng(1).uniform(-onet.BOX, onet.BOX, (30000, 3))
    inside, queries = onet.label_points(sdf, pts)
    assert np.array_equal(inside, np.linalg.norm(pts - centre, axis=1) < 0.6)
    assert queries == sum(calls) < 0.5 * len(pts)


def test_sample_cache_is_reused_keyed_and_repaired(coll):
    name = coll.train[0]
    points, inside = onet.occupancy_samples(coll, [name], 5000)[name]
    cache = coll.root / onet.SAMPLE_DIR / f"{name}.npz"
    assert points.shape == (5000, 3) and points.dtype == np.float16
    assert np.abs(points.astype(np.float64)).max() <= onet.BOX
    assert 0 < inside.mean() < 0.5
    signed = collection.SignedDistance(coll.mesh(name), coll.record(name)["sign"])
    assert np.array_equal(inside, signed.query(points.astype(np.float64))[0] < 0)
    stamp = cache.stat().st_mtime_ns
    again = onet.occupancy_samples(coll, [name], 5000)[name]
    assert cache.stat().st_mtime_ns == stamp
    assert np.array_equal(again[0], points) and np.array_equal(again[1], inside)
    for damage in (b"damaged", cache.read_bytes()[:300]):
        cache.write_bytes(damage)
        fixed = onet.occupancy_samples(coll, [name], 5000)[name]
        assert np.array_equal(fixed[0], points) and np.array_equal(fixed[1], inside)
    other = onet.occupancy_samples(coll, [name], 4000)[name]  # another count: made again
    assert len(other[0]) == 4000


# --------------------------------------------------------------------------------------------
# training


@pytest.mark.slow
def test_onet_reconstructs_its_training_shapes_far_better_than_chance(data, space):
    _, samples, names = data
    h = space.history
    assert len(h["epoch_loss"]) == 150 and h["seconds"] > 0
    assert np.mean(h["epoch_loss"][-5:]) < 0.5 * h["epoch_loss"][0]
    ious, errors, chance = [], [], []
    for i, (points, inside) in enumerate(samples):
        q = points.astype(np.float32)
        pred = space.occupancy(space.code(i), q) >= space.settings.threshold
        ious.append((pred & inside).sum() / (pred | inside).sum())
        errors.append((pred != inside).mean())
        chance.append(min(inside.mean(), 1 - inside.mean()))  # the best constant's error
    # the constant "outside" has IoU 0
    assert np.mean(ious) > 0.45, ious
    assert np.mean(errors) < 0.6 * np.mean(chance), (errors, chance)
    # a fresh cloud of each shape (another seed than training's) is encoded as well
    fresh = []
    for i, mesh in enumerate(data[0]):
        cloud, _ = collection.input_cloud(mesh, 256, 0.005, seed=50 + i)
        code, _ = onet.fit(space, cloud)
        fresh.append(onet.volume_iou(space, code, samples[i][0].astype(np.float32),
                                     samples[i][1]))
    assert np.mean(fresh) > 0.9 * np.mean(ious), (fresh, ious)


def test_cancel_stops_training_within_a_second(data):
    result, waited = _cancel_after_start(
        lambda p: onet.train_space(*data, tiny(epochs=100000), p), "training")
    assert result == "cancelled" and waited < 1.0


# --------------------------------------------------------------------------------------------
# fitting and the field


def test_fit_is_one_order_free_encoder_pass_that_ignores_normals(coll, space):
    mesh = coll.mesh(coll.train[1])
    for count in (200, 5000):  # below and above input_points (256): all, or a subsample
        cloud, normals = collection.input_cloud(mesh, count, 0.005, seed=7)
        code, info = onet_model.MODEL.fit(space, cloud, None, iterations=0)
        perm = np.random.default_rng(0).permutation(count)
        code_p, info_p = onet_model.MODEL.fit(space, cloud[perm], normals[perm],
                                              iterations=400)
        assert np.allclose(code, code_p, rtol=0, atol=1e-5), count
        assert info_p["residual"] == pytest.approx(info["residual"], rel=1e-4)
        assert info_p["iterations"] == 0 and info_p["iterations_ignored"] == 400
        assert info["encoded_points"] == min(count, 256) and info["points"] == count
        assert 0 <= info["residual"] <= 1 and info["residual_median"] <= 1
        assert info["nearest"] in space.names
    # a subsample's seed changes the code, not the shape much
    other, _ = onet.fit(space, cloud, seed=1)
    assert not np.array_equal(other, code)


def test_field_is_negative_inside_and_meshes(coll, space):
    code = space.code(0)
    q = np.random.default_rng(0).uniform(-1, 1, (4000, 3))
    values, ok = onet_model.MODEL.field(space, code)(q)
    assert ok is None and values.dtype == np.float32
    occ = space.occupancy(code, q)
    assert np.array_equal(values < 0, occ > space.settings.threshold)
    mesh = spaces.mesh_of(onet_model.MODEL, space, code, 48)
    assert mesh.num_faces > 100
    from blender_sdf_recon.core.eval.setmetrics import chamfer_distance
    from blender_sdf_recon.core.meshing.mesh import sample_surface

    a, _ = sample_surface(mesh, 5000, seed=0)
    b, _ = sample_surface(coll.mesh(space.names[0]), 5000, seed=1)
    assert chamfer_distance(a, b).l1 < 0.1


# --------------------------------------------------------------------------------------------
# files


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_space_file_round_trip(space, tmp_path, suffix):
    p = space.save(tmp_path / f"onet{suffix}")
    assert spaces.kind_of(p) == "onet"
    model, back = spaces.load(p)
    assert model.id == "onet" and back.names == space.names
    assert np.array_equal(back.codes, space.codes)
    q = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert np.allclose(back.logits(back.code(1), q), space.logits(space.code(1), q),
                       atol=1e-5)
    assert back.history["epoch_loss"] == space.history["epoch_loss"]


def _rewrite(src, dst, meta_change=None, state_change=None):
    meta, state = modelfile.read(src)
    if meta_change:
        meta_change(meta)
    if state_change:
        state_change(state)
    # as tensors: modelfile.write would store a 0-d numpy array (a batch norm's
    # num_batches_tracked) in a .pt file as shape (1,), and the file be refused for that
    modelfile.write(dst, meta, {k: torch.from_numpy(np.array(v)) for k, v in state.items()})
    return dst


def _settings(meta, **kv):
    values = json.loads(meta["settings"])
    values.update(kv)
    meta["settings"] = json.dumps(values)


def _set(state, key, index, value):
    state[key] = state[key].copy()
    state[key][index] = value


DAMAGE = {  # what is changed, and what the refusal says
    "kind": (dict(meta_change=lambda m: m.__setitem__("kind", "imnet")), "of kind 'imnet'"),
    "unknown setting": (dict(meta_change=lambda m: _settings(m, evil=1)), "evil"),
    "bad setting": (dict(meta_change=lambda m: _settings(m, hidden_dim=-4)), "hidden_dim"),
    "huge": (dict(meta_change=lambda m: _settings(m, hidden_dim=4096, num_blocks=32,
                                                  latent_dim=4096)), "weights, more than"),
    "names": (dict(meta_change=lambda m: m.__setitem__("names", ["a", "a", "b", "c"])),
              "same name"),
    "shape": (dict(state_change=lambda s: s.__setitem__(
        "decoder.fc_p.weight", s["decoder.fc_p.weight"][:, :2].copy())), r"\(decoder.fc_p.w"),
    "codes": (dict(state_change=lambda s: s.__setitem__("codes", s["codes"][:, :3].copy())),
              "its codes"),
    "missing": (dict(state_change=lambda s: s.pop("encoder.fc_c.bias")), r"\(encoder.fc_c.b"),
    "nan": (dict(state_change=lambda s: _set(s, "encoder.fc_pos.weight", (0, 0), np.nan)),
            "encoder.fc_pos.weight holds NaN"),
    "variance": (dict(state_change=lambda s: _set(s, "decoder.bn.bn.running_var", 0, -1.0)),
                 "variance decoder.bn.bn.running_var is not positive"),
    "dtype": (dict(state_change=lambda s: s.__setitem__(
        "decoder.fc_out.bias", s["decoder.fc_out.bias"].astype(np.float64))),
        "is float64, not float32"),
    "truncated": (None, "truncated|does not fit"),
}


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
@pytest.mark.parametrize("what", list(DAMAGE))
def test_damaged_space_files_are_refused_by_name(space, tmp_path, what, suffix):
    src = space.save(tmp_path / f"ok{suffix}")
    change, reason = DAMAGE[what]
    if change is None:
        bad = tmp_path / f"truncated{suffix}"
        bad.write_bytes(src.read_bytes()[: src.stat().st_size * 2 // 3])
    else:
        bad = _rewrite(src, tmp_path / f"{what.replace(' ', '_')}{suffix}", **change)
    load = onet.Space.load if what == "kind" else spaces.load  # spaces.load: IM-NET's loader
    with pytest.raises(ModelFileError, match=bad.name) as refused:
        load(bad)
    assert refused.match(reason)


# --------------------------------------------------------------------------------------------
# the CLI


def test_cli_trains_with_onet_options_and_the_prior_method_uses_a_space(coll, space, tmp_path,
                                                                        capsys):
    out = tmp_path / "cli.safetensors"
    assert cli.main(["space", "train", str(coll.root), "--model", "onet", "--latent-dim", "8",
                     "--encoder-dim", "8", "--hidden-dim", "16", "--num-blocks", "1",
                     "--input-points", "128", "--noise", "0.01", "--box-points",
                     str(BOX_POINTS), "--points-per-shape", "256", "--batch-shapes", "2",
                     "--epochs", "2", "--threads", "1", "--out", str(out), "--json",
                     "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "onet" and summary["shapes"] == len(coll.train)
    _, trained = spaces.load(out)
    assert (trained.settings.noise, trained.settings.input_points) == (0.01, 128)
    assert len(trained.history["epoch_loss"]) == 2
    from blender_sdf_recon.core.meshing.mesh import sample_surface

    model_file = space.save(tmp_path / "space.safetensors")
    pts, _ = sample_surface(coll.mesh(coll.test[0]), 800, seed=1)
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, pts)
    assert cli.main(["reconstruct", str(cloud), "--method", "prior", "--space",
                     str(model_file), "--resolution", "48", "-o", str(tmp_path / "prior.ply"),
                     "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["prior"]["kind"] == "onet" and result["prior"]["iterations"] == 0
    assert 0 <= result["prior"]["residual"] <= 1 and not result.get("warnings")
