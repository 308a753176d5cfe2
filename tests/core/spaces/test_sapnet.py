"""Shape As Points, learned (core/spaces/sap/model.py, the 'sap' space model): the target grids
against the numpy solver and their normalisation, training on a few shapes against an untrained
network and simple baselines, outward normals, the target cache, safe model files, cancel,
fitting and meshing."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_autodecoder import _cancel_after_start  # noqa: E402

from blender_sdf_recon.core import spaces
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.errors import ModelFileError, SDFReconError  # noqa: E402
from blender_sdf_recon.core.eval import setmetrics
from blender_sdf_recon.core.fields import poisson
from blender_sdf_recon.core.io import modelfile
from blender_sdf_recon.core.meshing.mesh import sample_surface  # noqa: E402
from blender_sdf_recon.core.spaces import sap as sap_model  # noqa: E402
from blender_sdf_recon.core.spaces.sap import model as sapnet


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread):
    """Every test here runs torch on one thread (see conftest)."""


def tiny(**kw):
    values = dict(grid=32, target_points=5000, encoder_grid=8, width=16, pointnet_blocks=2,
                  unet_levels=2, unet_channels=8, decoder_blocks=2, input_points=1000,
                  batch_shapes=2, lr=3e-3, epochs=20, sigma=1.0)
    values.update(kw)
    return sapnet.sapnet_preset("fast", **values)


@pytest.fixture(scope="module")
def coll(tmp_path_factory):
    root = tmp_path_factory.mktemp("sapnet") / "coll"
    return collection.generate("sofa", 5, 3, root, test_fraction=0.2, resolution=48)


@pytest.fixture(scope="module")
def space(coll):
    torch.set_num_threads(1)
    return sapnet.train_space(coll, coll.train, tiny())


@pytest.fixture(scope="module")
def untrained(coll):
    s = tiny()
    torch.manual_seed(s.seed)
    return sapnet.Space(sapnet.build_network(s), coll.train, s)


def noisy_clouds(coll, names, count=1000, noise=0.005, seed=77):
    """Clouds the training never drew (other seeds), with the true normals of their points."""
    return [collection.input_cloud(coll.mesh(n), count, noise, seed + i)
            for i, n in enumerate(names)]


# --------------------------------------------------------------------------------------------
# settings and the network


def test_presets_and_settings_checks():
    fast, ref = sapnet.sapnet_preset("fast"), sapnet.sapnet_preset("reference")
    assert (fast.noise, fast.input_points) == (0.005, 3000)
    assert (ref.grid, ref.sigma, ref.lr, ref.batch_shapes, ref.offsets) == (128, 2.0, 5e-4, 32, 7)
    assert sapnet.sapnet_preset("custom", noise=0.025).noise == 0.025
    for s in (fast, ref, tiny(offsets=3)):
        net = sapnet.build_network(s)
        assert sum(p.numel() for p in net.parameters()) == sapnet.parameters(s)
    with pytest.raises(SDFReconError, match="multiple of 4"):
        sapnet.sapnet_preset("fast", encoder_grid=18, unet_levels=3)
    with pytest.raises(SDFReconError, match="noise"):
        sapnet.sapnet_preset("fast", noise=-0.1)
    with pytest.raises(SDFReconError, match="unknown SAP setting"):
        sapnet.sapnet_preset("fast", voxels=3)


def test_the_network_predicts_bounded_offsets_for_every_point():
    s = tiny(offsets=3, max_offset=0.05)
    torch.manual_seed(0)
    net = sapnet.build_network(s)
    p = torch.from_numpy(np.random.default_rng(0).uniform(-0.9, 0.9, (2, 500, 3))
                         .astype(np.float32))
    moved, normals = net(p)
    assert moved.shape == normals.shape == (2, 1500, 3)
    move = moved.reshape(2, 500, 3, 3) - p[:, :, None]
    longest = float(move.detach().abs().max())
    assert 0 < longest <= 0.05 + 1e-6


# --------------------------------------------------------------------------------------------
# target grids


def numpy_normalised(points, vectors, grid, shape, sigma):
    v = poisson.splat(points, vectors, grid, shape)
    chi = poisson.solve_numpy(v, grid.spacing, sigma)[: grid.shape[0], : grid.shape[1],
                                                      : grid.shape[2]].astype(np.float64)
    at_points = poisson.sample_trilinear(chi, grid, points).mean()
    border = np.concatenate([chi[[0, -1]].ravel(), chi[:, [0, -1]].ravel(),
                             chi[:, :, [0, -1]].ravel()]).mean()
    return (chi - at_points) * 0.5 / abs(border - at_points)


def test_the_target_is_the_numpy_solve_of_the_dense_samples_normalised(coll):
    s = tiny()
    name = coll.train[0]
    mesh = coll.mesh(name)
    grid, shape = sapnet.poisson_grid(s.grid)
    points, vectors = sapnet.target_samples(mesh, s.target_points, name)
    # each sample stands for its share of the area: the unnormalised indicator steps by 1
    assert np.allclose(np.linalg.norm(vectors, axis=1).sum(), mesh.face_areas().sum())
    want = numpy_normalised(points, vectors, grid, shape, s.sigma)
    got = sapnet.target_grid(mesh, s, name).astype(np.float64)
    assert got.shape == grid.shape
    assert np.abs(got - want).max() < 2e-3  # float16 storage
    assert abs(poisson.sample_trilinear(got, grid, points).mean()) < 2e-3
    # negative inside, about +0.5 outside, by the exact signed distance of the lattice points
    lattice = np.stack(np.meshgrid(*(grid.axis(a) for a in range(3)), indexing="ij"), axis=-1)
    sdf = collection.SignedDistance(mesh, coll.record(name)["sign"]).query(
        lattice.reshape(-1, 3))[0].reshape(grid.shape)
    deep, far = sdf < -2 * grid.spacing, sdf > 4 * grid.spacing
    assert (got[deep] < 0).mean() > 0.99 and (got[far] > 0).mean() > 0.99
    assert abs(np.median(got[far]) - 0.5) < 0.1


def test_the_normalised_grid_ignores_point_count_and_normal_length_but_not_orientation(coll):
    s = tiny()
    name = coll.train[0]
    mesh = coll.mesh(name)
    grid, shape = sapnet.poisson_grid(s.grid)

    def grid_of(count, factor):
        p, v = sample_surface(mesh, count, seed=count)
        g = sapnet.indicator_grid(torch.from_numpy(p), torch.from_numpy(v * factor), grid,
                                  shape, s.sigma)
        return g.numpy()

    base = grid_of(20000, 1.0)
    assert np.abs(grid_of(5000, 37.0) - base).mean() < 0.01
    assert np.abs(grid_of(20000, -1.0) + base).max() < 1e-9


def test_target_cache_is_reused_keyed_and_repaired(coll):
    s = tiny()
    name = coll.train[1]
    a = sapnet.target_grids(coll, [name], s)[name]
    cache = coll.root / sapnet.TARGET_DIR / f"{name}.npz"
    assert cache.is_file() and a.dtype == np.float16
    stamp = cache.stat().st_mtime_ns
    assert np.array_equal(sapnet.target_grids(coll, [name], s)[name], a)
    assert cache.stat().st_mtime_ns == stamp
    cache.write_bytes(b"damaged")
    assert np.array_equal(sapnet.target_grids(coll, [name], s)[name], a)
    smoother = sapnet.target_grids(coll, [name], tiny(sigma=4.0))[name]
    assert smoother.shape == a.shape and not np.array_equal(smoother, a)
    with np.load(cache) as data:
        assert json.loads(str(data["key"]))["sigma"] == 4.0


# --------------------------------------------------------------------------------------------
# training


def losses_of(space, clouds, targets):
    return np.array(sapnet.evaluate_loss(space, [c[0] for c in clouds], targets))


def baseline_losses(clouds, targets, s):
    """Two predictions without a network: the points as they are with normals pointing away
    from the cloud's centre, and the zero grid (the surface everywhere)."""
    grid, shape = sapnet.poisson_grid(s.grid)
    centroid, zero = [], []
    for (p, _), t in zip(clouds, targets, strict=True):
        d = p - p.mean(axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        g = sapnet.indicator_grid(torch.from_numpy(p), torch.from_numpy(d), grid, shape, s.sigma)
        t = torch.from_numpy(t.astype(np.float32))
        centroid.append(float(sapnet.grid_loss(g.float(), t, s.tanh)))
        zero.append(float(sapnet.grid_loss(torch.zeros_like(t), t, s.tanh)))
    return np.array(centroid), np.array(zero)


def test_training_beats_an_untrained_network_and_the_baselines(coll, space, untrained):
    h = space.history
    assert len(h["epoch_loss"]) == 20 and h["seconds"] > 0
    assert h["epoch_loss"][-1] < 0.05 * h["start_loss"]
    targets = [sapnet.target_grids(coll, [n], space.settings)[n] for n in coll.train]
    clouds = noisy_clouds(coll, coll.train)
    trained = losses_of(space, clouds, targets)
    centroid, zero = baseline_losses(clouds, targets, space.settings)
    assert (trained < 0.1 * losses_of(untrained, clouds, targets)).all()
    assert (trained < 0.6 * centroid).all(), (trained, centroid)
    assert (trained < 0.1 * zero).all()


def test_predicted_normals_point_outwards(coll, space, untrained):
    def outward(sp, points, normals):
        return float((np.sum(sp.predict(points)[:, 3:] * normals, axis=1) > 0).mean())

    # a test sofa (never trained on), against the exact normals of the faces its points lie on
    points, normals = noisy_clouds(coll, coll.test)[0]
    assert outward(space, points, normals) > 0.8
    assert abs(outward(untrained, points, normals) - 0.5) < 0.1
    # a noisy ellipsoid, far from the sofas: the radial direction is outward
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = 0.6 * d * np.array([1.0, 0.8, 0.6]) + rng.normal(scale=0.01, size=d.shape)
    assert outward(space, p, d) > 0.8


def test_cancel_stops_training_within_a_second(coll):
    s = tiny(epochs=100000)
    targets = sapnet.target_grids(coll, coll.train, s)
    result, waited = _cancel_after_start(
        lambda p: sapnet.train_space(coll, coll.train, s, progress=p, targets=targets),
        "training")
    assert result == "cancelled" and waited < 1.0


# --------------------------------------------------------------------------------------------
# model files


def test_space_file_round_trip(space, tmp_path):
    p = np.random.default_rng(1).uniform(-0.8, 0.8, (700, 3))
    want = space.predict(p)
    assert spaces.get("sap") is sap_model.MODEL
    for suffix in (".safetensors", ".pt"):
        path = space.save(tmp_path / f"space{suffix}")
        model, back = spaces.load(path)
        assert model.id == "sap" and back.names == space.names
        assert back.settings == space.settings
        assert back.history["epoch_loss"] == pytest.approx(space.history["epoch_loss"])
        assert np.allclose(back.predict(p), want, atol=1e-6)


def _rewrite(src, dst, meta_change=None, state_change=None):
    meta, state = modelfile.read(src)
    if meta_change:
        meta_change(meta)
    if state_change:
        state_change(state)
    modelfile.write(dst, meta, state)
    return dst


def _settings(meta, **kv):
    values = json.loads(meta["settings"])
    values.update(kv)
    meta["settings"] = json.dumps(values)


DAMAGE = {
    "kind": dict(meta_change=lambda m: m.__setitem__("kind", "imnet")),
    "range": dict(meta_change=lambda m: _settings(m, grid=-3)),
    "type": dict(meta_change=lambda m: _settings(m, noise="loud")),
    "unknown": dict(meta_change=lambda m: _settings(m, evil=1)),
    "huge": dict(meta_change=lambda m: _settings(m, unet_levels=5, unet_channels=128,
                                                 encoder_grid=32)),
    "names": dict(meta_change=lambda m: m.__setitem__("names", [])),
    "shape": dict(state_change=lambda s: s.__setitem__("fc_pos.weight",
                                                       s["fc_pos.weight"][:, :2].copy())),
    "missing": dict(state_change=lambda s: s.pop("fc_c.bias")),
    "nan": dict(state_change=lambda s: s["fc_c.weight"].__setitem__((0, 0), np.nan)),
}


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
@pytest.mark.parametrize("what", sorted(DAMAGE))
def test_damaged_space_files_are_refused_by_name(space, tmp_path, what, suffix):
    src = space.save(tmp_path / f"ok{suffix}")
    bad = _rewrite(src, tmp_path / f"{what}{suffix}", **DAMAGE[what])
    with pytest.raises(ModelFileError, match=bad.name):
        sapnet.Space.load(bad)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_truncated_space_files_are_refused(space, tmp_path, suffix):
    data = space.save(tmp_path / f"ok{suffix}").read_bytes()
    for keep in (7, 100, len(data) // 2, len(data) - 3):
        bad = tmp_path / f"cut{keep}{suffix}"
        bad.write_bytes(data[:keep])
        with pytest.raises(ModelFileError, match=bad.name):
            sapnet.Space.load(bad)


# --------------------------------------------------------------------------------------------
# fitting and meshing


def test_fit_is_one_deterministic_pass_and_meshes_the_shape(coll, space):
    name = coll.test[0]
    mesh = coll.mesh(name)
    points, normals = collection.input_cloud(mesh, 1500, 0.005, seed=9)  # > input_points
    code, info = sap_model.fit(space, points, None, iterations=500, seed=4)
    again, _ = sap_model.fit(space, points, np.zeros_like(points), iterations=3, seed=4)
    assert np.array_equal(code, again)
    assert code.dtype == np.float32 and code.shape == (space.settings.input_points, 6)
    assert info["iterations"] == 0 and info["points"] == 1500 and "ignored" in info["note"]
    at_points = np.abs(space.field(code)(points)[0])
    assert info["residual"] == pytest.approx(at_points.mean(), rel=1e-6)
    assert info["residual"] < 0.1
    assert info["residual_median"] == pytest.approx(np.median(at_points), rel=1e-6)
    other, _ = sap_model.fit(space, points, seed=5)
    assert not np.array_equal(other, code)  # another subsample

    truth, _ = sample_surface(mesh, 20000, seed=1)

    def chamfer(c):
        out = spaces.mesh_of(sap_model.MODEL, space, c, 128)
        assert out.num_faces > 1000
        return setmetrics.chamfer_distance(sample_surface(out, 20000, seed=2)[0], truth).l1

    # the same solve of the input points with their exact normals bounds what the space can do
    best = chamfer(np.hstack([points, normals]).astype(np.float32))
    got = chamfer(code)
    assert got < 0.07 and got < 3.5 * best, (got, best)
    with pytest.raises(SDFReconError, match=r"\(n, 6\)"):
        space.field(code[:, :3])
    with pytest.raises(SDFReconError, match="finite points"):
        sap_model.fit(space, np.full((10, 3), np.nan))


def test_prior_and_interpolation_through_the_cli(space, coll, tmp_path, capsys):
    """A SAP space reconstructs a cloud of positions with --method prior (no normals needed),
    and refuses interpolation, which needs a latent code per shape, with a clear error."""
    from blender_sdf_recon import cli

    path = space.save(tmp_path / "sap.safetensors")
    pts, _ = collection.input_cloud(coll.mesh(coll.train[0]), 1500, 0.005, seed=3)
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, pts)
    out = tmp_path / "out.ply"
    assert cli.main(["reconstruct", str(cloud), "--method", "prior", "--space", str(path),
                     "--resolution", "48", "--out", str(out), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["faces"] > 100 and report["prior"]["kind"] == "sap"
    assert cli.main(["space", "interpolate", str(path), "--from", coll.train[0], "--to",
                     coll.train[1], "--out", str(tmp_path / "morph"), "--quiet"]) != 0
    assert "no latent code per shape" in capsys.readouterr().err
