"""IM-NET, IM-AE and IM-GAN (core/spaces/imnet/model.py): the weighted loss, the document's
sampler, the progressive stages, the auto-encoder on a few shapes, the gradient penalty,
generation per seed, safe model files, cancel, prior fitting, and the CLI from collection to
generated meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_autodecoder import _cancel_after_start  # noqa: E402

from blender_sdf_recon import cli, core  # noqa: E402
from blender_sdf_recon.core import spaces  # noqa: E402
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.errors import (  # noqa: E402
    ModelFileError,
    SDFReconError,
)
from blender_sdf_recon.core.io import modelfile
from blender_sdf_recon.core.meshing.mesh import sample_surface  # noqa: E402
from blender_sdf_recon.core.progress import Progress  # noqa: E402
from blender_sdf_recon.core.spaces.imnet import model as imnet


def sphere_sdf(radius=0.5, centre=(0.0, 0.0, 0.0)):
    c = np.asarray(centre)
    return lambda p: np.linalg.norm(np.asarray(p) - c, axis=1) - radius


def tiny(**kw):
    values = dict(stages="16,32", epochs=3, width=64, num_layers=3, min_width=16,
                  encoder_channels=4, latent_dim=16, shapes_per_batch=2,
                  points_per_shape=1024, lr=2e-3)
    values.update(kw)
    return imnet.imnet_preset("fast", **values)


@pytest.fixture(scope="module")
def coll(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("imnet") / "coll"
    assert cli.main(["collection", "generate", "--family", "sofa", "--count", "5", "--seed",
                     "3", "--test-fraction", "0.2", "--resolution", "48", "--out", str(root),
                     "--quiet"]) == 0
    return collection.load(root)


@pytest.fixture(scope="module")
def data(coll):
    names = list(coll.train)
    by = imnet.voxel_samples(coll, names, (16, 32, 64))
    return [by[n] for n in names], names


@pytest.fixture(scope="module")
def space(data):
    vox, names = data
    return imnet.train_space(vox, names, tiny(stages="16,32,64", stage_epochs="50,50,100",
                                              width=128, min_width=32))


def test_fast_preset_networks_train_save_and_load(data, tmp_path):
    """The shipped fast preset as it is (its 512-wide decoder, every other default) trains a
    step, passes the model file's checks on save and load, and decodes the same after."""
    vox, names = data
    s = imnet.imnet_preset("fast", epochs=1, threads=1)
    assert s.widths() == [512, 256, 128, 64]
    sp = imnet.train_space(vox, names, s)
    assert np.isfinite(sp.history["epoch_loss"]).all()
    _, back = spaces.load(sp.save(tmp_path / "fast.safetensors"))
    assert back.settings.width == 512 and back.settings.preset == "fast"
    pts = np.random.default_rng(0).uniform(-1, 1, (256, 3)).astype(np.float32)
    np.testing.assert_allclose(back.occupancy(back.codes[0], pts),
                               sp.occupancy(sp.codes[0], pts), atol=1e-6)


# --------------------------------------------------------------------------------------------
# loss and sampling


def test_weighted_mse_by_hand():
    pred = torch.tensor([1.0, 0.0, 0.5, 0.2])
    target = torch.tensor([1.0, 1.0, 0.0, 0.0])
    w = torch.tensor([1.0, 2.0, 0.5, 0.5])
    # (1*0 + 2*1 + 0.5*0.25 + 0.5*0.04) / (1 + 2 + 0.5 + 0.5) = 2.145 / 4
    assert float(imnet.weighted_mse(pred, target, w)) == pytest.approx(2.145 / 4)
    assert float(imnet.weighted_mse(pred, target, torch.ones(4))) == pytest.approx(
        float(((pred - target) ** 2).mean()))


def test_coarse_to_fine_voxels_equal_direct_evaluation():
    sdf = sphere_sdf(0.61, (0.05, -0.1, 0.02))
    vols, queries = imnet.voxelize(sdf, (16, 32, 64, 128))
    for r, occ in vols.items():
        direct = (sdf(imnet.centres(r)) < 0).reshape(r, r, r)
        assert np.array_equal(occ, direct), r
    # exact queries only near the surface at the finer levels
    assert queries[16] == 16 ** 3
    assert queries[128] < 0.1 * 128 ** 3


def test_sampler_counts_per_resolution_and_the_band():
    sv = imnet.shape_voxels(sphere_sdf(0.6), (16, 32, 64, 128), seed=0, name="s")
    assert {r: len(p[0]) for r, p in sv.points.items()} == {16: 4096, 32: 8192, 64: 32768,
                                                            128: 131072}
    assert sv.volume.shape == (64, 64, 64)
    from scipy import ndimage

    for r in (32, 64, 128):
        idx, inside, near = sv.points[r]
        assert len(np.unique(idx)) == len(idx)
        c = imnet.centres(r)[idx]
        assert np.array_equal(inside, np.linalg.norm(c, axis=1) < 0.6)
        occ = (np.linalg.norm(imnet.centres(r), axis=1) < 0.6).reshape(r, r, r)
        # Chebyshev distance (in voxels) to the nearest boundary voxel
        boundary = imnet.band(occ, 0)
        dist = ndimage.distance_transform_cdt(~boundary, metric="chessboard").reshape(-1)
        assert (dist[idx[near]] <= 3).all() and (dist[idx[~near]] > 3).all()
        band_total = int((dist <= 3).sum())
        if band_total >= imnet.POINT_COUNTS[r]:
            assert near.all()
        else:
            assert near.sum() == band_total  # every band voxel, then others up to the count


def test_point_weights_band_void_and_inside():
    """band 1, void ``void_weight``; an inside point's weight is multiplied by
    ``inside_weight`` (1 by default: the document's loss)."""
    sv = imnet.shape_voxels(sphere_sdf(0.3), (32,), seed=0, name="w")
    _, inside, near = sv.points[32]
    for factor in (1.0, 4.0):
        s = imnet.imnet_preset("fast", void_weight=0.25, inside_weight=factor)
        w = imnet._Batcher([sv], 32, s, "cpu").weight[0].numpy()
        want = np.where(near, 1.0, 0.25) * np.where(inside, factor, 1.0)
        assert np.array_equal(w, want.astype(np.float32))
        assert {1.0, 0.25} <= set(np.unique(w[~inside]))


def test_small_shape_fills_up_with_void_points():
    sv = imnet.shape_voxels(sphere_sdf(0.15), (32,), seed=0, name="small")
    idx, inside, near = sv.points[32]
    assert len(idx) == 8192 and 0 < near.sum() < 8192 and inside.sum() > 0


def test_voxel_cache_is_reused_and_keyed(coll):
    name = coll.train[0]
    a = imnet.voxel_samples(coll, [name], (16, 32, 64))[name]
    cache = coll.root / imnet.VOXEL_DIR / f"{name}.npz"
    assert cache.is_file()
    stamp = cache.stat().st_mtime_ns
    b = imnet.voxel_samples(coll, [name], (16, 32, 64))[name]
    assert cache.stat().st_mtime_ns == stamp
    assert np.array_equal(a.volume, b.volume)
    for r in (16, 32, 64):
        for x, y in zip(a.points[r], b.points[r], strict=True):
            assert np.array_equal(x, y)
    cache.write_bytes(b"damaged")
    c = imnet.voxel_samples(coll, [name], (16, 32, 64))[name]
    assert np.array_equal(a.volume, c.volume)


# --------------------------------------------------------------------------------------------
# training


@pytest.mark.slow
def test_progressive_stage_starts_from_the_previous_weights(data):
    vox, names = data
    s = tiny(stages="16,32", stage_epochs="80,1")
    sp = imnet.train_space(vox, names, s)
    torch.manual_seed(s.seed)
    fresh_enc = imnet.build_encoder(s.latent_dim, s.encoder_channels)
    fresh_dec = imnet.build_decoder(s.latent_dim, s.width, s.num_layers, s.skip, s.min_width)
    fresh = imnet.data_loss(fresh_enc, fresh_dec, vox, 32, s)
    start = sp.history["stage_start_loss"]
    assert len(start) == 2
    assert start[1] < 0.75 * fresh, (start, fresh)


@pytest.mark.slow
def test_auto_encoder_reconstructs_its_shapes_better_than_chance(data, space):
    vox, names = data
    s = space.settings
    trained = imnet.data_loss(space.encoder, space.decoder, vox, 64, s)
    # chance: the best constant prediction (the weighted mean occupancy)
    num = den = 0.0
    for sv in vox:
        _, inside, near = sv.points[64]
        w = np.where(near, 1.0, s.void_weight)
        num += (w * inside).sum()
        den += w.sum()
    mean = num / den
    chance = sum((np.where(sv.points[64][2], 1.0, s.void_weight)
                  * (sv.points[64][1] - mean) ** 2).sum() for sv in vox) / den
    assert trained < 0.5 * chance, (trained, chance)
    # and the decoded voxels overlap the shapes' (IoU at 32^3)
    ious = []
    for i, sv in enumerate(vox):
        occ = space.occupancy(space.code(i), imnet.centres(32)) > 0.5
        idx, inside, _ = sv.points[32]
        pred = occ[idx]
        ious.append((pred & inside).sum() / max(1, (pred | inside).sum()))
    assert np.mean(ious) > 0.6, ious


def test_gradient_penalty_of_a_linear_critic():
    critic = torch.nn.Linear(4, 1)
    with torch.no_grad():
        critic.weight.copy_(torch.tensor([[3.0, 0.0, 0.0, 0.0]]))
        critic.bias.zero_()
    real, fake = torch.rand(8, 4), torch.rand(8, 4)
    gp = imnet.gradient_penalty(critic, real, fake, torch.rand(8, 1))
    assert float(gp.detach()) == pytest.approx(4.0)  # (||w|| - 1)^2 everywhere
    gp.backward()
    # d/dw (|w| - 1)^2 = 2 (|w| - 1) w / |w| = (4, 0, 0, 0)
    assert critic.weight.grad[0, 0].item() == pytest.approx(4.0)


def test_gan_generation_is_reproducible_per_seed(space):
    imnet.train_gan(space, imnet.gan_preset("fast", iterations=30, width=32, batch=8))
    a, b = space.generate(6, seed=1), space.generate(6, seed=1)
    c = space.generate(6, seed=2)
    assert a.shape == (6, space.latent_dim) and np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert ((a > 0) & (a < 1)).all()
    h = space.gan_history
    assert h["iterations"] == 30 and np.isfinite(h["wasserstein"]).all()


def test_gaussian_baseline_matches_the_features_moments(space):
    codes = 0.3 + 0.4 * np.random.default_rng(0).random((50, 8))  # no clipping needed
    g = imnet.gaussian_features(codes, 20000, seed=0)
    assert g.shape == (20000, 8) and (g >= 0).all() and (g <= 1).all()
    assert np.allclose(g.mean(axis=0), codes.mean(axis=0), atol=0.005)
    assert np.allclose(np.cov(g, rowvar=False), np.cov(codes, rowvar=False), atol=0.002)
    assert np.array_equal(g, imnet.gaussian_features(codes, 20000, seed=0))


def test_cancel_stops_auto_encoder_and_gan_within_a_second(data, space):
    vox, names = data
    result, waited = _cancel_after_start(
        lambda p: imnet.train_space(vox, names, tiny(epochs=100000), p), "training")
    assert result == "cancelled" and waited < 1.0
    result, waited = _cancel_after_start(
        lambda p: imnet.train_gan(space, imnet.gan_preset("fast", iterations=10 ** 6,
                                                          width=64), p), "training")
    assert result == "cancelled" and waited < 1.0


# --------------------------------------------------------------------------------------------
# files


def test_space_file_round_trip_with_and_without_generator(space, tmp_path):
    plain = imnet.Space(space.encoder, space.decoder, space.codes, space.names,
                        space.settings, space.history)
    p = plain.save(tmp_path / "ae.safetensors")
    model, back = spaces.load(p)
    assert model.id == "imnet" and not back.can_generate
    q = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert np.allclose(back.occupancy(back.code(0), q), space.occupancy(space.code(0), q),
                       atol=1e-6)
    g = space.save(tmp_path / "gan.pt")
    _, back = spaces.load(g)
    assert back.can_generate and np.allclose(back.generate(3, 5), space.generate(3, 5),
                                             atol=1e-6)


def _rewrite(src, dst, meta_change=None, state_change=None):
    meta, state = modelfile.read(src)
    if meta_change:
        meta_change(meta)
    if state_change:
        state_change(state)
    modelfile.write(dst, meta, state)
    return dst


@pytest.mark.parametrize("what", ["huge", "unknown", "nan", "shape", "missing", "gan", "kind"])
def test_damaged_space_files_are_refused_by_name(space, tmp_path, what):
    src = space.save(tmp_path / "ok.safetensors")

    def settings(meta, **kv):
        values = json.loads(meta["settings"])
        values.update(kv)
        meta["settings"] = json.dumps(values)

    changes = {
        "huge": dict(meta_change=lambda m: settings(m, width=8192, num_layers=16,
                                                    min_width=8192)),
        "unknown": dict(meta_change=lambda m: settings(m, evil=1)),
        "nan": dict(state_change=lambda s: s["decoder.layers.0.weight"].__setitem__(
            (0, 0), np.nan)),
        "shape": dict(state_change=lambda s: s.__setitem__("codes", s["codes"][:, :3].copy())),
        "missing": dict(state_change=lambda s: s.pop("encoder.0.weight")),
        "gan": dict(meta_change=lambda m: m.__setitem__("gan_settings", json.dumps(
            {"width": -3}))),
        "kind": dict(meta_change=lambda m: m.__setitem__("kind", "os.system")),
    }[what]
    bad = _rewrite(src, tmp_path / f"{what}.safetensors", **changes)
    with pytest.raises(ModelFileError, match=bad.name):
        spaces.load(bad)


# --------------------------------------------------------------------------------------------
# fitting a cloud


def test_cloud_volume_of_a_sphere():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = 0.6 * n
    truth = np.linalg.norm(imnet.centres(64), axis=1) < 0.6
    for normals in (n, None):
        vol = imnet.cloud_volume(p, normals).reshape(-1)
        iou = (vol & truth).sum() / (vol | truth).sum()
        assert iou > 0.9, (normals is None, iou)


def test_fit_encodes_then_refines(coll, space):
    mesh = coll.mesh(coll.train[0])
    pts, nrm = sample_surface(mesh, 2000, seed=0)
    code0, info0 = imnet.fit(space, pts, nrm, iterations=0)
    assert np.allclose(code0, space.encode_volume(imnet.cloud_volume(pts, nrm)))
    code, info = imnet.fit(space, pts, nrm, iterations=60)
    assert info["residual"] < info0["residual"]
    assert ((code > 0) & (code < 1)).all() and info["nearest"] in space.names


def test_deepsdf_needs_an_iteration():
    model = spaces.get("deepsdf")
    with pytest.raises(SDFReconError, match="at least 1 iteration"):
        model.fit(None, np.zeros((3, 3)), iterations=0)


# --------------------------------------------------------------------------------------------
# the CLI, collection to generated meshes


@pytest.mark.slow
def test_cli_train_gan_generate_and_prior(coll, tmp_path, capsys):
    ae = tmp_path / "im.safetensors"
    assert cli.main(["space", "train", str(coll.root), "--model", "imnet", "--stages", "16",
                     "--epochs", "60", "--width", "64", "--num-layers", "3",
                     "--encoder-channels", "2", "--latent-dim", "8", "--shapes-per-batch", "1",
                     "--lr", "3e-3", "--out", str(ae), "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "imnet" and summary["shapes"] == len(coll.train)
    a, b = coll.train[0], coll.train[1]
    assert cli.main(["space", "interpolate", str(ae), "--from", a, "--to", b, "--steps", "3",
                     "--resolution", "32", "--out", str(tmp_path / "interp"), "--json",
                     "--quiet"]) == 0
    steps = json.loads(capsys.readouterr().out)["steps"]
    assert len(steps) == 3 and all(r["faces"] > 0 for r in steps)
    gan = tmp_path / "gan.safetensors"
    assert cli.main(["space", "train-gan", str(ae), "--iterations", "5", "--width", "16",
                     "--out", str(gan), "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["iterations"] == 5
    for seed_dir in ("a", "b"):
        assert cli.main(["space", "generate", str(gan), "--count", "2", "--seed", "4",
                         "--resolution", "32", "--out", str(tmp_path / seed_dir), "--json",
                         "--quiet"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["count"] == 2 and len(out["shapes"]) == 2 and out["empty"] == 0
    for i in range(2):
        a = core.read_mesh(tmp_path / "a" / f"shape_{i:03d}.ply")
        b = core.read_mesh(tmp_path / "b" / f"shape_{i:03d}.ply")
        assert np.array_equal(a.vertices, b.vertices)
    # an auto-encoder without a generator is told how to get one
    assert cli.main(["space", "generate", str(ae), "--out", str(tmp_path / "c")]) != 0
    assert "train-gan" in capsys.readouterr().err
    # prior reconstruction with an IM-NET space, normals optional
    pts, nrm = sample_surface(coll.mesh(coll.test[0]), 800, seed=1)
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, pts)
    assert cli.main(["reconstruct", str(cloud), "--method", "prior", "--space", str(gan),
                     "--iterations", "20", "--resolution", "48", "-o",
                     str(tmp_path / "prior.ply"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["prior"]["kind"] == "imnet"
    # IM-NET's residual is reported, never turned into a "far from the space" warning (no
    # threshold separates its shapes from others: see spaces/imnet.py)
    assert 0 <= result["prior"]["residual"] <= 1 and not result.get("warnings")
    assert core.read_mesh(tmp_path / "prior.ply").num_faces > 0


class _Recording(Progress):
    def __init__(self):
        super().__init__()
        self.seen = []

    def update(self, phase=None, fraction=0.0, detail=None, **losses):
        super().update(phase, fraction, detail, **losses)
        self.seen.append((phase, self.snapshot()[1].fraction))


def test_space_training_progress_spans_its_phases(coll):
    # (DeepSDF's train sets its phases the same way; its samples take a minute to make here)
    model = spaces.get("imnet")
    settings = tiny(stages="16", epochs=3)
    progress = _Recording()
    model.train(coll, settings, progress)
    training = [f for phase, f in progress.seen if phase == "training"]
    before = [f for phase, f in progress.seen if phase != "training"]
    # the voxel phase ends well before the bar is full, and training
    # moves it on to the end
    assert max(before) <= 0.31 and training[0] < 0.9 and training[-1] == pytest.approx(1.0)
    assert training == sorted(training)
