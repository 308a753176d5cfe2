"""Shape collections: procedural families, STL/OFF reading, folder import, manifests and cached
DeepSDF samples with exact signed distances (core, no bpy)."""

import json
import struct
import threading
import time

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from blender_sdf_recon.core.data import collection as C
from blender_sdf_recon.core.data import families as F
from blender_sdf_recon.core.errors import (
    Cancelled,
    InputFileError,
    ResourceError,
    SDFReconError,
)
from blender_sdf_recon.core.io.meshio import read_any_mesh, read_off, read_stl
from blender_sdf_recon.core.io.pointio import write_mesh
from blender_sdf_recon.core.meshing.mesh import Mesh, MeshDistance, icosphere
from blender_sdf_recon.core.progress import Progress

_MADE: dict = {}


def made(family, seed):
    """make() once per (family, seed) for the whole module."""
    if (family, seed) not in _MADE:
        _MADE[family, seed] = F.make(family, seed)
    return _MADE[family, seed]


def components(mesh: Mesh) -> int:
    f = mesh.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(mesh.num_vertices,) * 2)
    return connected_components(graph, directed=False)[0]


def cube(half=1.0) -> Mesh:
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return Mesh(v, np.array(faces))


# --------------------------------------------------------------------------------------------
# families


@pytest.mark.parametrize("family", F.FAMILIES)
def test_every_family_is_watertight_outward_and_normalised(family):
    for seed in (0, 1):
        mesh, params = made(family, seed)
        report = C.closed_report(mesh)
        assert report.watertight, report
        assert report.boundary_edges == 0 and report.misoriented_edges == 0
        assert mesh.signed_volume() > 0
        assert (mesh.face_areas() > 0).all()
        assert components(mesh) == 1  # every part touches the rest
        assert mesh.num_faces <= F.DEFAULT_MAX_FACES
        lo, hi = mesh.bounds()
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
        assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(F.UNIT_RADIUS,
                                                                             abs=1e-12)
        json.dumps(params)  # serialisable as it is


@pytest.mark.parametrize("family", F.FAMILIES)
def test_same_seed_same_mesh_bit_for_bit_and_seeds_differ(family):
    mesh, params = made(family, 0)
    again, params_again = F.make(family, 0)
    assert np.array_equal(mesh.vertices, again.vertices)
    assert np.array_equal(mesh.faces, again.faces)
    assert params == params_again
    other, other_params = made(family, 1)
    third, _ = F.make(family, 2)
    assert other_params != params
    for a, b in ((mesh, other), (mesh, third), (other, third)):
        assert a.num_vertices != b.num_vertices or not np.array_equal(a.vertices, b.vertices)
        assert abs(a.signed_volume() - b.signed_volume()) > 1e-4


@pytest.mark.parametrize("family", F.FAMILIES)
def test_mesh_lies_on_the_analytic_surface(family):
    mesh, params = made(family, 0)
    field = F.sdf(family, json.loads(json.dumps(params)))  # parameters survive JSON
    assert np.abs(field(mesh.vertices)).max() < 0.5 * params["voxel"]


@pytest.mark.parametrize("family", F.FAMILIES)
def test_thin_parts_survive_a_coarse_grid(family):
    # at 32 cells a 3 cm chair leg is about one cell thick; thickened, it stays attached, and
    # hollows sealed between touching cushions leave no inner shells
    for seed in range(3):
        mesh, params = F.make(family, seed, resolution=32)
        assert params["resolution"] == 32
        assert C.is_watertight(mesh) and components(mesh) == 1


def test_sealed_hollows_are_filled():
    # seed 13 at 32 cells seals a tunnel between seat cushion, back cushion and back; it would
    # otherwise become an inner shell
    mesh, _ = F.make("sofa", 13, resolution=32)
    assert components(mesh) == 1


def test_family_errors_are_sentences():
    with pytest.raises(SDFReconError, match="unknown shape family 'boat'"):
        F.make("boat", 0)
    with pytest.raises(SDFReconError, match="seed"):
        F.make("sofa", -1)
    with pytest.raises(SDFReconError, match="resolution"):
        F.make("sofa", 0, resolution=8)


def test_face_budget_lowers_the_resolution():
    mesh, params = F.make("table", 2, max_faces=12_000)
    assert mesh.num_faces <= 12_000 and params["resolution"] < F.DEFAULT_RESOLUTION
    assert C.is_watertight(mesh)


# --------------------------------------------------------------------------------------------
# exact signed distance


def test_signed_distance_on_a_sphere_is_negative_inside_and_exact():
    sphere = icosphere(3)
    q = np.array([[0, 0, 0], [0.5, 0.1, 0], [2, 0, 0], [0, 0, 1.5]], dtype=float)
    for sign in ("pseudonormal", "winding"):
        sdf, _, _ = C.SignedDistance(sphere, sign).query(q)
        assert (sdf[:2] < 0).all() and (sdf[2:] > 0).all()
        np.testing.assert_allclose(np.abs(sdf), MeshDistance(sphere).query(q)[0], atol=1e-15)
    w = C.SignedDistance(sphere, "winding").winding(q)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=0.1)


def test_pseudonormal_and_winding_agree_and_distances_are_exact():
    mesh, params = made("chair", 0)
    rng = np.random.default_rng(1)
    near = mesh.vertices[::20]
    pts = np.concatenate([rng.uniform(-1, 1, (3000, 3)),
                          near + rng.normal(scale=0.01, size=near.shape)])
    a, _, face = C.SignedDistance(mesh, "pseudonormal").query(pts)
    b, _, _ = C.SignedDistance(mesh, "winding").query(pts)
    assert (np.sign(a) == np.sign(b)).all()
    exact, _, _ = MeshDistance(mesh).query(pts)
    np.testing.assert_allclose(np.abs(a), exact, atol=1e-14)
    field = F.sdf("chair", params)(pts)
    away = (np.abs(a) > params["voxel"]) & (np.abs(field) > params["voxel"])
    assert (np.sign(a[away]) == np.sign(field[away])).all()


def test_pseudonormal_refuses_an_open_mesh():
    open_cube = cube().remove_faces(np.arange(12) != 0)
    with pytest.raises(ValueError, match="closed"):
        C.SignedDistance(open_cube, "pseudonormal")


# --------------------------------------------------------------------------------------------
# STL and OFF


def ascii_stl(mesh: Mesh) -> str:
    lines = ["solid test"]
    for tri in mesh.triangles():
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x!r} {y!r} {z!r}" for x, y, z in tri]
        lines += ["    endloop", "  endfacet"]
    return "\n".join(lines + ["endsolid test", ""])


def binary_stl(mesh: Mesh, header=b"solid but binary", count=None) -> bytes:
    tris = mesh.triangles().astype("<f4")
    rec = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = tris
    n = len(tris) if count is None else count
    return header.ljust(80, b" ") + struct.pack("<I", n) + rec.tobytes()


def off_text(mesh: Mesh) -> str:
    lines = ["OFF", "# a comment", f"{mesh.num_vertices} {mesh.num_faces} 0"]
    lines += [f"{x!r} {y!r} {z!r}" for x, y, z in mesh.vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def test_stl_ascii_and_binary_read_as_closed_indexed_meshes(tmp_path):
    box = cube(0.5)
    (tmp_path / "a.stl").write_text(ascii_stl(box))
    (tmp_path / "b.stl").write_bytes(binary_stl(box))  # begins with "solid", is binary
    for name in ("a.stl", "b.stl"):
        mesh = read_stl(tmp_path / name)
        assert mesh.num_vertices == 8 and mesh.num_faces == 12
        assert C.is_watertight(mesh) and mesh.signed_volume() == pytest.approx(1.0)


def test_large_ascii_stl_and_off_keep_every_vertex(tmp_path):
    sofa, _ = made("sofa", 0)
    (tmp_path / "s.stl").write_text(ascii_stl(sofa))
    (tmp_path / "s.off").write_text(off_text(sofa))
    for name in ("s.stl", "s.off"):
        mesh = read_any_mesh(tmp_path / name)
        assert mesh.num_vertices == sofa.num_vertices and C.is_watertight(mesh)
        assert mesh.signed_volume() == pytest.approx(sofa.signed_volume(), rel=1e-12)


def test_off_with_quads_colours_and_comments(tmp_path):
    text = ("COFF\n8 6 0\n" + "".join(f"{x} {y} {z} 255 0 0 255\n" for x, y, z in cube().vertices)
            + "# the faces\n4 0 1 3 2\n4 4 6 7 5\n4 0 4 5 1\n4 2 3 7 6\n4 0 2 6 4\n4 1 5 7 3\n")
    (tmp_path / "c.off").write_text(text)
    mesh = read_off(tmp_path / "c.off")
    assert mesh.num_faces == 12 and C.is_watertight(mesh)
    assert mesh.signed_volume() == pytest.approx(8.0)
    (tmp_path / "d.off").write_text(off_text(icosphere(1)))
    assert read_any_mesh(tmp_path / "d.off").num_faces == 80


def test_read_any_mesh_dispatches(tmp_path):
    write_mesh(tmp_path / "m.ply", cube())
    write_mesh(tmp_path / "m.obj", cube())
    for name in ("m.ply", "m.obj"):
        assert read_any_mesh(tmp_path / name).num_faces == 12
    (tmp_path / "m.xyz").write_text("0 0 0\n")
    with pytest.raises(InputFileError, match="unsupported mesh type '.xyz'"):
        read_any_mesh(tmp_path / "m.xyz")
    (tmp_path / "dir.stl").mkdir()
    with pytest.raises(InputFileError, match="is a folder"):
        read_any_mesh(tmp_path / "dir.stl")


BAD_STL = [
    ("empty", b"", "too short"),
    ("truncated", None, "truncated"),
    ("four corners", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
     b"vertex 0 1 0\nvertex 1 1 0\nendloop\nendfacet\nendsolid\n",
     "line 9: the facet that begins on line 2 has 4"),
    ("bad number", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 zero 0\n",
     "line 5"),
    ("unclosed", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\n", "never closed"),
    ("no facets", b"solid x\nendsolid x\n", "no facets"),
    ("junk word", b"solid x\nfacet normal 0 0 1\nbanana\n", "line 3"),
    ("nan", None, "NaN"),
]


@pytest.mark.parametrize("label,data,message", BAD_STL, ids=[b[0] for b in BAD_STL])
def test_bad_stl_is_a_clear_error(tmp_path, label, data, message):
    if label == "truncated":
        data = binary_stl(cube(), header=b"binary", count=1000)
    if label == "nan":
        bad = cube()
        bad.vertices[3] = np.nan
        data = binary_stl(bad)
    (tmp_path / "bad.stl").write_bytes(data)
    with pytest.raises(InputFileError) as info:
        read_stl(tmp_path / "bad.stl")
    assert "bad.stl" in str(info.value) and message in str(info.value)


BAD_OFF = [
    ("empty", "", "empty"),
    ("not off", "PLY\n", "does not begin with 'OFF'"),
    ("4d", "4OFF\n1 1 0\n", "4D"),
    ("huge counts", "OFF\n1000000000 1000000000 0\n", "at least"),
    ("bad counts", "OFF\nthree 1 0\n", "line 2"),
    ("bad vertex", "OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n", "line 4"),
    ("short vertex", "OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n", "line 4"),
    ("index", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "vertex 7"),
    ("corners", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n5 0 1 2\n", "corners"),
    ("truncated faces", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "truncated"),
    ("extra lines", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 2\n", "line 7"),
    ("no faces", "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "0 faces"),
]


@pytest.mark.parametrize("label,text,message", BAD_OFF, ids=[b[0] for b in BAD_OFF])
def test_bad_off_is_a_clear_error(tmp_path, label, text, message):
    (tmp_path / "bad.off").write_text(text)
    with pytest.raises(InputFileError) as info:
        read_off(tmp_path / "bad.off")
    assert "bad.off" in str(info.value) and message in str(info.value)


# --------------------------------------------------------------------------------------------
# generated collections


@pytest.fixture(scope="module")
def sofas(tmp_path_factory):
    out = tmp_path_factory.mktemp("sofas")
    return C.generate("sofa", 3, seed=7, out=out, test_fraction=0.34)


def test_generate_and_load_round_trip(sofas):
    col = C.load(sofas.root)
    assert col.names == ["sofa_0000", "sofa_0001", "sofa_0002"]
    assert len(col.test) == 1 and sorted(col.train + col.test) == col.names
    manifest = json.loads((sofas.root / "collection.json").read_text())
    assert manifest["format"] == C.FORMAT and manifest["version"] == C.FORMAT_VERSION
    assert manifest["source"] == "family" and manifest["family"] == "sofa"
    assert manifest == col.manifest
    for i, name in enumerate(col.names):
        rec = col.record(name)
        mesh = col.mesh(name)
        expected, params = F.make("sofa", C.shape_seed(7, i))
        assert np.array_equal(mesh.vertices, expected.vertices)
        assert np.array_equal(mesh.faces, expected.faces)
        assert rec["params"] == params and rec["faces"] == mesh.num_faces
        assert rec["watertight"] is True and rec["sign"] == "pseudonormal"
        assert col.path(name) == sofas.root / f"{name}.ply"


def test_generate_is_fixed_by_the_seed(tmp_path, sofas):
    a = C.generate("sofa", 3, seed=7, out=tmp_path / "a", test_fraction=0.34)
    assert a.manifest["shapes"] == sofas.manifest["shapes"]
    assert a.test == sofas.test
    split = {seed: C.generate("table", 10, seed, tmp_path / f"t{seed}", resolution=24).test
             for seed in (1, 2)}
    assert len(split[1]) == 2 and split[1] != split[2]


def test_a_validation_split_is_drawn_from_the_training_shapes_only():
    """Benches choose settings on ``val`` and report on ``test``: the three are disjoint, the
    test split is the same with or without a validation split, and the draw is seeded."""
    names = [f"s{i:02d}" for i in range(40)]
    train0, test0, val0 = C._split(names, 0.2, seed=5)
    assert val0 == [] and len(test0) == 8
    train, test, val = C._split(names, 0.2, seed=5, val_fraction=0.1)
    assert test == test0 and len(val) == 4 and len(train) == 28
    assert not set(val) & set(test) and sorted(train + test + val) == names
    assert C._split(names, 0.2, 5, 0.1) == (train, test, val)
    assert C._split(names, 0.2, 6, 0.1)[2] != val
    # at least one shape is left to train on
    train, test, val = C._split(names[:3], 0.34, seed=1, val_fraction=0.6)
    assert len(train) >= 1 and len(test) == 1
    with pytest.raises(SDFReconError, match="leave shapes to train on"):
        C._check_fractions(0.5, 0.5)
    with pytest.raises(SDFReconError, match="validation fraction"):
        C._check_fractions(0.2, -0.1)


def test_generate_and_import_write_the_validation_split(tmp_path):
    col = C.generate("table", 10, 1, tmp_path / "t", resolution=24, val_fraction=0.2)
    loaded = C.load(tmp_path / "t")
    assert len(loaded.val) == 2 and len(loaded.test) == 2 and len(loaded.train) == 6
    assert loaded.val == col.val and loaded.manifest["val_fraction"] == 0.2
    plain = C.generate("table", 10, 1, tmp_path / "p", resolution=24)
    assert plain.test == loaded.test and plain.val == []
    # a manifest from before validation splits (no "val") loads with none
    manifest = json.loads((tmp_path / "p" / "collection.json").read_text())
    del manifest["val"], manifest["val_fraction"]
    (tmp_path / "p" / "collection.json").write_text(json.dumps(manifest))
    assert C.load(tmp_path / "p").val == []
    # one that names a shape in two splits is damaged
    manifest = json.loads((tmp_path / "t" / "collection.json").read_text())
    manifest["val"].append(manifest["test"][0])
    (tmp_path / "t" / "collection.json").write_text(json.dumps(manifest))
    with pytest.raises(InputFileError, match="'train', 'test' and 'val' do not divide"):
        C.load(tmp_path / "t")
    src = tmp_path / "src"
    src.mkdir()
    for i in range(5):
        write_mesh(src / f"m{i}.ply", plain.mesh(plain.names[i]))
    imported = C.import_folder(src, tmp_path / "imp", test_fraction=0.2, val_fraction=0.2)
    assert len(imported.val) == 1 and len(imported.test) == 1 and len(imported.train) == 3


def test_generate_refuses_a_busy_folder_and_overwrites_its_own(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(SDFReconError, match="not empty"):
        C.generate("chair", 1, 0, tmp_path / "busy")
    with pytest.raises(SDFReconError, match="not a shape collection"):
        C.generate("chair", 1, 0, tmp_path / "busy", overwrite=True)
    first = C.generate("chair", 2, 0, tmp_path / "col", resolution=32)
    second = C.generate("airplane", 1, 0, tmp_path / "col", resolution=32, overwrite=True)
    assert second.names == ["airplane_0000"]
    assert not first.path("chair_0000").exists()
    assert C.load(tmp_path / "col").family == "airplane"


def test_cancelled_generation_leaves_nothing(tmp_path):
    class CancelOnSecond(Progress):
        def update(self, phase=None, fraction=0.0, detail=None, **losses):
            if detail and "(2 of" in detail:
                self.cancel()
            super().update(phase, fraction, detail, **losses)

    with pytest.raises(Cancelled):
        C.generate("airplane", 3, 0, tmp_path / "out", progress=CancelOnSecond())
    # the collection was being built beside "out": nothing of it (nor its lock) is left
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# manifests


def _mutations():
    def edit(fn):
        def apply(m):
            fn(m)
            return json.dumps(m)
        return apply

    def names(m, value):
        m["names"][0] = value

    return [
        ("not json", lambda m: "{\"format\": ", "line 1"),
        ("a list", lambda m: "[]", "not a shape collection"),
        ("foreign", edit(lambda m: m.update(format="something.else")), "not a shape collection"),
        ("newer", edit(lambda m: m.update(version=99)), "newer version"),
        ("version text", edit(lambda m: m.update(version="1")), "version"),
        ("path in name", edit(lambda m: names(m, "../../evil")), "not a plain file name"),
        ("twice", edit(lambda m: m.update(names=[m["names"][1]] + m["names"][1:])), "twice"),
        ("split", edit(lambda m: m.update(test=[])), "divide"),
        ("other file", edit(lambda m: m["shapes"][m["names"][0]].update(file="../x.ply")),
         "is not"),
        ("faces", edit(lambda m: m["shapes"][m["names"][0]].update(faces=-1)), "faces"),
        ("sign", edit(lambda m: m["shapes"][m["names"][0]].update(watertight=False)), "sign"),
        ("sha", edit(lambda m: m["shapes"][m["names"][0]].update(sha256="nope")), "SHA-256"),
        ("no params", edit(lambda m: m["shapes"][m["names"][0]].pop("params")), "params"),
        ("deep", lambda m: "[" * 200_000 + "]" * 200_000, "damaged"),
        ("not utf-8", lambda m: b"\xff\xfe\x00garbage", "UTF-8"),
    ]


@pytest.mark.parametrize("label,mutate,message", _mutations(), ids=[m[0] for m in _mutations()])
def test_hostile_manifest_is_a_clear_error(tmp_path, sofas, label, mutate, message):
    import shutil

    col = tmp_path / "col"
    shutil.copytree(sofas.root, col, ignore=shutil.ignore_patterns("samples"))
    text = mutate(json.loads((col / "collection.json").read_text()))
    (col / "collection.json").write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(SDFReconError) as info:
        C.load(col)
    assert "collection.json" in str(info.value) and message in str(info.value)


def test_missing_manifest_or_mesh(tmp_path, sofas):
    import shutil

    with pytest.raises(SDFReconError, match="no collection.json"):
        C.load(tmp_path)
    with pytest.raises(SDFReconError, match="does not exist"):
        C.load(tmp_path / "nowhere")
    col = tmp_path / "col"
    shutil.copytree(sofas.root, col, ignore=shutil.ignore_patterns("samples"))
    (col / "sofa_0001.ply").unlink()
    with pytest.raises(SDFReconError, match=r"lacks 1 of its mesh files \(sofa_0001.ply\)"):
        C.load(col)


# --------------------------------------------------------------------------------------------
# samples


def test_samples_have_exact_distances_and_the_analytic_sign(sofas):
    name = sofas.names[0]
    xyz, sdf = C.samples(sofas, name, count=20_000, seed=1)
    assert xyz.shape == (20_000, 3) and sdf.shape == (20_000,)
    assert xyz.dtype == np.float32 and sdf.dtype == np.float32
    near, nearer, uniform = C.sample_counts(20_000)
    assert (near, nearer, uniform) == (9000, 9000, 2000)
    assert (np.linalg.norm(xyz[-uniform:], axis=1) <= 1.0 + 1e-6).all()
    mesh = sofas.mesh(name)
    # the nearer band hugs the surface more tightly than the near one
    d = np.abs(sdf)
    assert np.median(d[near:near + nearer]) < 0.5 * np.median(d[:near])
    subset = np.arange(0, 20_000, 7)
    exact, _, _ = MeshDistance(mesh).query(xyz[subset].astype(np.float64))
    np.testing.assert_allclose(d[subset], exact, rtol=1e-6, atol=1e-7)
    params = sofas.record(name)["params"]
    field = F.sdf("sofa", params)(xyz.astype(np.float64))
    # away from both surfaces: where cushions touch, the analytic union has creases narrower
    # than a cell that marching cubes fills, and the mesh is the truth there
    away = (d > params["voxel"]) & (np.abs(field) > params["voxel"])
    assert away.sum() > 8000
    assert (np.sign(sdf[away]) == np.sign(field[away])).all()
    assert 0.05 < (sdf < 0).mean() < 0.6


def test_sample_cache_is_reused_and_invalidated(sofas, monkeypatch):
    calls = []
    compute = C._compute_samples

    def counted(*args, **kwargs):
        calls.append(args[2:4])
        return compute(*args, **kwargs)

    monkeypatch.setattr(C, "_compute_samples", counted)
    name = sofas.names[1]
    cache = sofas.sample_path(name)
    first = C.samples(sofas, name, count=3000, seed=5)
    stamp = cache.stat().st_mtime_ns
    again = C.samples(sofas, name, count=3000, seed=5)
    assert len(calls) == 1 and cache.stat().st_mtime_ns == stamp
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    C.samples(sofas, name, count=3001, seed=5)
    C.samples(sofas, name, count=3001, seed=6)
    assert calls == [(3000, 5), (3001, 5), (3001, 6)]
    cache.write_bytes(b"damaged")
    repaired = C.samples(sofas, name, count=3000, seed=5)
    assert len(calls) == 4 and np.array_equal(repaired[1], first[1])  # same seed, same samples
    both = C.samples(sofas, [sofas.names[1], sofas.names[2]], count=3000, seed=5)
    assert set(both) == {sofas.names[1], sofas.names[2]} and len(calls) == 5
    assert not list(cache.parent.glob("*.part"))


def test_changed_mesh_file_is_refused(tmp_path, sofas):
    import shutil

    col = tmp_path / "col"
    shutil.copytree(sofas.root, col, ignore=shutil.ignore_patterns("samples"))
    loaded = C.load(col)
    mesh = loaded.mesh("sofa_0000")
    write_mesh(col / "sofa_0000.ply", Mesh(mesh.vertices * 0.9, mesh.faces))
    with pytest.raises(InputFileError, match="has changed since the collection was made"):
        C.samples(loaded, "sofa_0000", count=1000)
    with pytest.raises(SDFReconError, match="no shape 'sofa_0009'"):
        C.samples(loaded, "sofa_0009", count=1000)
    with pytest.raises(SDFReconError, match="number of samples"):
        C.samples(loaded, "sofa_0001", count=0)


def test_cancel_stops_sampling_within_a_second(sofas):
    progress = Progress()
    outcome = {}
    cache = sofas.sample_path(sofas.names[0])
    before = cache.stat().st_mtime_ns if cache.exists() else None

    def work():
        try:
            C.samples(sofas, sofas.names[0], count=400_000, seed=99, progress=progress)
            outcome["result"] = "finished"
        except Cancelled:
            outcome["result"] = "cancelled"

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while "points" not in progress.snapshot()[1].detail and time.monotonic() < deadline:
        time.sleep(0.01)
    assert thread.is_alive(), "sampling finished before it could be cancelled"
    start = time.monotonic()
    progress.cancel()
    thread.join(5)
    assert outcome.get("result") == "cancelled"
    assert time.monotonic() - start < 1.0
    assert (cache.stat().st_mtime_ns if cache.exists() else None) == before  # nothing written


# --------------------------------------------------------------------------------------------
# folder import


def holed_sphere() -> tuple[Mesh, Mesh]:
    closed = icosphere(4)
    top = closed.triangles().mean(axis=1)[:, 2] > 0.9
    return closed, closed.remove_faces(~top)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    sofa, _ = made("sofa", 0)
    moved = Mesh(sofa.vertices * 2.5 + [3.0, -1.0, 4.0], sofa.faces)
    (src / "sofa scan.stl").write_bytes(binary_stl(moved, header=b"made by test"))
    closed, holed = holed_sphere()
    write_mesh(src / "holed.obj", holed)
    (src / "inside out.off").write_text(off_text(Mesh(closed.vertices, closed.faces[:, ::-1])))
    (src / "readme.txt").write_text("not a mesh")
    out = tmp_path_factory.mktemp("imported") / "col"
    return C.import_folder(src, out, test_fraction=0.34, seed=3), moved


def test_import_normalises_flags_and_splits(imported):
    col, moved = imported
    assert sorted(col.names) == ["holed", "inside_out", "sofa_scan"]
    assert len(col.test) == 1 and C.load(col.root).manifest == col.manifest
    sofa = col.record("sofa_scan")
    assert sofa["watertight"] is True and sofa["reoriented"] is False
    assert sofa["source"] == "sofa scan.stl" and sofa["sign"] == "winding"
    mesh = col.mesh("sofa_scan")
    assert mesh.num_faces == moved.num_faces
    back = mesh.vertices / sofa["scale"] + np.array(sofa["centre"])
    # STL keeps float32 corners: the source's box to float32 precision
    np.testing.assert_allclose(back.min(axis=0), moved.vertices.min(axis=0), atol=1e-5)
    np.testing.assert_allclose(back.max(axis=0), moved.vertices.max(axis=0), atol=1e-5)
    assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(F.UNIT_RADIUS)
    holed = col.record("holed")
    assert holed["watertight"] is False and holed["boundary_edges"] > 0
    flipped = col.record("inside_out")
    assert flipped["watertight"] is True and flipped["reoriented"] is True
    assert col.mesh("inside_out").signed_volume() > 0


def test_open_mesh_gets_the_signs_of_the_closed_one(imported):
    col, _ = imported
    rec = col.record("holed")
    xyz, sdf = C.samples(col, "holed", count=12_000, seed=2)
    source = xyz.astype(np.float64) / rec["scale"] + np.array(rec["centre"])
    closed, _ = holed_sphere()
    reference, _, _ = C.SignedDistance(closed).query(source)
    away = (source[:, 2] < 0.6) & (np.abs(reference) > 0.01)  # the hole is at z > 0.9
    assert away.sum() > 6000
    assert (np.sign(sdf[away]) == np.sign(reference[away])).all()
    # the inside-out sphere, turned outwards, is negative inside as well
    xyz, sdf = C.samples(col, "inside_out", count=4000, seed=2)
    r = np.linalg.norm(xyz, axis=1)
    clear = np.abs(r - F.UNIT_RADIUS) > 0.02
    assert (np.sign(sdf[clear]) == np.sign(r[clear] - F.UNIT_RADIUS)).all()


def _refused(tmp_path, name, write):
    src, out = tmp_path / f"{name}.src", tmp_path / f"{name}.out"
    src.mkdir()
    write_mesh(src / "a_good.ply", icosphere(2))  # imported first, then removed again
    write(src / name)
    with pytest.raises(SDFReconError) as info:
        C.import_folder(src, out)
    assert name in str(info.value)
    # built beside "out" and swapped in only when complete: nothing of it is left
    assert not out.exists() and all(p.name.endswith(".src") for p in tmp_path.iterdir())
    return str(info.value)


def test_import_refuses_a_hemisphere(tmp_path):
    sphere = icosphere(3)
    half = sphere.remove_faces(sphere.triangles().mean(axis=1)[:, 2] > 0)
    assert "too open" in _refused(tmp_path, "half.obj", lambda p: write_mesh(p, half))


def test_import_refuses_flat_degenerate_and_faceless(tmp_path):
    square = Mesh([[0, 0, 0], [1, 0, 1], [1, 1, 1], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])  # tilted
    assert "flat" in _refused(tmp_path, "flat.obj", lambda p: write_mesh(p, square))
    line = Mesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    assert "degenerate" in _refused(tmp_path, "line.stl",
                                    lambda p: p.write_bytes(binary_stl(line)))
    assert "faces" in _refused(tmp_path, "points.obj",
                               lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n"))


def test_import_refuses_too_big(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "MAX_IMPORT_FACES", 100)
    with pytest.raises(ResourceError, match="big.ply: 320 faces"):
        src = tmp_path / "src"
        src.mkdir()
        write_mesh(src / "big.ply", icosphere(2))
        C.import_folder(src, tmp_path / "out")


def test_import_of_an_empty_folder(tmp_path):
    (tmp_path / "src").mkdir()
    with pytest.raises(SDFReconError, match="holds no mesh files"):
        C.import_folder(tmp_path / "src", tmp_path / "out")
    with pytest.raises(SDFReconError, match="must not be the folder being imported"):
        write_mesh(tmp_path / "src" / "a.ply", cube())
        C.import_folder(tmp_path / "src", tmp_path / "src")
