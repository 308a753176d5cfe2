"""Every metric on cases with known answers (core, no bpy)."""

import numpy as np
import pytest

from blender_sdf_recon import core
from blender_sdf_recon.core.eval import metrics as M
from blender_sdf_recon.core.meshing.mesh import MeshDistance, closest_points_on_triangles, icosphere


def test_concentric_spheres():
    m = M.evaluate(M.Sphere(radius=1.1), M.Sphere(radius=1.0), samples=20_000, tau=0.2,
                   emd_samples=1000)
    assert m["chamfer_l1"] == pytest.approx(0.1, abs=1e-9)
    assert m["chamfer_l2"] == pytest.approx(0.01, abs=1e-9)
    assert m["hausdorff"] == pytest.approx(0.1, abs=1e-9)
    assert m["normal_consistency"] == pytest.approx(1.0, abs=1e-9)
    assert m["fscore"] == 1.0 and m["precision"] == 1.0 and m["recall"] == 1.0
    # at least the gap; two independent random sample sets add their own mismatch (~spacing)
    assert 0.1 <= m["emd"] < 0.2
    diag = 2 * np.sqrt(3)
    assert m["chamfer_l1_rel"] == pytest.approx(0.1 / diag)
    assert m["chamfer_l2_rel"] == pytest.approx(0.01 / diag**2)
    assert m["tau_rel"] == pytest.approx(0.2 / diag)
    below = M.evaluate(M.Sphere(radius=1.1), M.Sphere(radius=1.0), samples=5000, tau=0.09,
                       emd_samples=0)
    assert below["fscore"] == 0.0 and below["emd"] is None and below["emd_rel"] is None


def test_a_mesh_against_itself():
    ball = icosphere(4)
    mesh = core.Mesh(ball.vertices * 2.0, ball.faces)
    m = M.evaluate(mesh, mesh, samples=20_000, emd_samples=500, input_points=mesh.vertices)
    assert m["chamfer_l1"] < 1e-9 and m["hausdorff"] < 1e-9
    assert m["normal_consistency"] == pytest.approx(1.0, abs=1e-9)
    assert m["fscore"] == 1.0
    assert m["emd_rel"] < 0.06  # two independent 500-point sample sets of one surface
    assert m["input_mean"] < 1e-9 and m["input_max"] < 1e-9


def test_a_shifted_copy():
    ball = icosphere(5)
    d = 0.05
    a = core.Mesh(ball.vertices, ball.faces)
    b = core.Mesh(ball.vertices + [d, 0, 0], ball.faces)
    m = M.evaluate(b, a, samples=50_000, emd_samples=0)
    # a unit sphere moved by d: the distance is d|cos(theta)| on average d/2, at most d
    assert m["chamfer_l1"] == pytest.approx(d / 2, rel=0.03)
    assert m["hausdorff"] == pytest.approx(d, rel=0.03)
    # Earth Mover's distance of a point set and its translation is the translation
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3))
    assert M.earth_movers_distance(pts, pts + [d, 0, 0]) == pytest.approx(d)


def test_normal_consistency_ignores_orientation_but_not_direction():
    ball = icosphere(4)
    a = core.Mesh(ball.vertices, ball.faces)
    flipped = core.Mesh(ball.vertices, ball.faces[:, ::-1])
    assert M.evaluate(flipped, a, samples=5000, emd_samples=0)["normal_consistency"] > 0.999


def test_mesh_distance_is_exact_against_brute_force():
    rng = np.random.default_rng(3)
    ball = icosphere(2)
    mesh = core.Mesh(ball.vertices * [1.0, 0.6, 0.3], ball.faces)
    q = rng.normal(size=(400, 3))
    d, closest, face = MeshDistance(mesh, k=2).query(q)
    tri = mesh.triangles()
    brute = np.empty(len(q))
    for i, p in enumerate(q):
        c = closest_points_on_triangles(np.repeat(p[None], len(tri), 0), tri[:, 0], tri[:, 1],
                                        tri[:, 2])
        brute[i] = np.linalg.norm(c - p, axis=1).min()
    np.testing.assert_allclose(d, brute, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(closest - q, axis=1), d, atol=1e-12)


def test_parse_reference_and_errors(tmp_path):
    assert isinstance(M.parse_reference("sphere"), M.Sphere)
    s = M.parse_reference("sphere:1,2,3,0.5")
    assert s.center == (1.0, 2.0, 3.0) and s.radius == 0.5
    with pytest.raises(core.SDFReconError, match="sphere:cx,cy,cz,r"):
        M.parse_reference("sphere:1,2")
    with pytest.raises(core.InputFileError, match="not found"):
        M.parse_reference(str(tmp_path / "none.ply"))


def test_error_colors_scale():
    c = M.error_colors(np.array([0.0, 0.5, 1.0, 5.0]), scale=1.0)
    np.testing.assert_allclose(c[0, :3], [0.1, 0.3, 0.9])
    np.testing.assert_allclose(c[1, :3], [0.95, 0.95, 0.95])
    np.testing.assert_allclose(c[2, :3], c[3, :3])
    assert (c[:, 3] == 1).all()


def test_bunny_ground_truth_scores_itself_perfectly(shared_data):
    gt = core.read_mesh(shared_data("bunny_gt.ply"))
    m = M.evaluate(gt, gt, samples=20_000, emd_samples=0)
    assert m["chamfer_l1_rel"] < 1e-9 and m["fscore"] == 1.0


@pytest.mark.slow
def test_a_few_large_triangles_get_their_own_search_and_the_distance_stays_exact():
    """One huge triangle used to widen every query's candidate ball to its radius (scoring
    Open3D's 5.8 M-face mesh did not finish in 30 minutes); it is searched apart now."""
    import numpy as np

    from blender_sdf_recon.core.meshing import mesh as M

    m = M.icosphere(4)
    n = len(m.vertices)
    big = M.Mesh(np.vstack([m.vertices, [[-3, -3, 2], [3, -3, 2], [0, 4, 2]]]),
                 np.vstack([m.faces, [[n, n + 1, n + 2]]]))
    dist = M.MeshDistance(big)
    assert dist._parts is not None
    q = np.random.default_rng(0).uniform(-2.5, 2.5, (400, 3))
    d, closest, face = dist.query(q)
    tri = big.triangles()
    pp = np.repeat(q, len(tri), axis=0)
    cp = M.closest_points_on_triangles(pp, *(np.tile(tri[:, i], (len(q), 1)) for i in range(3)))
    ref = np.linalg.norm(cp - pp, axis=1).reshape(len(q), -1)
    assert np.allclose(d, ref.min(axis=1), rtol=0, atol=1e-12)
    assert np.allclose(ref[np.arange(len(q)), face], d, rtol=0, atol=1e-12)
