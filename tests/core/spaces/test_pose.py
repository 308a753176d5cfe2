"""The Prior's pose (core/spaces/pose.py and DeepSDF's fit_pose): a cloud moved, turned about
its up axis and scaled comes back with that transform and the mesh of the aligned fit,
transformed."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import SDFReconError
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.methods.prior import fit_frame
from blender_sdf_recon.core.spaces import pose as P
from blender_sdf_recon.core.spaces.deepsdf import model as A


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread):
    pass


def box(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def shape(k):
    """A box with a ball on one corner: no turn about z maps it onto itself."""
    def f(p):
        ball = np.linalg.norm(p - [0.35 + 0.04 * k, 0.18, 0.12], axis=1) - (0.2 + 0.02 * k)
        return np.minimum(box(p, [0.45, 0.25, 0.2]), ball)
    return f


def normalised(f, seed=0):
    """``f`` in its own fit frame (box centre at 0, farthest point at the collection radius),
    and that frame."""
    pts, _ = shapes.sample(f, 4000, seed=seed, bound=1.0)
    c, s = fit_frame(pts)
    return (lambda u: f(c + s * u) / s), c, s


@pytest.fixture(scope="module")
def space():
    return tiny_space()


def tiny_space():
    """A DeepSDF space of three cornered boxes (seconds to train on one thread)."""
    fs = [normalised(shape(k))[0] for k in range(3)]
    samples = [A.samples_from_sdf(f, 6000, seed=i) for i, f in enumerate(fs)]
    s = A.deepsdf_preset("custom", latent_dim=8, hidden_dim=64, num_layers=4, skip_layer=2,
                         epochs=300, shapes_per_batch=3, samples_per_shape=1024,
                         code_reg_ramp=10, lr_decoder=5e-3, lr_codes=2e-2, threads=1)
    return A.train_space(samples, ["a", "b", "c"], s)


def moved(points, normals, yaw, scale, shift, up=np.eye(3)):
    """Local coordinates of a cloud given in the space's frame: the inverse of the pose."""
    r = P.yaw_rotation(yaw) @ up
    return (points @ r) * scale + shift, normals @ r


def test_up_rotations_and_the_pose_s_inverse():
    for name, v in P.UP_AXES.items():
        assert np.allclose(P.up_rotation(name) @ v, [0, 0, 1]), name
    r = P.up_rotation([1.0, 2.0, 2.0])
    assert np.allclose(r @ np.array([1, 2, 2]) / 3, [0, 0, 1]) and np.allclose(r @ r.T, np.eye(3))
    with pytest.raises(SDFReconError):
        P.up_rotation([0.0, 0.0, 0.0])
    pose = P.Pose(np.array([1.0, -2, 3]), 2.5, yaw=1.1, scale=0.7, shift=np.array([0.1, 0, -.2]),
                  up=P.up_rotation("+Y"))
    x = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(pose.to_local(pose.to_space(x)), x)
    m = np.array(pose.report()["input_to_space"])
    assert np.allclose(x @ m[:3, :3].T + m[:3, 3], pose.to_space(x))
    assert len(P.starts(8)) == 8 * len(P.START_SCALES)


def test_a_moved_turned_scaled_cloud_gives_back_its_pose(space):
    f = normalised(shape(1))[0]
    u, n = shapes.sample(f, 1500, seed=7, bound=1.0)
    yaw, scale, shift = math.radians(130.0), 1.7, np.array([30.0, -20.0, 5.0])
    x, nx = moved(u, n, yaw, scale, shift)
    c, s = fit_frame(x)
    code, pose, info = A.fit_pose(space, x, nx, P.Pose(c, s), iterations=300, seed=0)
    back = pose.to_space(x)
    assert np.abs(back - u).max() < 0.1 and np.abs(back - u).mean() < 0.03, info["starts"]
    assert abs(((pose.yaw - yaw) + math.pi) % (2 * math.pi) - math.pi) < math.radians(5)
    assert pose.factor == pytest.approx(1.0 / scale, rel=0.05)
    assert info["residual"] < 0.01 and len(info["starts"]) == 24
    # the best few starts of the search (by residual and code prior) were refined, and the
    # fit is the one of them that scored lowest after
    refined = [r["start"] for r in info["refined"]]
    assert len(set(refined)) == A.POSE_REFINE and info["chosen"] in refined
    assert info["chosen"] == min(info["refined"], key=lambda r: r["score"])["start"]


def test_points_outside_the_space_s_sphere_count_as_that_far_from_every_shape(space):
    """Every shape of a collection lies in the sphere of radius UNIT_RADIUS; outside it the
    decoder was never trained (its targets are clamped at 0.1), so a start that puts the cloud
    there is judged by its distance from the sphere at least: a partial cloud blown up past its
    shape's size cannot fit the field's outskirts."""
    from blender_sdf_recon.core.data.families import UNIT_RADIUS

    f = normalised(shape(1))[0]
    u, n = shapes.sample(f, 600, seed=2, bound=1.0)
    base = P.Pose(np.array([-4.0, 0.0, 0.0]), 1.0)  # the cloud 4 units out along +x
    _, pose, info = A.fit_pose(space, u, n, base, iterations=1, yaws=1, scales=(1.0,),
                               search_iterations=1, refine=1, seed=0)
    outside = np.maximum(np.linalg.norm(base.to_space(u), axis=1) - UNIT_RADIUS, 0.0).mean()
    assert outside > 2.5
    assert info["starts"][0]["residual"] >= 0.98 * outside, (info["starts"], outside)


@pytest.mark.slow  # two whole reconstructions: the full tier
def test_prior_in_pose_matches_the_aligned_fit_moved_back(space, tmp_path):
    path = space.save(tmp_path / "space.safetensors")
    f = normalised(shape(2))[0]
    u, n = shapes.sample(f, 1500, seed=3, bound=1.0)
    keep = u @ np.array([0.6, 0.0, 0.8]) < 0.1  # a part cut away
    u, n = u[keep], n[keep]
    yaw, scale = math.radians(250.0), 0.45
    shift = np.array([4.0e5, 6.1e6, 120.0])  # UTM-sized: the local origin keeps the digits
    x, nx = moved(u, n, yaw, scale, shift)

    def run(points, normals, frame):
        st = core.ReconstructionSettings(method="prior", resolution=64)
        st.prior.space, st.prior.frame, st.prior.iterations = str(path), frame, 300
        return core.reconstruct(points, normals, st)

    aligned = run(u, n, "space")
    posed = run(x, nx, "pose")
    report = posed.stats["prior"]["pose"]
    assert posed.stats["prior"]["frame"] == "pose" and report["up"] == "+Z"
    m = np.array(report["input_to_space"])
    assert np.abs(x @ m[:3, :3].T + m[:3, 3] - u).mean() < 0.05
    # the completed mesh sits on the input: the aligned result moved by the same transform
    expect = aligned.mesh.copy() if hasattr(aligned.mesh, "copy") else aligned.mesh
    expect = core.Mesh(moved(expect.vertices, expect.vertices, yaw, scale, shift)[0],
                       expect.faces)
    got = metrics.evaluate(posed.mesh, expect, samples=5000, emd_samples=0, seed=0)
    diag = float(np.linalg.norm(np.ptp(expect.vertices, axis=0)))
    assert got["chamfer_l1"] < 0.02 * diag, got
    assert np.abs(posed.mesh.vertices.mean(axis=0) - expect.vertices.mean(axis=0)).max() \
        < 0.05 * diag


def test_a_model_without_a_joint_fit_is_searched_over_the_starts():
    """ONet, SAP and IM-NET spaces fit (or encode) the cloud at every start's pose and keep
    the start with the lowest residual: here a 'space' that is one exact shape."""
    from types import SimpleNamespace

    f = normalised(shape(0))[0]
    calls = []

    def fit(space, u, n, iterations=0, progress=None, seed=0):
        calls.append(iterations)
        return "code", {"residual": float(np.abs(f(u)).mean())}

    model = SimpleNamespace(fit_pose=None, fit=fit, search_iterations=5)
    u, n = shapes.sample(f, 800, seed=1, bound=1.0)
    # a start's pose exactly: the search's grid holds yaw 90 degrees and scale 0.8
    x, _ = moved(u / 0.8, n, math.radians(90.0), 1.0, np.zeros(3))
    base = P.Pose(np.zeros(3), 1.0)  # the true map is then u = 0.8 R(90) x
    code, pose, info = P.search(model, None, x, n, base, iterations=20, yaws=4)
    assert math.degrees(pose.yaw) == pytest.approx(90.0) and pose.scale == pytest.approx(0.8)
    assert len(info["starts"]) == 12 and info["chosen"] == int(np.argmin(
        [t["residual"] for t in info["starts"]]))
    assert calls == [5] * 12 + [20]  # a short fit per start, then the whole fit at the best
    assert np.allclose(pose.to_space(x), u, atol=1e-9)
