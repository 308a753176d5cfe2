"""Issue 12: what real scans and hostile files do, through the CLI as a user runs it and through
the core. Every case here once exited 0 with a wrong mesh, leaked a traceback, or hung."""

import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, shared, write_text
from scipy.spatial import cKDTree

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import clean
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.errors import InputFileError, ModelFileError, SDFReconError
from blender_sdf_recon.core.eval import metrics


def run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "blender_sdf_recon", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def one_line_error(proc, fragment=""):
    assert proc.returncode == 1, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    lines = [x for x in proc.stderr.strip().splitlines() if x]
    errors = [x for x in lines if x.startswith("error: ")]
    # progress lines may come before it; the error is the one last line
    assert len(errors) == 1 and lines[-1] == errors[0], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert fragment in errors[0], errors[0]
    return errors[0]


def sphere_cloud(n=800, seed=3):
    return shapes.sample("sphere", n, seed=seed)


def symmetric_distance(a, b) -> float:
    return max(cKDTree(a).query(b)[0].max(), cKDTree(b).query(a)[0].max())


def surface_gap(a: core.Mesh, b: core.Mesh) -> float:
    """The largest distance of a vertex of either mesh from the other's surface: how far apart
    two extractions of (nearly) the same field are as surfaces. (Vertex to vertex, a change of
    1e-7 in the points moves a vertex along a grid edge almost tangent to the surface by far
    more, while the surface itself stays put.)"""
    return max(core.MeshDistance(b).query(a.vertices)[0].max(),
               core.MeshDistance(a).query(b.vertices)[0].max())


# ---------------------------------------------------------------------------------------------
# 1. georeferenced coordinates

OFFSETS = {"none": (0.0, 0.0, 0.0), "utm": (512_345.678, 4_123_456.789, 312.5),
           "1e9": (1.2e9, -3.4e9, 2.1e9)}


@pytest.fixture(scope="module")
def offset_meshes(tmp_path_factory):
    """The same unit sphere at each offset, through the CLI into .ply and .obj."""
    tmp = tmp_path_factory.mktemp("offsets")
    p, n = sphere_cloud()
    meshes = {}
    for name, offset in OFFSETS.items():
        src = tmp / f"{name}.pts"
        core.write_points(src, p + np.asarray(offset), n)
        for suffix in (".ply", ".obj"):
            out = tmp / f"{name}{suffix}"
            proc = run("reconstruct", src, "--method", "tangent", "--resolution", 48,
                       "--out", out, "-q")
            assert proc.returncode == 0, proc.stderr
            mesh = core.read_mesh(out)
            meshes[name, suffix] = core.Mesh(mesh.vertices - np.asarray(offset), mesh.faces)
    return meshes


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
@pytest.mark.parametrize("offset", ["utm", "1e9"])
@pytest.mark.slow
def test_an_offset_cloud_gives_the_same_mesh_in_every_format(offset_meshes, offset, suffix):
    """6.7-11.8 % radial error at 1e6 and every vertex on one point at 1e9, before. (At 1e9
    the input coordinates themselves are only good to 2-5e-7: float64's spacing there.)"""
    base = offset_meshes["none", suffix]
    mesh = offset_meshes[offset, suffix]
    assert mesh.num_faces == base.num_faces > 1000
    assert surface_gap(mesh, base) < 1e-6  # of the unit radius
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radius - 1).max() < 0.05  # a sphere (tangent facets at grid 48)


@pytest.mark.parametrize("writer", ["pts", "ply"])
def test_point_writers_keep_every_digit(tmp_path, writer):
    p, n = sphere_cloud(50)
    p = p + np.asarray(OFFSETS["1e9"])
    path = tmp_path / f"c.{writer}"
    core.write_points(path, p, n)
    back = core.read_points(path)
    np.testing.assert_array_equal(back.points, p)


@pytest.mark.blender
def test_an_offset_cloud_in_the_scene_keeps_its_shape_and_place(bpy_clean, tmp_path):
    """In Blender (float32 vertices) the object sits at the offset and its mesh is local."""
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects

    p, n = sphere_cloud()
    results = {}
    for name, offset in OFFSETS.items():
        src = tmp_path / f"{name}.pts"
        core.write_points(src, p + np.asarray(offset), n)
        bpy.ops.sdf_recon.import_pts(filepath=str(src))
        points_obj = bpy.data.objects[name]
        bpy.context.scene.sdf_recon.points_object = points_obj
        bpy.context.scene.sdf_recon.resolution = 48
        assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
        result = bpy.data.objects[f"{name}_tangent"]
        world = objects.read_mesh(result, world=True)
        results[name] = core.Mesh(world.vertices - np.asarray(offset), world.faces)
        # the points too: exported in world space, they are the file's points
        exported = tmp_path / f"{name}_export.ply"
        bpy.context.view_layer.objects.active = points_obj
        assert bpy.ops.sdf_recon.export_pts(filepath=str(exported)) == {"FINISHED"}
        back = core.read_points(exported).points - np.asarray(offset)
        assert np.abs(back - p).max() < 1e-6
        local = np.empty(3 * len(result.data.vertices), dtype=np.float32)
        result.data.vertices.foreach_get("co", local)
        assert np.abs(local).max() < 2.0  # the mesh itself is local: float32 holds it
    for name in ("utm", "1e9"):
        assert surface_gap(results[name], results["none"]) < 1e-6


# ---------------------------------------------------------------------------------------------
# 2. duplicates


def test_duplicates_are_merged_and_reported(shared_data):
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    p, n = cloud.points, cloud.normals
    rng = np.random.default_rng(0)
    for twice in (np.vstack([p, p]), np.vstack([p, p + 1e-6 * rng.normal(size=p.shape)])):
        cleaned = clean.clean(twice, np.vstack([n, n]))
        assert cleaned.report["duplicates"] == len(p) and len(cleaned.points) == len(p)
        assert "merged 1,002 duplicate" in clean.summary(cleaned.report)


@pytest.mark.parametrize("method", ["tangent", "poisson"])
def test_duplicated_points_give_the_same_closed_mesh(shared_data, method):
    """Every point twice made the mean spacing 0, the cut-off 2 voxels and the mesh full of
    holes (2,295 open faces against a closed one)."""
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    p, n = cloud.points, cloud.normals
    settings = core.ReconstructionSettings(method=method, resolution=64)
    clean_mesh = core.reconstruct(p, n, settings).mesh
    jitter = 1e-6 * np.random.default_rng(1).normal(size=p.shape)
    for points in (np.vstack([p, p]), np.vstack([p, p + jitter])):
        result = core.reconstruct(points, np.vstack([n, n]), settings)
        assert result.stats["cleaning"]["duplicates"] == len(p)
        assert result.mesh.boundary_edge_count() == clean_mesh.boundary_edge_count() == 0
        assert abs(result.mesh.num_faces - clean_mesh.num_faces) <= 0.01 * clean_mesh.num_faces
        chamfer = metrics.evaluate(result.mesh, clean_mesh, samples=20_000,
                                        emd_samples=0)["chamfer_l1_rel"]
        assert chamfer < 1e-4


def test_exact_duplicates_change_nothing_in_the_neural_method(shared_data):
    pytest.importorskip("torch")
    cloud = core.read_points(shared_data("sphere.pts"))
    settings = core.ReconstructionSettings(method="neural", resolution=32)
    settings.neural.max_steps = 60
    one = core.reconstruct(cloud.points, cloud.normals, settings).mesh
    two = core.reconstruct(np.vstack([cloud.points] * 3), np.vstack([cloud.normals] * 3),
                           settings).mesh
    np.testing.assert_array_equal(one.faces, two.faces)
    np.testing.assert_allclose(one.vertices, two.vertices, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# 3. outliers


@pytest.mark.parametrize("far", [1e7, 1e308])
@pytest.mark.slow
def test_one_far_point_is_dropped_and_counted(shared_data, tmp_path, far):
    """One point at 1e7 gave a 20-face mesh (exit 0); one at 1e308 'all points on one line'."""
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    src = tmp_path / "stray.pts"
    core.write_points(src, np.vstack([cloud.points, [[far, 0.0, 0.0]]]),
                      np.vstack([cloud.normals, [[0.0, 0.0, 1.0]]]))
    out = tmp_path / "stray.ply"
    proc = run("reconstruct", src, "--method", "tangent", "--resolution", 64, "--out", out,
               "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["cleaning"]["outliers"] == 1 and summary["faces"] > 10_000
    reference = core.reconstruct(cloud.points, cloud.normals,
                                 core.ReconstructionSettings(resolution=64)).mesh
    # the same mesh (to marching cubes' float32 arithmetic)
    assert symmetric_distance(core.read_mesh(out).vertices, reference.vertices) < 1e-7
    # kept on request: the mesh is the user's choice, the warning says what it costs (the
    # flatness check looks past the kept point: it made the bunny "lie in one plane"); a point
    # so far that distances overflow is refused, naming the cure (it was an IndexError)
    out.unlink()
    proc = run("reconstruct", src, "--method", "tangent", "--resolution", 64, "--out", out,
               "--no-remove-outliers", "-q")
    if far == 1e7:
        assert proc.returncode == 0, proc.stderr
        assert "warning: the bounding box is dominated by 1 point" in proc.stderr
        assert out.exists()
    else:
        assert "too far for distances across it" in one_line_error(proc)
        assert "--remove-outliers" in proc.stderr and not out.exists()


def test_a_detached_cluster_is_dropped(shared_data):
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    rng = np.random.default_rng(2)
    size = np.linalg.norm(np.ptp(cloud.points, axis=0))
    cluster = cloud.points.mean(axis=0) + [5 * size, 0, 0] + 0.01 * size * rng.normal(
        size=(20, 3))
    normals = rng.normal(size=(20, 3))
    result = core.reconstruct(np.vstack([cloud.points, cluster]),
                              np.vstack([cloud.normals, normals]),
                              core.ReconstructionSettings(resolution=48))
    assert result.stats["cleaning"]["detached"] == 20
    assert np.ptp(result.mesh.vertices, axis=0).max() < 1.5 * np.ptp(cloud.points, axis=0).max()


@pytest.mark.slow
def test_clean_clouds_lose_no_point(shared_data):
    """No false outliers on the clouds the project knows: sparse, thin, noisy, open."""
    rng = np.random.default_rng(0)
    clouds = [core.read_points(shared_data(f"{name}.pts"))
              for name in ("bunny-500", "bunny-1000", "sphere")]
    clouds += [core.read_points(p) for p in sorted((ROOT / "data").glob("*.pts"))]
    for cloud in clouds:
        report = clean.clean(cloud.points, cloud.normals).report
        assert report["outliers"] == report["detached"] == report["duplicates"] == 0, report
    for name in shapes.SHAPES:
        for count in (200, 5000):
            p, n = shapes.sample(name, count, seed=1)
            for points in (p, p + rng.normal(0, 0.01, p.shape)):
                report = clean.clean(points, n).report
                assert report["outliers"] == report["detached"] == 0, (name, count, report)


# ---------------------------------------------------------------------------------------------
# 4. counts in PLY files

def ply_header(fmt, n, extra=""):
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            f"property float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
            f"{extra}end_header\n")


POINTS_TEXT = "".join(f"{x:.6f} {y:.6f} {z:.6f} 0 0 1\n"
                      for x, y, z in np.random.default_rng(0).random((40, 3)))
POINTS_BINARY = np.random.default_rng(0).random((40, 6)).astype("<f4").tobytes()


@pytest.mark.parametrize("count, fragment", [(-5, "negative"), (35, "follow the last"),
                                             (45, "truncated"), (10**12, "at most")])
def test_ascii_ply_counts_must_match_the_data(tmp_path, count, fragment):
    path = write_text(tmp_path, "c.ply", ply_header("ascii", count) + POINTS_TEXT)
    with pytest.raises(InputFileError, match=fragment):
        core.read_points(path)


@pytest.mark.parametrize("count, fragment", [(-1, "negative"), (35, "follow the last"),
                                             (41, "at most"), (2**62, "at most")])
def test_binary_ply_counts_must_match_the_data(tmp_path, count, fragment):
    path = tmp_path / "c.ply"
    path.write_bytes(ply_header("binary_little_endian", count).encode() + POINTS_BINARY)
    with pytest.raises(InputFileError, match=fragment):
        core.read_points(path)


def mesh_ply(fmt_list_count):
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 1\n"
            b"property list int int vertex_indices\nend_header\n")
    return head + struct.pack("<9f", *range(9)) + struct.pack("<i", fmt_list_count) + \
        struct.pack("<3i", 0, 1, 2)


@pytest.mark.parametrize("list_count", [-1, 0x7FFFFFFF])
def test_face_list_counts_are_bounded_by_the_file(tmp_path, list_count):
    """A list count of -1 or 0x7fffffff raised ValueError from a file-controlled dtype."""
    path = tmp_path / "m.ply"
    path.write_bytes(mesh_ply(list_count))
    with pytest.raises(InputFileError, match="list"):
        core.read_mesh(path)
    proc = run("evaluate", path, "--gt", "sphere")
    one_line_error(proc, "m.ply")


def test_ascii_face_list_of_minus_one_is_an_error_not_an_endless_loop(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
            "end_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n-1 0 1 2\n3 0 1 3\n")
    path = write_text(tmp_path, "m.ply", text)
    with pytest.raises(InputFileError, match="line 14"):
        core.read_mesh(path)


# ---------------------------------------------------------------------------------------------
# 5. settings that are not numbers


@pytest.mark.parametrize("flag, value", [("--cutoff", "nan"), ("--sigma", "nan"),
                                         ("--max-memory-gb", "nan"), ("--padding", "inf"),
                                         ("--lr", "nan"), ("--padding", "-inf")])
def test_nan_and_inf_settings_are_refused_by_name(shared_data, tmp_path, flag, value):
    method = "poisson" if flag == "--sigma" else "neural" if flag == "--lr" else "tangent"
    proc = run("reconstruct", shared_data("sphere.pts"), "--method", method, f"{flag}={value}",
               "--out", tmp_path / "x.ply")
    name = flag[2:].replace("-", "_")
    one_line_error(proc, name)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("args, fragment", [
    (["--samples", "-1"], "samples"), (["--samples", "0"], "samples"),
    (["--emd-samples", "-1"], "--emd-samples"), (["--tau", "-1"], "--tau"),
    (["--tau", "nan%"], "--tau")])
def test_evaluate_refuses_impossible_counts(tmp_path, args, fragment):
    ball = shapes.reference_mesh("sphere", resolution=16)
    core.write_mesh(tmp_path / "b.ply", ball)
    one_line_error(run("evaluate", tmp_path / "b.ply", "--gt", "sphere", *args), fragment)


def test_remesh_refuses_nan_padding(tmp_path):
    one_line_error(run("remesh", tmp_path / "none.pt", "--padding", "nan", "--out",
                       tmp_path / "x.ply"))


# ---------------------------------------------------------------------------------------------
# files that are not what they say


def test_fifo_and_device_links_are_refused_at_once(tmp_path):
    fifo = tmp_path / "pipe.pts"
    os.mkfifo(fifo)
    one_line_error(run("reconstruct", fifo, "--out", tmp_path / "x.ply", timeout=60), "FIFO")
    link = tmp_path / "zero.pts"
    link.symlink_to("/dev/zero")
    one_line_error(run("reconstruct", link, "--out", tmp_path / "x.ply", timeout=60), "device")


def test_output_onto_a_folder_leaves_nothing(shared_data, tmp_path):
    folder = tmp_path / "out.ply"
    folder.mkdir()
    one_line_error(run("reconstruct", shared_data("sphere.pts"), "--out", folder), "folder")
    assert list(tmp_path.iterdir()) == [folder] and not list(folder.iterdir())


def test_blend_into_a_missing_folder_is_refused_before_the_work(shared_data, tmp_path):
    out = tmp_path / "x.ply"
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", out, "--blend",
               tmp_path / "missing" / "scene.blend")
    one_line_error(proc, "does not exist")
    assert not out.exists()


def test_model_options_need_the_neural_method(shared_data, tmp_path):
    one_line_error(run("reconstruct", shared_data("sphere.pts"), "--method", "tangent",
                       "--load-model", tmp_path / "m.pt", "--out", tmp_path / "x.ply"),
                   "--load-model apply to --method neural only")


def test_save_model_into_a_read_only_folder_is_refused_before_training(shared_data, tmp_path,
                                                                       monkeypatch, capsys):
    """It raised RuntimeError after training: the decoder and the mesh were lost. (The tests
    run as root, who may write anywhere, so the folder's permission is what os.access says.)"""
    from blender_sdf_recon import cli
    from blender_sdf_recon.core.io import pointio

    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    monkeypatch.setattr(pointio.os, "access",
                        lambda path, mode: False if str(path) == str(locked) else real(path, mode))
    trained = []
    monkeypatch.setattr(core, "reconstruct", lambda *a, **k: trained.append(1))
    code = cli.main(["reconstruct", str(shared_data("sphere.pts")), "--method", "neural",
                     "--save-model", str(locked / "m.pt"), "--out", str(tmp_path / "x.ply")])
    assert code == 1 and not trained
    assert "is not writable" in capsys.readouterr().err


def test_a_failed_save_keeps_the_mesh(shared_data, tmp_path, monkeypatch):
    """Saving can still fail after training (disk full, the folder removed meanwhile): the
    decoder is lost, the mesh is not."""
    pytest.importorskip("torch")
    from blender_sdf_recon.core.io import modelfile

    def full_disk(*args, **kw):
        raise RuntimeError("File cannot be opened: No space left on device")

    monkeypatch.setattr(modelfile, "write", full_disk)
    cloud = core.read_points(shared_data("sphere.pts"))
    settings = core.ReconstructionSettings(method="neural", resolution=32)
    settings.neural.max_steps = 40
    settings.neural.save_model = str(tmp_path / "m.safetensors")
    result = core.reconstruct(cloud.points, cloud.normals, settings)
    assert result.mesh.num_faces > 0
    assert "No space left" in result.stats["model_save_error"]


def test_an_unexpected_error_is_one_line_and_debug_shows_it(shared_data, tmp_path):
    code = ("import sys, runpy; from blender_sdf_recon import core; "
            "core.reconstruct = lambda *a, **k: 1 / 0; "
            "sys.argv = ['x', *sys.argv[1:]]; "
            "from blender_sdf_recon import cli; sys.exit(cli.main(sys.argv[1:]))")
    for debug in ([], ["--debug"]):
        proc = subprocess.run([sys.executable, "-c", code, *debug, "reconstruct",
                               str(shared_data("sphere.pts")), "--out", str(tmp_path / "x.ply")],
                              cwd=ROOT, capture_output=True, text=True, timeout=120,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert proc.returncode == 1
        assert "error: internal error: ZeroDivisionError" in proc.stderr
        assert ("Traceback" in proc.stderr) == bool(debug)


def test_leica_pts_reads_with_estimated_normals(tmp_path):
    """Refused even with --estimate-normals, while the message advised that very flag."""
    p, _ = sphere_cloud(300)
    rows = "".join(f"{x:.6f} {y:.6f} {z:.6f} -120 10 20 30\n" for x, y, z in p)
    src = write_text(tmp_path, "scan.pts", f"{len(p)}\n{rows}")
    proc = run("reconstruct", src, "--out", tmp_path / "x.ply", "--resolution", 32)
    assert "Leica" in one_line_error(proc, "--estimate-normals")
    proc = run("reconstruct", src, "--out", tmp_path / "x.ply", "--resolution", 32,
               "--method", "poisson", "--estimate-normals", "-q")
    assert proc.returncode == 0, proc.stderr
    assert core.read_mesh(tmp_path / "x.ply").num_faces > 500


# ---------------------------------------------------------------------------------------------
# model files


@pytest.fixture(scope="module")
def saved_decoder(tmp_path_factory):
    pytest.importorskip("torch")
    from blender_sdf_recon.core.fields import neural

    tmp = tmp_path_factory.mktemp("model")
    cloud = core.read_points(shared("sphere.pts"))
    settings = core.ReconstructionSettings(method="neural", resolution=32)
    settings.neural.max_steps = 60
    result = core.reconstruct(cloud.points, cloud.normals, settings)
    path = neural.save(result.decoder, tmp / "sphere.safetensors")
    return path, result


def test_safetensors_round_trip_and_no_pickle(saved_decoder, tmp_path):
    from blender_sdf_recon.core.fields import neural

    path, result = saved_decoder
    data = path.read_bytes()
    assert not data.startswith(b"PK") and b"pickle" not in data
    back = neural.load(path)
    q = np.random.default_rng(0).normal(size=(100, 3))
    np.testing.assert_allclose(back.field()(q)[0], result.decoder.field()(q)[0], atol=1e-6)
    remeshed = core.remesh(path, resolution=32)
    assert symmetric_distance(remeshed.mesh.vertices, result.mesh.vertices) < 1e-5


def edit_safetensors(path, out, edit):
    """A copy of a saved decoder with its metadata changed by ``edit(meta)``."""
    from blender_sdf_recon.core.io import modelfile

    meta, state = modelfile.read(path)
    edit(meta)
    return modelfile.write(out, meta, state)


def _set_setting(key, value):
    def edit(meta):
        settings = json.loads(meta["settings"])
        settings[key] = value
        meta["settings"] = json.dumps(settings)
    return edit


@pytest.mark.parametrize("edit, fragment", [
    (_set_setting("activation", "gelu"), "activation"),
    (_set_setting("hidden_dim", -5), "hidden_dim"),
    (_set_setting("hidden_dim", "wide"), "hidden_dim"),
    (_set_setting("hidden_dim", 60000), "hidden_dim"),
    (_set_setting("dropout", float("nan")), "dropout"),
    (_set_setting("surprise", 1), "unknown setting"),
    (lambda m: m.update(bounds=[[0, 0, 0], [float("inf"), 1, 1]]), "finite"),
    (lambda m: m.update(bounds=[[[0, 0, 0]], [1, 1, 1]]), "finite"),
    (lambda m: m.update(padding=float("nan")), "finite"),
    (lambda m: m.update(scale=-1.0), "scale"),
    (lambda m: m.update(center="middle"), "finite"),
])
@pytest.mark.slow
def test_damaged_model_settings_are_refused(saved_decoder, tmp_path, edit, fragment):
    from blender_sdf_recon.core.fields import neural

    path = edit_safetensors(saved_decoder[0], tmp_path / "bad.safetensors", edit)
    with pytest.raises(ModelFileError, match=fragment):
        neural.load(path)
    one_line_error(run("remesh", path, "--out", tmp_path / "x.ply"), "bad.safetensors")


def test_a_huge_decoder_is_refused_before_it_is_built(saved_decoder, tmp_path):
    from blender_sdf_recon.core.fields import neural

    def huge(meta):
        settings = json.loads(meta["settings"])
        settings.update(hidden_dim=4096, num_layers=32)
        meta["settings"] = json.dumps(settings)

    path = edit_safetensors(saved_decoder[0], tmp_path / "huge.safetensors", huge)
    with pytest.raises(ModelFileError, match="weights"):
        neural.load(path)


def test_a_decoder_for_another_cloud_says_so(saved_decoder, shared_data, tmp_path):
    """A sphere's decoder loaded for the bunny said 'check the normals' orientation'."""
    proc = run("reconstruct", shared_data("bunny-1000.pts"), "--method", "neural",
               "--load-model", saved_decoder[0], "--out", tmp_path / "x.ply")
    one_line_error(proc, "does not describe these points")


@pytest.mark.parametrize("damage", ["truncate", "header", "offsets", "dtype"])
def test_damaged_safetensors_containers(saved_decoder, tmp_path, damage):
    from blender_sdf_recon.core.io import modelfile

    data = bytearray(saved_decoder[0].read_bytes())
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    if damage == "truncate":
        data = data[:len(data) - 10]
    elif damage == "header":
        data[:8] = struct.pack("<Q", 10**15)
    else:
        name = next(k for k in header if k != "__metadata__")
        if damage == "offsets":
            header[name]["data_offsets"] = [0, 10**12]
        else:
            header[name]["dtype"] = "OBJECT"
        text = json.dumps(header).encode()
        text += b" " * (n - len(text)) if len(text) <= n else b""
        data = data[:8] + text[:n] + data[8 + n:] if len(text) == n else \
            struct.pack("<Q", len(text)) + text + data[8 + n:]
    path = tmp_path / "d.safetensors"
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError):
        modelfile.read(path)


def test_core_errors_are_the_projects_type():
    with pytest.raises(SDFReconError):
        metrics.evaluate(shapes.reference_mesh("sphere", 8), metrics.Sphere(), samples=0)


# ---------------------------------------------------------------------------------------------
# cancel at scale


@pytest.mark.slow
@pytest.mark.parametrize("method, phase", [("tangent", "cleaning"), ("neural", "sampling")])
def test_a_big_job_stops_within_a_second(method, phase):
    """Neural on 5 M points spent 19 minutes in one uncancellable neighbour query; every
    query now runs in blocks that check for a cancel."""
    import time

    from blender_sdf_recon.core import jobs

    if method == "neural":
        pytest.importorskip("torch")
    n = 1_000_000 if method == "tangent" else 300_000
    p, normals = shapes.sample("torus", n, seed=0)
    settings = core.ReconstructionSettings(method=method, resolution=64)
    job = jobs.start(f"big-{method}", core.reconstruct, p, normals, settings)
    try:
        deadline = time.monotonic() + 120
        while job.progress.snapshot()[1].phase != phase and job.running:
            assert time.monotonic() < deadline, job.progress.snapshot()[1]
            time.sleep(0.01)
        time.sleep(0.3)  # inside the step
        assert job.running, f"finished before it could be cancelled in {phase}"
        t0 = time.monotonic()
        assert job.cancel(timeout=5.0)
        assert time.monotonic() - t0 < 1.0
        assert job.cancelled
    finally:
        job.progress.cancel()
        job.join(30)
        jobs.forget(job)


@pytest.mark.parametrize("block", [1 << 16, 1000])
def test_the_neighbour_query_after_merging_is_the_fresh_one(block, monkeypatch):
    """Cleaning asks its K neighbours again after merging duplicates only for the points the
    merge touched (a 1 M-point scan with 142 duplicates: 2 s instead of 7 s); the neighbour
    sets and distances are those of a fresh query, in one block or in many (the cancellable
    steps)."""
    from blender_sdf_recon.core.cloud import neighbors

    monkeypatch.setattr(clean, "BLOCK", block)

    rng = np.random.default_rng(0)
    p, _ = shapes.sample("torus", 40_000, seed=3)
    dup = rng.choice(len(p), 200, replace=False)
    # and a sparse patch whose K-th distances exceed the ball the merged points are asked with
    # (those rows are asked again whole), duplicated points among them too
    patch = 0.3 * rng.standard_normal((30, 3)) + 3.0
    p = np.vstack([p, p[dup] + 1e-9 * rng.standard_normal((200, 3)), p[dup[:20]], patch,
                   patch[:3]])
    d, idx = neighbors.knn(p, clean.K)
    labels = []
    q, _, merged = clean.merge_duplicates(p, None, 1e-6, d, idx, None, labels)
    assert merged == 223
    d2, i2 = clean.requery_after_merge(q, d, idx, labels[0])
    d3, i3 = neighbors.knn(q, clean.K)
    assert np.array_equal(d2, d3)
    assert (np.sort(i2, axis=1) == np.sort(i3, axis=1)).all()


def test_block_wise_gathers_are_the_plain_ones_and_stop_on_a_cancel():
    """A cancel is checked between the blocks in which big arrays are first written (fresh
    memory cost 1-2.6 s per 192 MB on the test VM, which a cancel waited out)."""
    from blender_sdf_recon.core.cloud import neighbors
    from blender_sdf_recon.core.progress import Cancelled, Progress

    rng = np.random.default_rng(0)
    a = rng.standard_normal((10_000, 4))
    rows = rng.permutation(10_000)[:7_001]
    assert np.array_equal(neighbors.gather(a, rows, block=1000), a[rows])
    assert np.array_equal(neighbors.gather(a[:, 0], rows, block=64), a[rows, 0])
    assert neighbors.touched((5, 3), np.intp).shape == (5, 3)

    class CancelAfter(Progress):
        def __init__(self, checks):
            super().__init__()
            self.checks = checks

        def check(self):
            self.checks -= 1
            if self.checks < 0:
                raise Cancelled()

    for checks in (0, 3, 12):  # in the touch, in the gather after it
        with pytest.raises(Cancelled):
            neighbors.gather(a, rows, CancelAfter(checks), block=1000)
    neighbors.gather(a, rows, CancelAfter(16), block=1000)  # 8 + 8 blocks: checks enough


def test_a_call_that_cannot_check_is_left_at_once_on_a_cancel():
    """progress.cancellable runs a long call that cannot check for a cancel (importing torch,
    a 30 M permutation, a tree build) beside a thread that does: a cancel is raised at once
    and the call finishes unseen; without a cancel its value or its error comes back."""
    import threading
    import time

    from blender_sdf_recon.core.progress import Cancelled, Progress, cancellable

    progress = Progress()
    assert cancellable(progress, sorted, [3, 1, 2], reverse=True) == [3, 2, 1]
    assert cancellable(None, max, 4, 7) == 7
    with pytest.raises(ZeroDivisionError):
        cancellable(progress, lambda: 1 / 0)
    release = threading.Event()
    finished = threading.Event()

    def slow():
        release.wait(10.0)  # releases the GIL, as torch and scipy's tree build do
        finished.set()
        return "late"

    threading.Timer(0.2, progress.cancel).start()
    t0 = time.monotonic()
    with pytest.raises(Cancelled):
        cancellable(progress, slow)
    assert time.monotonic() - t0 < 1.0 and not finished.is_set()
    release.set()
    assert finished.wait(5.0)
    with pytest.raises(Cancelled):  # already cancelled: not even started
        cancellable(progress, pytest.fail, "ran after a cancel")


def test_the_neighbour_query_in_the_trees_order_is_the_plain_one():
    """knn asks the tree in its own leaf order (cache-friendly) and returns rows in the
    points' order: the same as one plain query, in blocks or not."""
    from scipy.spatial import cKDTree

    from blender_sdf_recon.core.cloud import neighbors

    p, _ = shapes.sample("torus", 30_000, seed=1)
    d0, i0 = cKDTree(p).query(p, k=clean.K + 1)
    for block in (1 << 16, 4096):
        tree = neighbors.tree_of(p)
        d, i = neighbors.query(tree, p, k=clean.K + 1, block=block, order=tree.indices)
        assert np.array_equal(d, d0)
        assert (np.sort(i, axis=1) == np.sort(i0, axis=1)).all()
    d, i = neighbors.knn(p, clean.K)
    assert np.array_equal(d, d0[:, 1:])
