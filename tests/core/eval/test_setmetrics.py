"""Set metrics (COV, MMD, 1-NNA under Chamfer-L1/L2) on hand-made sets with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from blender_sdf_recon.core.errors import Cancelled, SDFReconError
from blender_sdf_recon.core.eval import setmetrics as sm
from blender_sdf_recon.core.io.pointio import read_mesh, write_mesh
from blender_sdf_recon.core.meshing.mesh import Mesh, icosphere
from blender_sdf_recon.core.progress import Progress


def on_x(*xs) -> np.ndarray:
    """A cloud of points on the x axis."""
    return np.array([[x, 0.0, 0.0] for x in xs])


def distinct_clouds(count: int, points: int = 40, seed: int = 0) -> list[np.ndarray]:
    """Ellipsoid-like clouds of different sizes, so that no two are at equal distances."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        p = rng.normal(size=(points, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        out.append(p * rng.uniform(0.5, 2.0, size=3))
    return out


def brute_chamfer(a, b):
    d = cdist(a, b)
    ab, ba = d.min(axis=1), d.min(axis=0)
    return 0.5 * (ab.mean() + ba.mean()), 0.5 * ((ab**2).mean() + (ba**2).mean())


def ellipsoid(axes) -> Mesh:
    return icosphere(2).transformed(np.diag([*axes, 1.0]))


# --------------------------------------------------------------------------------------------
# Chamfer


def test_chamfer_of_two_single_points_is_their_distance():
    l1, l2 = sm.chamfer_distance(on_x(0.0), np.array([[3.0, 4.0, 0.0]]))
    assert l1 == pytest.approx(5.0)  # both directions 5, averaged
    assert l2 == pytest.approx(25.0)


def test_chamfer_by_hand():
    # A = {0}, B = {1, 3}, C = {0, 4} on the x axis
    a, b, c = on_x(0), on_x(1, 3), on_x(0, 4)
    # A->B: 1; B->A: (1 + 3)/2 = 2          L1 = 1.5;  L2: (1 + (1 + 9)/2) / 2 = 3
    assert sm.chamfer_distance(a, b) == pytest.approx((1.5, 3.0))
    # A->C: 0; C->A: (0 + 4)/2 = 2          L1 = 1;    L2: (0 + (0 + 16)/2) / 2 = 4
    assert sm.chamfer_distance(a, c) == pytest.approx((1.0, 4.0))
    # B->C: (1 + 1)/2; C->B: (1 + 1)/2      L1 = 1;    L2 = 1
    assert sm.chamfer_distance(b, c) == pytest.approx((1.0, 1.0))


def test_chamfer_matrix_matches_brute_force_with_unequal_counts():
    rng = np.random.default_rng(3)
    rows = [rng.normal(size=(n, 3)) for n in (5, 17, 30)]
    cols = [rng.normal(size=(n, 3)) + 0.3 for n in (1, 9, 22, 40)]
    m = sm.chamfer_matrix(rows, cols)
    assert m.l1.shape == m.l2.shape == (3, 4)
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            want = brute_chamfer(r, c)
            assert m.l1[i, j] == pytest.approx(want[0], rel=1e-12)
            assert m.l2[i, j] == pytest.approx(want[1], rel=1e-12)


def test_self_matrix_is_symmetric_with_zero_diagonal():
    clouds = distinct_clouds(6)
    m = sm.chamfer_matrix(clouds)
    for d in (m.l1, m.l2):
        assert np.array_equal(d, d.T)
        assert np.all(np.diag(d) == 0.0)
        off = d[~np.eye(6, dtype=bool)]
        assert off.min() > 0
    # the same clouds given as rows and columns: the cross matrix agrees, diagonal exactly 0
    cross = sm.chamfer_matrix(clouds, clouds)
    assert np.all(np.diag(cross.l1) == 0.0) and np.all(np.diag(cross.l2) == 0.0)
    np.testing.assert_allclose(cross.l1, m.l1, rtol=1e-12)
    np.testing.assert_allclose(cross.l2, m.l2, rtol=1e-12)


def test_chamfer_is_translation_invariant_and_precise_far_from_origin():
    a, b = distinct_clouds(2)
    near = sm.chamfer_distance(a, b)
    offset = np.array([5.0e5, -3.0e5, 1.0e5])
    far = sm.chamfer_distance(a + offset, b + offset)
    assert far.l1 == pytest.approx(near.l1, rel=1e-9)
    assert far.l2 == pytest.approx(near.l2, rel=1e-9)


def test_chamfer_matrix_reports_progress_and_can_be_cancelled():
    clouds = distinct_clouds(8, points=10)
    seen = []
    progress = Progress(echo=None)
    original = progress.update

    def record(phase=None, fraction=0.0, detail=None, **kw):
        seen.append((phase, fraction))
        original(phase, fraction, detail, **kw)

    progress.update = record
    sm.chamfer_matrix(clouds, progress=progress)
    assert seen and seen[-1] == ("chamfer distances", 1.0)

    class CancelSoon(Progress):
        calls = 0

        def update(self, *args, **kwargs):
            self.calls += 1
            if self.calls == 2:
                self.cancel()
            super().update(*args, **kwargs)

    soon = CancelSoon()
    with pytest.raises(Cancelled):
        sm.chamfer_matrix(clouds, progress=soon)
    # stopped promptly: the cancel was seen at the next pair, long before the 28 pairs ended
    assert soon.calls == 2


@pytest.mark.parametrize("bad, words", [
    (np.zeros((0, 3)), "shape (0, 3)"),
    (np.zeros((4, 2)), "shape (4, 2)"),
    (np.array([[0.0, np.nan, 0.0]]), "NaN"),
    ([["a", "b", "c"]], "not an array of numbers"),
])
def test_bad_clouds_are_refused_with_a_reason(bad, words):
    with pytest.raises(SDFReconError, match="row cloud 1") as info:
        sm.chamfer_matrix([on_x(0), bad])
    assert words in str(info.value)


# --------------------------------------------------------------------------------------------
# COV, MMD, 1-NNA on matrices


def test_rows_are_generated_and_columns_reference():
    d = np.array([[1.0, 5.0],
                  [2.0, 3.0],
                  [7.0, 9.0]])  # 3 generated x 2 reference
    assert sm.coverage(d) == 0.5  # every generated shape's nearest is reference 0
    assert sm.mmd(d) == pytest.approx((1.0 + 3.0) / 2)  # column minima
    # read the other way round, the numbers change: the direction matters
    assert sm.coverage(d.T) == pytest.approx(2 / 3)
    assert sm.mmd(d.T) == pytest.approx((1.0 + 2.0 + 7.0) / 3)


def test_coverage_counts_every_tied_nearest_reference():
    d = np.array([[0.0, 0.0, 4.0],
                  [1.0, 2.0, 3.0]])
    # row 0 ties references 0 and 1: both covered (argmin would cover only reference 0)
    assert sm.coverage(d) == pytest.approx(2 / 3)
    # so reordering the reference set does not change COV
    assert sm.coverage(d[:, ::-1]) == pytest.approx(2 / 3)


def test_one_nna_tie_counts_half():
    d_gg = np.array([[0.0, 1.0], [1.0, 0.0]])
    d_rr = np.array([[0.0, 9.0], [9.0, 0.0]])
    d_gr = np.array([[1.0, 5.0],    # g0: own 1 == other 1 -> 0.5
                     [0.5, 5.0]])   # g1: own 1 > other 0.5 -> wrong
    # r0: own 9 > other 0.5 -> wrong; r1: own 9 > other 5 -> wrong
    assert sm.one_nna(d_gg, d_rr, d_gr) == pytest.approx(0.5 / 4)


def test_one_nna_ignores_diagonals():
    d_gg = np.array([[99.0, 1.0], [1.0, 99.0]])  # nonsense on the diagonal: never used
    d_rr = np.array([[-5.0, 1.0], [1.0, -5.0]])
    d_gr = np.full((2, 2), 10.0)
    assert sm.one_nna(d_gg, d_rr, d_gr) == 1.0


@pytest.mark.parametrize("call, words", [
    (lambda: sm.coverage(np.zeros((0, 3))), "non-empty"),
    (lambda: sm.mmd(np.array([1.0, 2.0])), "2-D"),
    (lambda: sm.mmd(np.array([[1.0, np.nan]])), "NaN"),
    (lambda: sm.one_nna(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros((2, 2))), "square"),
    (lambda: sm.one_nna(np.zeros((2, 2)), np.zeros((3, 3)), np.zeros((3, 2))), "(2, 3)"),
])
def test_bad_matrices_are_refused(call, words):
    with pytest.raises(SDFReconError) as info:
        call()
    assert words in str(info.value)


# --------------------------------------------------------------------------------------------
# evaluate_sets: sets with known answers


def test_small_case_by_hand():
    a, b, c = on_x(0), on_x(1, 3), on_x(0, 4)
    r = sm.evaluate_sets([a], [b, c])
    # D_gr: L1 [1.5, 1], L2 [3, 4]; D_rr: L1 = L2 = 1 between B and C (test_chamfer_by_hand)
    assert r["cov_l1"] == 0.5 and r["cov_l2"] == 0.5   # L1 matches A to C, L2 to B
    assert r["mmd_l1"] == pytest.approx((1.5 + 1.0) / 2)
    assert r["mmd_l2"] == pytest.approx((3.0 + 4.0) / 2)
    # L1: A has no generated neighbour -> wrong; B: own 1 < 1.5 -> right; C: own 1 == 1 -> 0.5
    assert r["one_nna_l1"] == pytest.approx(1.5 / 3)
    # L2: A wrong; B: 1 < 3 right; C: 1 < 4 right
    assert r["one_nna_l2"] == pytest.approx(2 / 3)
    assert (r["generated"], r["reference"], r["points_min"], r["points_max"]) == (1, 2, 1, 2)


def test_exact_copies_of_distinct_shapes():
    ref = distinct_clouds(5)
    gen = [c.copy() for c in ref]
    r = sm.evaluate_sets(gen, ref)
    for key in ("l1", "l2"):
        assert r[f"cov_{key}"] == 1.0
        assert r[f"mmd_{key}"] == 0.0
        # every shape's nearest other shape is its copy in the other set (distance exactly 0,
        # all shapes of its own set are farther): all are misclassified. 1-NNA well below 0.5
        # is how the test flags memorised copies.
        assert r[f"one_nna_{key}"] == 0.0


def test_every_cloud_identical_gives_half_by_the_tie_rule():
    cloud = distinct_clouds(1)[0]
    r = sm.evaluate_sets([cloud.copy() for _ in range(3)], [cloud.copy() for _ in range(4)])
    for key in ("l1", "l2"):
        # all distances are exactly 0: every reference ties as nearest (all covered), and every
        # shape's nearest own-set and other-set neighbours tie, so each counts 0.5
        assert r[f"cov_{key}"] == 1.0
        assert r[f"mmd_{key}"] == 0.0
        assert r[f"one_nna_{key}"] == 0.5


def test_copies_of_one_reference_shape_cover_one_reference():
    ref = distinct_clouds(4)
    gen = [ref[2].copy() for _ in range(5)]
    r = sm.evaluate_sets(gen, ref)
    to_ref2 = [sm.chamfer_distance(ref[2], c) for c in ref]
    for k, key in enumerate(("l1", "l2")):
        assert r[f"cov_{key}"] == 1 / 4
        assert r[f"mmd_{key}"] == pytest.approx(np.mean([d[k] for d in to_ref2]), rel=1e-12)


def test_well_separated_sets_are_told_apart():
    ref = distinct_clouds(6, seed=1)
    gen = [c + [100.0, 0.0, 0.0] for c in distinct_clouds(6, seed=2)]
    r = sm.evaluate_sets(gen, ref)
    assert r["one_nna_l1"] == 1.0 and r["one_nna_l2"] == 1.0
    assert r["mmd_l1"] > 95.0 and r["mmd_l2"] > 95.0**2


def test_same_distribution_is_near_half_and_better_than_a_shifted_one():
    def family(count, seed, lo, hi):
        rng = np.random.default_rng(seed)
        clouds = []
        for _ in range(count):
            p = rng.normal(size=(64, 3))
            clouds.append(p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(lo, hi))
        return clouds

    ref = family(16, 10, 1.0, 2.0)
    same = sm.evaluate_sets(family(16, 11, 1.0, 2.0), ref)
    shifted = sm.evaluate_sets(family(16, 12, 2.5, 3.5), ref)
    assert 0.3 <= same["one_nna_l1"] <= 0.7
    assert shifted["one_nna_l1"] > 0.9
    assert same["mmd_l1"] < shifted["mmd_l1"]
    assert same["cov_l1"] > shifted["cov_l1"]


def test_results_do_not_depend_on_the_order_of_either_set():
    base = distinct_clouds(5, seed=4)
    ref = base[:4] + [base[0].copy()]            # a duplicate reference: exact ties in COV
    gen = [base[0].copy(), base[1] * 1.01, base[3] * 0.9, base[2].copy(), base[2].copy()]
    r = sm.evaluate_sets(gen, ref)
    rng = np.random.default_rng(0)
    for _ in range(3):
        g = [gen[i] for i in rng.permutation(len(gen))]
        q = [ref[i] for i in rng.permutation(len(ref))]
        s = sm.evaluate_sets(g, q)
        for key in sm.SET_METRIC_KEYS:
            assert s[key] == pytest.approx(r[key], rel=1e-12), key


def test_meshes_are_sampled_reproducibly():
    gen = [ellipsoid((1.0, 1.0, 1.0)), ellipsoid((1.3, 1.0, 0.8))]
    ref = [ellipsoid((1.0, 1.1, 1.0)), ellipsoid((0.7, 1.0, 1.2)), ellipsoid((1.0, 1.0, 1.5))]
    r = sm.evaluate_sets(gen, ref, samples=300, seed=5)
    assert r == sm.evaluate_sets(gen, ref, samples=300, seed=5)
    other = sm.evaluate_sets(gen, ref, samples=300, seed=6)
    assert other["mmd_l1"] != r["mmd_l1"]
    assert other["mmd_l1"] == pytest.approx(r["mmd_l1"], rel=0.2)
    assert (r["generated"], r["reference"], r["samples"], r["seed"]) == (2, 3, 300, 5)
    assert r["points_min"] == r["points_max"] == 300
    # the same mesh in both sets gets independent samples: a non-zero distance, the sampling
    # noise, which shrinks as the samples get denser
    coarse = sm.evaluate_sets([gen[0]], [gen[0]], samples=300)["mmd_l1"]
    fine = sm.evaluate_sets([gen[0]], [gen[0]], samples=2000)["mmd_l1"]
    assert 0.0 < fine < 0.6 * coarse


def test_meshes_and_arrays_can_be_mixed():
    cloud = np.random.default_rng(0).normal(size=(50, 3))
    r = sm.evaluate_sets([ellipsoid((1, 1, 1)), cloud], [cloud], samples=80)
    assert (r["points_min"], r["points_max"]) == (50, 80)
    assert r["mmd_l1"] == 0.0  # the array is used exactly as given


@pytest.mark.parametrize("kwargs, words", [
    ({"generated": []}, "generated set is empty"),
    ({"reference": []}, "reference set is empty"),
    ({"samples": 0}, "samples is 0"),
    ({"samples": 2.5}, "samples is 2.5"),
    ({"seed": -1}, "seed is -1"),
    ({"reference": [Mesh(np.zeros((3, 3)), np.zeros((0, 3)))]}, "reference shape 0 has no faces"),
    ({"generated": [on_x(0), Mesh(np.zeros((3, 3)), [[0, 1, 2]])]},
     "generated shape 1 has zero area"),
    ({"generated": [np.zeros((3, 4))]}, "generated shape 0 has shape (3, 4)"),
])
def test_evaluate_sets_refuses_bad_input(kwargs, words):
    args = {"generated": [on_x(0)], "reference": [on_x(1)]} | kwargs
    with pytest.raises(SDFReconError) as info:
        sm.evaluate_sets(**args)
    assert words in str(info.value)


def test_evaluate_sets_progress_ends_complete():
    progress = Progress()
    sm.evaluate_sets(distinct_clouds(3, 10), distinct_clouds(3, 10, seed=1), progress=progress)
    _, state = progress.snapshot()
    assert state.phase == "chamfer distances" and state.fraction == pytest.approx(1.0)


def test_format_table_shows_both_chamfers():
    a, b, c = on_x(0), on_x(1, 3), on_x(0, 4)
    text = sm.format_table(sm.evaluate_sets([a], [b, c]))
    lines = text.splitlines()
    assert "1 generated vs 2 reference shapes, 1-2 points each, seed 0" in lines[0]
    l1 = next(line for line in lines if line.startswith("Chamfer-L1")).split()
    l2 = next(line for line in lines if line.startswith("Chamfer-L2")).split()
    assert l1[1:] == ["50.00%", "1.25", "50.00%"]
    assert l2[1:] == ["50.00%", "3.5", "66.67%"]


# --------------------------------------------------------------------------------------------
# evaluate_dirs


@pytest.fixture
def folders(tmp_path):
    gen_meshes = [ellipsoid((1.0, 1.0, 1.0)), ellipsoid((1.2, 0.9, 1.0))]
    ref_meshes = [ellipsoid((1.0, 1.1, 0.9)), ellipsoid((0.8, 1.0, 1.3)),
                  ellipsoid((1.5, 1.0, 1.0))]
    gen, ref = tmp_path / "gen", tmp_path / "ref"
    gen.mkdir()
    ref.mkdir()
    write_mesh(gen / "a.ply", gen_meshes[0])
    write_mesh(gen / "b.obj", gen_meshes[1])
    for name, mesh in zip(("r0.ply", "r1.obj", "r2.ply"), ref_meshes, strict=True):
        write_mesh(ref / name, mesh)
    (ref / "notes.txt").write_text("not a mesh")
    return gen, ref


def test_evaluate_dirs_equals_evaluate_sets(folders):
    gen, ref = folders
    r = sm.evaluate_dirs(gen, ref, samples=200, seed=3)
    assert r["generated_files"] == ["a.ply", "b.obj"]
    assert r["reference_files"] == ["r0.ply", "r1.obj", "r2.ply"]
    want = sm.evaluate_sets([read_mesh(gen / f) for f in r["generated_files"]],
                            [read_mesh(ref / f) for f in r["reference_files"]],
                            samples=200, seed=3)
    for key in [*sm.SET_METRIC_KEYS, "generated", "reference", "samples", "seed"]:
        assert r[key] == want[key], key


def test_collection_json_test_list_selects_shapes(folders):
    gen, ref = folders
    (ref / "collection.json").write_text(json.dumps(
        {"names": ["r0", "r1", "r2"], "test": ["r2", "r0.ply"]}))
    r = sm.evaluate_dirs(gen, ref, samples=100)
    assert r["reference_files"] == ["r2.ply", "r0.ply"] and r["reference"] == 2
    (ref / "collection.json").write_text(json.dumps({"names": ["r1"]}))
    assert sm.evaluate_dirs(gen, ref, samples=100)["reference_files"] == ["r1.obj"]
    (ref / "collection.json").write_text(json.dumps({"family": "ellipsoids"}))
    assert sm.evaluate_dirs(gen, ref, samples=100)["reference"] == 3  # no list: every mesh


@pytest.mark.parametrize("content, words", [
    ("{not json", "cannot be read as JSON"),
    ('["r0"]', "expected a JSON object"),
    ('{"test": "r0"}', "must be a list"),
    ('{"test": []}', "list is empty"),
    ('{"test": ["r0", "r0"]}', "lists 'r0' twice"),
    ('{"test": ["r9"]}', "lists 'r9', but there is no r9.ply or r9.obj"),
])
def test_bad_collection_json_is_explained(folders, content, words):
    gen, ref = folders
    (ref / "collection.json").write_text(content)
    with pytest.raises(SDFReconError) as info:
        sm.evaluate_dirs(gen, ref, samples=50)
    assert words in str(info.value) and "collection.json" in str(info.value)


def test_ambiguous_collection_name_is_refused(folders):
    gen, ref = folders
    write_mesh(ref / "r0.obj", ellipsoid((1, 1, 1)))
    (ref / "collection.json").write_text('{"test": ["r0"]}')
    with pytest.raises(SDFReconError, match="matches both r0.ply and r0.obj"):
        sm.evaluate_dirs(gen, ref, samples=50)


def test_folder_errors(folders, tmp_path):
    gen, ref = folders
    with pytest.raises(SDFReconError, match="reference folder .*missing.* does not exist"):
        sm.evaluate_dirs(gen, tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("nothing here")
    with pytest.raises(SDFReconError, match="generated folder .*empty.* has no .ply or .obj"):
        sm.evaluate_dirs(empty, ref)
    with pytest.raises(SDFReconError, match="is not a folder"):
        sm.evaluate_dirs(gen / "a.ply", ref)


def test_unreadable_mesh_is_named(folders):
    gen, ref = folders
    (gen / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(SDFReconError, match="broken.ply"):
        sm.evaluate_dirs(gen, ref, samples=50)
    (gen / "broken.ply").unlink()
    (gen / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(SDFReconError, match="flat.obj has zero area"):
        sm.evaluate_dirs(gen, ref, samples=50)


def test_evaluate_dirs_can_be_cancelled_while_reading(folders):
    gen, ref = folders
    progress = Progress()
    progress.cancel()
    with pytest.raises(Cancelled):
        sm.evaluate_dirs(gen, ref, samples=50, progress=progress)
