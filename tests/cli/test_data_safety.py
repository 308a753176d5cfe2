"""Issue 31, "never lose a user's data": one regression test (or more) per numbered item, the
data-loss ones first. Each runs in seconds: tiny clouds, low resolutions, the tangent method
where the method does not matter."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, write_text

from blender_sdf_recon import cli, core
from blender_sdf_recon.core.data import collection as C
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.io import safeio

TORUS_PTS = ROOT / "data" / "torus.pts"  # 1,500 points with normals, shipped


def run(*args, cwd=ROOT, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "blender_sdf_recon", *map(str, args)],
                          cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, **kw)


def start(*args, cwd=ROOT):
    return subprocess.Popen([sys.executable, "-m", "blender_sdf_recon", *map(str, args)],
                            cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def main(capsys, *args) -> tuple[int, str]:
    """The CLI in this process: (exit code, stderr)."""
    code = cli.main([str(a) for a in args])
    return code, capsys.readouterr().err


def sphere_cloud(n=400, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def debris(folder: Path) -> list[str]:
    """Temporaries, lock files and half-built collections left in ``folder``."""
    return sorted(p.name for p in Path(folder).iterdir()
                  if p.name.endswith((".tmp", ".part", ".lock")))


@pytest.fixture
def cloud_file(tmp_path):
    p, n = sphere_cloud()
    path = tmp_path / "scan.ply"
    core.write_points_ply(path, p, n)
    return path


@pytest.fixture
def sofas(tmp_path):
    """A small generated collection (3 sofas at a coarse grid) and its files' bytes."""
    out = tmp_path / "coll"
    C.generate("sofa", 3, 0, out, resolution=32)
    return out


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# --------------------------------------------------------------------------------------------
# 1. an output that is the same file as an input


@pytest.mark.parametrize("how", ["same", "dot", "symlink", "hardlink"])
def test_output_that_is_the_input_is_refused_before_any_work(cloud_file, capsys, how,
                                                             monkeypatch):
    monkeypatch.chdir(cloud_file.parent)
    before = cloud_file.read_bytes()
    out = {"same": "scan.ply", "dot": "./scan.ply", "symlink": "link.ply",
           "hardlink": "hard.ply"}[how]
    if how == "symlink":
        os.symlink("scan.ply", "link.ply")
    if how == "hardlink":
        os.link("scan.ply", "hard.ply")
    code, err = main(capsys, "reconstruct", "scan.ply", "--method", "tangent", "--resolution",
                     16, "--out", out, "-q")
    assert code == 1 and err.count("\n") == 1
    assert "same file as the input" in err and str(Path(out)) in err and "scan.ply" in err
    assert "--out another name" in err
    assert cloud_file.read_bytes() == before


def test_every_subcommand_refuses_to_write_over_its_input(tmp_path, capsys):
    space = tmp_path / "im.safetensors"
    space.write_bytes(b"not read: refused before")
    code, err = main(capsys, "space", "train-gan", space, "--out", space)
    assert code == 1 and "same file as the IM-NET space" in err
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"x")
    os.symlink(model, tmp_path / "m.ply")
    code, err = main(capsys, "remesh", model, "--out", tmp_path / "m.ply")
    assert code == 1 and "same file as the model file" in err
    assert model.read_bytes() == b"x"


def test_a_folder_of_results_never_writes_over_an_input_inside_it(tmp_path, capsys, space_file):
    out = tmp_path / "steps"
    args = ["space", "interpolate", space_file, "--to", "b", "--steps", 2, "--resolution", 16,
            "--out", out, "-q"]
    assert main(capsys, *args, "--from", "a")[0] == 0
    before = (out / "step_000.ply").read_bytes()
    # an earlier result as the cloud to start from: it would be step_000.ply of this run too
    code, err = main(capsys, *args, "--from", out / "step_000.ply")
    assert code == 1 and "same file as --from" in err
    assert (out / "step_000.ply").read_bytes() == before


# --------------------------------------------------------------------------------------------
# 2. --overwrite builds the new collection beside the old one


def test_a_failed_overwrite_leaves_the_old_collection(tmp_path, sofas, capsys):
    before = snapshot(sofas)
    src = tmp_path / "meshes"
    src.mkdir()
    core.write_mesh(src / "a_good.ply", shapes.reference_mesh("sphere", resolution=16))
    (src / "b_bad.obj").write_text("v 0 0 0\nf 1 2 3\n")  # a face of missing vertices
    code, err = main(capsys, "collection", "import", src, "--out", sofas, "--overwrite", "-q")
    assert code == 1 and "b_bad.obj" in err
    assert snapshot(sofas) == before and len(C.load(sofas)) == 3
    assert debris(tmp_path) == []


def test_an_interrupted_overwrite_leaves_the_old_collection(tmp_path, sofas):
    before = snapshot(sofas)

    class CtrlC(core.Progress):
        def update(self, phase=None, fraction=0.0, detail=None, **losses):
            if detail and "(3 of" in detail:
                raise KeyboardInterrupt
            super().update(phase, fraction, detail, **losses)

    with pytest.raises(KeyboardInterrupt):
        C.generate("chair", 4, 1, sofas, resolution=32, overwrite=True, progress=CtrlC())
    assert snapshot(sofas) == before and C.load(sofas).family == "sofa"
    assert debris(tmp_path) == []
    # and a complete one replaces it
    C.generate("chair", 2, 1, sofas, resolution=32, overwrite=True)
    assert C.load(sofas).family == "chair" and len(C.load(sofas)) == 2
    assert not (sofas / "sofa_0000.ply").exists() and debris(tmp_path) == []


def test_the_collections_own_caches_do_not_block_overwrite(sofas):
    from blender_sdf_recon.core.io import npzcache
    from blender_sdf_recon.core.spaces.imnet import model as imnet
    from blender_sdf_recon.core.spaces.onet import model as onet
    from blender_sdf_recon.core.spaces.sap import model as sapnet

    assert set(C.CACHE_DIRS) == {C.SAMPLES_DIR, onet.SAMPLE_DIR, sapnet.TARGET_DIR,
                                 imnet.VOXEL_DIR}
    coll = C.load(sofas)
    for kind in C.CACHE_DIRS:  # what space train --model deepsdf|onet|sap|imnet leaves
        npzcache.write(coll.cache_target(kind, coll.names[0]), "key", a=np.zeros(3))
        assert (sofas / kind / f"{coll.names[0]}.npz").is_file()
    C.generate("sofa", 2, 5, sofas, resolution=32, overwrite=True)
    assert sorted(p.name for p in sofas.iterdir()) == ["collection.json", "sofa_0000.ply",
                                                       "sofa_0001.ply"]


def test_overwrite_refuses_a_folder_holding_other_files(sofas, capsys):
    (sofas / "notes.txt").write_text("mine")
    code, err = main(capsys, "collection", "generate", "--family", "sofa", "--count", 2,
                     "--resolution", 32, "--out", sofas, "--overwrite", "-q")
    assert code == 1 and "notes.txt" in err and "--overwrite would delete" in err
    assert (sofas / "notes.txt").read_text() == "mine" and len(C.load(sofas)) == 3


# --------------------------------------------------------------------------------------------
# 3. unique temporaries, concurrent writers, the collection lock


def test_a_users_part_file_is_never_touched(tmp_path, capsys):
    own = tmp_path / "m.ply.part"
    own.write_text("my notes")
    (tmp_path / "m.ply.tmp").write_text("mine too")
    code, err = main(capsys, "reconstruct", TORUS_PTS, "--method", "tangent", "--resolution",
                     16, "--out", tmp_path / "m.ply", "-q")
    assert code == 0, err
    assert own.read_text() == "my notes" and (tmp_path / "m.ply.tmp").read_text() == "mine too"
    assert core.read_mesh(tmp_path / "m.ply").num_faces > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply", "m.ply.part", "m.ply.tmp"]


def test_two_concurrent_writers_of_one_output_leave_one_complete_file(tmp_path):
    out = tmp_path / "m.ply"
    for _ in range(3):
        procs = [start("reconstruct", TORUS_PTS, "--method", "tangent", "--resolution", res,
                       "--out", out, "--json", "-q") for res in (24, 40)]
        results = [p.communicate(timeout=120) for p in procs]
        assert [p.returncode for p in procs] == [0, 0], [r[1] for r in results]
        faces = {json.loads(stdout)["faces"] for stdout, _ in results}
        assert len(faces) == 2  # two different outputs...
        assert core.read_mesh(out).num_faces in faces  # ...and the file is one of them, whole
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


def test_two_collection_writers_into_one_folder_cannot_mix(tmp_path):
    out = tmp_path / "coll"
    procs = [start("collection", "generate", "--family", family, "--count", 6, "--resolution",
                   32, "--out", out, "-q") for family in ("sofa", "chair")]
    results = [p.communicate(timeout=120) for p in procs]
    codes = [p.returncode for p in procs]
    assert sorted(codes) == [0, 1], results
    refused = results[codes.index(1)][1]
    assert refused.count("\n") == 1 and str(out) in refused
    assert "being written by process" in refused or "not empty" in refused
    coll = C.load(out)
    family = coll.family
    assert all(name.startswith(family) for name in coll.names) and len(coll) == 6
    for name in coll.names:
        C.checked_sha256(coll, name)
    assert sorted(p.name for p in out.iterdir()) == sorted(["collection.json"] + [
        f"{n}.ply" for n in coll.names])
    assert debris(tmp_path) == []


def test_the_lock_names_the_folder_and_the_process_holding_it(tmp_path, capsys):
    out = tmp_path / "coll"
    with safeio.FolderLock(out, "collection folder"):
        proc = run("collection", "generate", "--family", "sofa", "--count", 2, "--resolution",
                   32, "--out", out, "-q")
    assert proc.returncode == 1
    assert f"being written by process {os.getpid()}" in proc.stderr and str(out) in proc.stderr
    assert not out.exists() and debris(tmp_path) == []


def test_temporaries_of_killed_writers_are_swept_and_live_ones_kept(tmp_path):
    target = tmp_path / "m.ply"
    prefix = safeio.temp_prefix(target.name, tmp_path)
    dead = tmp_path / f"{prefix}abcd1234.tmp"
    dead.write_bytes(b"half")
    os.utime(dead, (time.time() - 3600, time.time() - 3600))
    young = tmp_path / f"{prefix}efgh5678.tmp"
    young.write_bytes(b"just started")
    held = tmp_path / f"{prefix}ijkl9012.tmp"
    held.write_bytes(b"being written")
    os.utime(held, (time.time() - 3600, time.time() - 3600))
    look_alike = tmp_path / ".m.ply.abcd1234.tmp"  # a user's: no tag of ours
    look_alike.write_bytes(b"mine")
    os.utime(look_alike, (time.time() - 3600, time.time() - 3600))
    import fcntl

    with open(held, "rb") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert safeio.sweep(tmp_path) == [dead.name]
    assert young.exists() and held.exists() and look_alike.exists() and not dead.exists()


def test_the_temporary_is_private_while_written_and_the_output_keeps_its_mode(tmp_path):
    out = tmp_path / "m.obj"
    out.write_text("old")
    os.chmod(out, 0o640)
    mesh = shapes.reference_mesh("sphere", resolution=8)
    core.write_mesh(out, mesh)
    assert out.stat().st_mode & 0o777 == 0o640 and core.read_mesh(out).num_faces > 0


# --------------------------------------------------------------------------------------------
# 4. SIGTERM and SIGHUP


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_real_signal_to_a_running_reconstruction(tmp_path, sig, code):
    out = tmp_path / "m.ply"
    assert run("reconstruct", TORUS_PTS, "--method", "tangent", "--resolution", 16, "--out",
               out, "-q").returncode == 0
    before = out.read_bytes()
    proc = start("reconstruct", TORUS_PTS, "--method", "tangent", "--resolution", 384,
                 "--no-adaptive", "--out", out, "-q")  # about 15 s of work
    time.sleep(2.0)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == code, stderr
    assert stderr.count("\n") == 1 and stderr.startswith(f"error: terminated by {sig.name}")
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


def test_sigterm_during_collection_overwrite_leaves_the_old_collection(tmp_path, sofas):
    before = snapshot(sofas)
    proc = start("collection", "generate", "--family", "airplane", "--count", 200,
                 "--resolution", 64, "--out", sofas, "--overwrite")
    line = proc.stderr.readline()  # the first progress line: it is generating
    assert "generating" in line, line
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 143
    assert [ln for ln in stderr.splitlines() if ln.startswith("error:")] == [
        "error: terminated by SIGTERM; no output was left half-written"]
    assert snapshot(sofas) == before and debris(tmp_path) == []
    # a rerun with --overwrite is accepted
    assert run("collection", "generate", "--family", "airplane", "--count", 2, "--resolution",
               32, "--out", sofas, "--overwrite", "-q").returncode == 0
    assert C.load(sofas).family == "airplane"


def test_sigkill_debris_of_a_collection_is_cleared_by_the_next_run(tmp_path, sofas):
    # what a SIGKILL mid-build leaves: a half-built folder beside the collection, a lock file
    half = tmp_path / ".coll.build-abcd1234.tmp"
    half.mkdir()
    (half / "airplane_0000.ply").write_bytes(b"half")
    (tmp_path / ".coll.lock").write_text("12345\n")
    before = snapshot(sofas)
    C.generate("sofa", 2, 9, sofas, resolution=32, overwrite=True)
    assert snapshot(sofas) != before and len(C.load(sofas)) == 2
    assert debris(tmp_path) == []


def test_the_swap_without_an_atomic_exchange_and_its_repair(tmp_path, sofas, monkeypatch):
    """Where renameat2 is missing (macOS, Windows, old kernels) the swap is two renames; a run
    killed between them leaves the old collection under a hidden name, which the next run
    puts back before it starts."""
    assert C._exchange(tmp_path / "nothing-a", tmp_path / "nothing-b") is False
    monkeypatch.setattr(C, "_exchange", lambda a, b: False)
    C.generate("chair", 2, 1, sofas, resolution=32, overwrite=True)
    assert C.load(sofas).family == "chair" and debris(tmp_path) == []
    before = snapshot(sofas)
    hidden = tmp_path / ".coll.old-abcd1234.tmp"
    sofas.rename(hidden)  # killed between the two renames
    with pytest.raises(core.SDFReconError, match="not empty"):
        C.generate("sofa", 2, 1, sofas, resolution=32)  # put back, then refused: it is there
    assert snapshot(sofas) == before and debris(tmp_path) == []


# --------------------------------------------------------------------------------------------
# 5. folders of results: a manifest, stale results removed, evaluate-set reads it


def test_interpolation_into_a_folder_of_more_steps_leaves_only_this_runs(tmp_path, capsys,
                                                                        space_file):
    out = tmp_path / "steps"
    args = ["space", "interpolate", space_file, "--from", "a", "--to", "b", "--resolution",
            16, "--out", out, "-q"]
    assert main(capsys, *args, "--steps", 5)[0] == 0
    assert len(list(out.glob("step_*.ply"))) == 5
    (out / "README.txt").write_text("my notes")
    assert main(capsys, *args, "--steps", 2)[0] == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "README.txt", "interpolation.json", "outputs.json", "step_000.ply", "step_001.ply"]
    assert safeio.read_outputs(out) == ["interpolation.json", "step_000.ply", "step_001.ply"]
    # a result file nobody recorded is refused, not overwritten or scored
    (out / "step_007.ply").write_bytes(b"someone's")
    code, err = main(capsys, *args, "--steps", 2)
    assert code == 1 and "step_007.ply" in err and "Move them away" in err
    assert (out / "step_007.ply").read_bytes() == b"someone's"


def test_a_shape_that_comes_out_empty_leaves_no_older_file(tmp_path):
    """space generate's case, through the folder it uses: the first run wrote 5 shapes, the
    second 5 too, but shapes 1 and 3 had no surface; evaluate-set scores what it wrote."""
    from blender_sdf_recon.core.eval import setmetrics

    out = tmp_path / "gen"
    mesh = shapes.reference_mesh("sphere", resolution=8)
    for written in (range(5), (0, 2, 4)):
        folder = safeio.OutputFolder(out, "space generate", r"^shape_\d{3,}\.ply$",
                                     "generation.json")
        for i in written:
            core.write_mesh(folder.path(f"shape_{i:03d}.ply"), mesh)
        safeio.write_json(folder.path("generation.json"), {"shapes": []})
        folder.finish()
    assert sorted(p.name for p in out.glob("shape_*")) == [
        "shape_000.ply", "shape_002.ply", "shape_004.ply"]
    assert [f.name for f in setmetrics.mesh_files(out)] == [
        "shape_000.ply", "shape_002.ply", "shape_004.ply"]


def test_evaluate_set_refuses_a_folder_whose_run_did_not_finish(tmp_path, capsys):
    out = tmp_path / "gen"
    folder = safeio.OutputFolder(out, "space generate", r"^shape_\d{3,}\.ply$")
    core.write_mesh(folder.path("shape_000.ply"), shapes.reference_mesh("sphere", resolution=8))
    # killed here: the manifest says so
    code, err = main(capsys, "evaluate-set", out, "--reference", out)
    assert code == 1 and "did not finish" in err and "run it again" in err


def test_a_folder_written_by_an_older_version_is_cleaned_by_its_summary(tmp_path):
    out = tmp_path / "gen"
    out.mkdir()
    for i in range(3):
        (out / f"shape_{i:03d}.ply").write_bytes(b"old")
    (out / "generation.json").write_text(json.dumps(
        {"shapes": [{"file": str(out / f"shape_{i:03d}.ply")} for i in range(3)]}))
    folder = safeio.OutputFolder(out, "space generate", r"^shape_\d{3,}\.ply$",
                                 "generation.json")
    core.write_mesh(folder.path("shape_000.ply"), shapes.reference_mesh("sphere", resolution=8))
    safeio.write_json(folder.path("generation.json"), {})
    folder.finish()
    assert sorted(p.name for p in out.iterdir()) == ["generation.json", "outputs.json",
                                                     "shape_000.ply"]


# --------------------------------------------------------------------------------------------
# 6. names that cannot be created fail before the work


def test_a_name_of_250_to_255_bytes_works_and_a_longer_one_fails_at_once(tmp_path, capsys):
    limit = safeio.name_max(tmp_path)
    for length in (251, limit):
        out = tmp_path / ("n" * (length - 4) + ".ply")
        code, err = main(capsys, "reconstruct", TORUS_PTS, "--method", "tangent",
                         "--resolution", 16, "--out", out, "-q")
        assert code == 0, err
        assert core.read_mesh(out).num_faces > 0
        out.unlink()
    too_long = tmp_path / ("n" * (limit - 3) + ".ply")
    t0 = time.perf_counter()
    code, err = main(capsys, "reconstruct", TORUS_PTS, "--method", "neural", "--out",
                     too_long, "-q")
    assert code == 1 and f"more than the {limit}" in err and "shorter" in err
    assert time.perf_counter() - t0 < 2.0  # before reading, let alone training
    assert list(tmp_path.iterdir()) == []


def test_space_train_checks_its_output_name_before_training(tmp_path, capsys, sofas):
    limit = safeio.name_max(tmp_path)
    code, err = main(capsys, "space", "train", sofas, "--out",
                     tmp_path / ("s" * limit + ".safetensors"), "--epochs", 1, "-q")
    assert code == 1 and "bytes long" in err
    assert not (sofas / "samples").exists()  # not a sample was drawn
    folder = tmp_path / "longest"
    folder.mkdir()
    out = safeio.check_writable(folder / ("s" * (limit - 12) + ".safetensors"))
    assert not out.exists() and list(folder.iterdir()) == []  # tried, then removed


# --------------------------------------------------------------------------------------------
# 7. normals with random signs


def test_random_sign_normals_are_estimated_and_the_sphere_comes_back_closed(capsys, tmp_path):
    p, n = sphere_cloud(600)
    rng = np.random.default_rng(1)
    bad = n * np.where(rng.random(len(p)) < 0.5, -1.0, 1.0)[:, None]
    path = tmp_path / "unoriented.pts"
    core.write_points_text(path, p, bad)
    code = cli.main(["reconstruct", str(path), "--method", "tangent", "--resolution", "32",
                     "--out", str(tmp_path / "s.ply"), "--json", "-q"])
    captured = capsys.readouterr()
    assert code == 0
    summary = json.loads(captured.out)
    assert summary["normals"]["mode"] == "estimate"
    assert summary["normals"]["inconsistent_given"] > 0.4
    assert summary["normals"]["fallback_from"] == "given"
    assert any("estimated from the positions" in w for w in summary["warnings"])
    assert "warning:" in captured.err and "estimated from the positions" in captured.err
    mesh = core.read_mesh(tmp_path / "s.ply")
    assert mesh.is_closed() and mesh.component_count() == 1
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(r.mean() - 1.0) < 0.02


def test_a_tenth_of_flipped_normals_is_repaired_automatically():
    p, n = sphere_cloud(600)
    flip = np.random.default_rng(2).random(len(p)) < 0.1
    bad = n.copy()
    bad[flip] *= -1
    result = core.reconstruct(p, bad, core.ReconstructionSettings(method="tangent",
                                                                   resolution=32))
    report = result.stats["normals"]
    assert report["mode"] == "repair" and report["automatic"]
    assert report["flipped"] == flip.sum() and report["inconsistent_after"] < 0.01
    assert any("repaired automatically" in w for w in result.warnings)
    assert result.mesh.is_closed() and result.mesh.component_count() == 1


def test_clean_normals_are_used_as_given_without_a_word(shared_data):
    for name in ("bunny-500.pts", "sphere.pts"):
        cloud = core.read_points(shared_data(name))
        result = core.reconstruct(cloud.points, cloud.normals,
                                  core.ReconstructionSettings(method="tangent", resolution=32))
        assert result.stats["normals"]["mode"] == "given", name
        assert result.warnings == []


def test_repair_that_leaves_them_inconsistent_falls_back_to_estimation():
    p, n = sphere_cloud(600)
    bad = n * np.where(np.random.default_rng(3).random(len(p)) < 0.5, -1.0, 1.0)[:, None]
    result = core.reconstruct(p, bad, core.ReconstructionSettings(
        method="tangent", resolution=32, normals="repair"))
    report = result.stats["normals"]
    assert report["mode"] == "estimate" and report["fallback_from"] == "repair"
    assert report["inconsistent_repaired"] > 0.08
    assert result.mesh.is_closed() and result.mesh.component_count() == 1


@pytest.mark.blender
def test_blender_reconstruction_checks_the_normals_too(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects

    p, n = sphere_cloud(600)
    bad = n * np.where(np.random.default_rng(4).random(len(p)) < 0.5, -1.0, 1.0)[:, None]
    obj = objects.create_points_object("unoriented", p, bad)
    bpy.context.scene.sdf_recon.points_object = obj
    bpy.context.scene.sdf_recon.method = "tangent"
    bpy.context.scene.sdf_recon.resolution = 32
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.data.objects["unoriented_tangent"]
    record = json.loads(result["sdf_recon"])
    assert record["stats"]["normals"]["mode"] == "estimate"
    assert "estimated from the positions" in record["stats"]["normals"]["warning"]
    verts = np.empty(3 * len(result.data.vertices))
    result.data.vertices.foreach_get("co", verts)
    assert abs(np.linalg.norm(verts.reshape(-1, 3), axis=1).mean() - 1.0) < 0.02


# --------------------------------------------------------------------------------------------
# 8. absurd bounds, options ignored beside --load-model, Leica counts


@pytest.fixture
def decoder_file(tmp_path):
    """A tiny decoder file (untrained) with the bounds its points would give."""
    pytest.importorskip("torch")
    from blender_sdf_recon.core import settings
    from blender_sdf_recon.core.fields import neural

    def save(bounds, name="m.safetensors"):
        ns = settings.neural_preset("fast", hidden_dim=16, num_layers=3)
        trained = neural.Trained(neural.build_decoder(ns), np.zeros(3), 1.0, ns, bounds)
        return neural.save(trained, tmp_path / name)

    return save


def test_remesh_refuses_a_decoder_whose_bounds_are_absurd(decoder_file, tmp_path, capsys):
    good = decoder_file((-0.5 * np.ones(3), 0.5 * np.ones(3)), "good.safetensors")
    code, err = main(capsys, "remesh", good, "--resolution", 16, "--out", tmp_path / "a.ply")
    assert code in (0, 1) and "bounds" not in err  # an untrained decoder may have no surface
    bad = decoder_file((-1e30 * np.ones(3), 1e30 * np.ones(3)), "bad.safetensors")
    code, err = main(capsys, "remesh", bad, "--resolution", 16, "--out", tmp_path / "b.ply",
                     "-q")
    assert code == 1 and err.count("\n") == 1
    assert "bad.safetensors" in err and "bounds" in err and "1e+30" in err
    assert not (tmp_path / "b.ply").exists()


@pytest.mark.parametrize("option", [["--hidden-dim", "64"], ["--epochs", "5"],
                                    ["--preset", "reference"], ["--lr", "0.1"]])
def test_training_options_beside_load_model_are_refused_by_name(capsys, tmp_path, option):
    code, err = main(capsys, "reconstruct", TORUS_PTS, "--method", "neural", "--load-model",
                     tmp_path / "m.safetensors", *option, "--out", tmp_path / "o.ply")
    assert code == 1 and option[0] in err and "--load-model" in err
    assert not (tmp_path / "o.ply").exists()


def test_a_leica_count_line_that_disagrees_is_a_warning_naming_both_counts(tmp_path, capsys):
    p, _ = sphere_cloud(300)
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f} -1200 10 20 30\n" for x, y, z in p)
    path = write_text(tmp_path, "scan.pts", "# Leica\n99999\n" + body)
    cloud = core.read_points(path, require_normals=False)
    assert len(cloud) == 300
    assert cloud.warnings == ["scan.pts, line 2: the count line says 99,999 points but the file "
                              "holds 300; the 300 present were read (check the export if "
                              "points are missing)."]
    code, err = main(capsys, "reconstruct", path, "--estimate-normals", "--method", "tangent",
                     "--resolution", 16, "--out", tmp_path / "o.ply", "-q")
    assert code == 0 and "warning: scan.pts, line 2: the count line says 99,999" in err
    right = write_text(tmp_path, "ok.pts", "300\n" + body)
    assert core.read_points(right, require_normals=False).warnings == []


# --------------------------------------------------------------------------------------------
# 9. memory bounds of the metrics and of a huge binary "text" file


@pytest.mark.parametrize("args, fragment", [
    (["--samples", "1000000000"], "--samples 1,000,000,000"),
    (["--emd-samples", "100000000", "--samples", "100000000"], "EMD matrix"),
])
def test_evaluate_refuses_sample_counts_that_do_not_fit(tmp_path, capsys, args, fragment):
    mesh = tmp_path / "m.ply"
    core.write_mesh(mesh, shapes.reference_mesh("sphere", resolution=8))
    t0 = time.perf_counter()
    code, err = main(capsys, "evaluate", mesh, "--gt", "sphere", *args)
    assert code == 1 and fragment in err and "needs about" in err and "limit" in err
    assert time.perf_counter() - t0 < 2.0


def test_evaluate_set_refuses_sample_counts_that_do_not_fit(tmp_path, capsys):
    mesh = shapes.reference_mesh("sphere", resolution=8)
    for i in range(2):
        core.write_mesh(tmp_path / f"s{i}.ply", mesh)
    code, err = main(capsys, "evaluate-set", tmp_path, "--reference", tmp_path, "--samples",
                     1_000_000_000)
    assert code == 1 and "--samples 1,000,000,000 on each of 4 shapes" in err
    assert "needs about" in err and "--max-memory-gb" in err


def _read_capped(path, memory_gb=1.0):
    """read_points in a fresh process with its data segment capped: an unbounded read is a
    MemoryError there, not a slow machine."""
    code = ("import resource, sys\n"
            "from blender_sdf_recon import core\n"
            f"resource.setrlimit(resource.RLIMIT_DATA, ({int(memory_gb * 2**30)}, "
            "resource.RLIM_INFINITY))\n"
            "try:\n"
            f"    core.read_points({str(path)!r})\n"
            "except core.InputFileError as exc:\n"
            "    print(exc)\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_a_4_gib_file_of_nul_bytes_is_refused_at_once(tmp_path):
    path = tmp_path / "zeros.pts"
    with open(path, "wb") as fh:
        fh.truncate(4 << 30)  # sparse: 4 GiB of NUL bytes, no newline
    t0 = time.perf_counter()
    proc = _read_capped(path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "binary file" in proc.stdout and "NUL" in proc.stdout
    assert time.perf_counter() - t0 < 20


def test_a_huge_line_without_a_newline_is_refused_in_bounded_memory(tmp_path):
    path = tmp_path / "one_line.pts"
    with open(path, "wb") as fh:
        block = b"1 " * (1 << 19)
        for _ in range(256):  # 256 MB, one line
            fh.write(block)
    proc = _read_capped(path, memory_gb=0.75)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "longer than 1 MB" in proc.stdout and "line 1" in proc.stdout


# --------------------------------------------------------------------------------------------
# 10. internal errors that get their own sentence


def test_space_files_whose_shapes_overflow_are_refused_with_a_sentence(tmp_path, capsys,
                                                                       space_file):
    import struct

    raw = space_file.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    name = next(k for k in header if k != "__metadata__")
    cases = {"wraps": [2**61, 8], "overflows": [2**62, 2**62, 2**62], "negative": [-1, 4],
             "huge": [10**30]}
    for label, shape in cases.items():
        bad = dict(header)
        bad[name] = dict(header[name], shape=shape)
        text = json.dumps(bad).encode()
        text += b" " * (-len(text) % 8)
        path = tmp_path / f"{label}.safetensors"
        path.write_bytes(struct.pack("<Q", len(text)) + text + raw[8 + n:])
        for command in (["space", "info", path], ["space", "interpolate", path, "--from", "a",
                                                  "--to", "b", "--out", tmp_path / "o"]):
            code, err = main(capsys, *command)
            assert code == 1 and err.count("\n") == 1, (label, err)
            assert "internal error" not in err and f"{label}.safetensors" in err, err


@pytest.mark.parametrize("args, fragment", [
    (["remesh", "MODEL", "--resolution", "0", "--out", "o.ply"], "--resolution is 0"),
    (["space", "generate", "SPACE", "--seed", "-1", "--out", "g"], "--seed is -1"),
    (["compare-spaces", "COLL", "--resolution", "0", "--out", "r"], "--resolution is 0"),
    (["compare-spaces", "COLL", "--samples", "0", "--out", "r"], "--samples is 0"),
    (["compare-spaces", "COLL", "--points", "0", "--out", "r"], "--points is 0"),
    (["compare-spaces", "COLL", "--iterations", "0", "--out", "r"], "--iterations is 0"),
    (["compare-spaces", "COLL", "--emd-samples", "-1", "--out", "r"], "--emd-samples is -1"),
    (["compare-spaces", "COLL", "--shapes", "0", "--out", "r"], "--shapes is 0"),
    (["compare-spaces", "COLL", "--preset", "bogus", "--out", "r"], "bogus"),
])
def test_bad_options_get_their_own_sentence_before_any_work(tmp_path, capsys, sofas,
                                                            monkeypatch, args, fragment):
    monkeypatch.chdir(tmp_path)
    Path("MODEL").write_bytes(b"x")
    Path("SPACE").write_bytes(b"x")
    args = [str(sofas) if a == "COLL" else a for a in args]
    t0 = time.perf_counter()
    code, err = main(capsys, *args, *(["--no-figure"] if args[0] == "compare-spaces" else []))
    assert code == 1 and err.count("\n") == 1 and fragment in err, err
    assert "internal error" not in err
    assert time.perf_counter() - t0 < 5  # no training, no sampling
    assert not (sofas / "samples").exists() and not Path("r", "models").exists()


# --------------------------------------------------------------------------------------------
# 11. messages


def test_a_fifo_or_a_device_given_as_a_model_or_space_file_says_what_it_is(tmp_path, capsys):
    fifo = tmp_path / "pipe.safetensors"
    os.mkfifo(fifo)
    for command in (["remesh", fifo, "--out", tmp_path / "o.ply"], ["space", "info", fifo],
                    ["remesh", "/dev/zero", "--out", tmp_path / "o.ply"]):
        code, err = main(capsys, *command)
        assert code == 1 and ("named pipe (FIFO)" in err or "a device" in err), err
        assert "not found" not in err


def test_a_folder_given_as_input_says_it_is_a_folder(tmp_path, capsys):
    (tmp_path / "scans").mkdir()
    code, err = main(capsys, "reconstruct", tmp_path / "scans", "--out", tmp_path / "o.ply")
    assert code == 1 and "is a folder" in err and "unsupported" not in err


def test_messages_name_the_flags_not_python_arguments(sofas, capsys):
    code, err = main(capsys, "collection", "generate", "--family", "sofa", "--count", 2,
                     "--out", sofas)
    assert code == 1 and "--overwrite" in err and "overwrite=True" not in err
    code, err = main(capsys, "space", "train", sofas.parent, "--out", sofas.parent / "s.pt")
    assert code == 1 and "'collection generate'" in err and "generate()" not in err


def test_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    out = tmp_path / "m.ply"
    out.write_bytes(b"old mesh")

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(safeio.os, "fsync", full)
    with pytest.raises(core.SDFReconError, match="disk is full") as info:
        core.write_mesh(out, shapes.reference_mesh("sphere", resolution=8))
    assert str(out) in str(info.value)
    assert out.read_bytes() == b"old mesh" and sorted(os.listdir(tmp_path)) == ["m.ply"]


def test_utf16_text_is_read_like_utf8(tmp_path):
    p, n = sphere_cloud(50)
    plain = tmp_path / "plain.pts"
    core.write_points_text(plain, p, n)
    text = plain.read_text()
    for encoding in ("utf-16", "utf-16-le", "utf-16-be"):
        path = tmp_path / f"{encoding}.pts"
        bom = {"utf-16": b"", "utf-16-le": b"\xff\xfe", "utf-16-be": b"\xfe\xff"}[encoding]
        path.write_bytes(bom + text.replace("\n", "\r\n").encode(encoding))
        cloud = core.read_points(path)
        np.testing.assert_allclose(cloud.points, p)
        np.testing.assert_allclose(cloud.normals, n, atol=1e-8)
    lines = text.splitlines()
    lines[3] = "0 0 q 0 0 1"
    bad = tmp_path / "bad.pts"
    bad.write_bytes("\r\n".join(lines).encode("utf-16"))
    with pytest.raises(core.InputFileError) as info:
        core.read_points(bad)
    assert info.value.line == 4 and "'q'" in str(info.value)
    no_bom = tmp_path / "nobom.pts"
    no_bom.write_bytes(text.encode("utf-16-le"))
    with pytest.raises(core.InputFileError, match="UTF-16.*iconv"):
        core.read_points(no_bom)


def test_collection_import_skips_dot_files_and_keeps_unicode_names(tmp_path):
    import unicodedata

    src = tmp_path / "meshes"
    src.mkdir()
    mesh = shapes.reference_mesh("sphere", resolution=16)
    core.write_mesh(src / "chair.ply", mesh)
    core.write_mesh(src / unicodedata.normalize("NFD", "ü.ply"), mesh)  # as macOS stores it
    core.write_mesh(src / "椅子.ply", mesh)
    (src / "._chair.ply").write_bytes(b"\x00\x05\x16\x07AppleDouble")  # macOS metadata
    (src / ".hidden.obj").write_text("not a mesh")
    coll = C.import_folder(src, tmp_path / "coll", test_fraction=0.0)
    assert sorted(coll.names) == sorted(["chair", "ü", "椅子"])
    again = C.load(tmp_path / "coll")
    assert (tmp_path / "coll" / "椅子.ply").is_file() and "ü" in again.names


@pytest.fixture
def read_only(tmp_path):
    """``read_only(folder)``: the folder on read-only storage (a read-only bind mount where
    this runs as root, which writes through permission bits; else the bits)."""
    mounts = []

    def make(folder: Path) -> Path:
        if os.geteuid() != 0:
            for p in [folder, *folder.rglob("*")]:
                os.chmod(p, 0o555 if p.is_dir() else 0o444)
            return folder
        view = tmp_path / f"{folder.name}.ro"
        view.mkdir()
        for args in (["mount", "--bind", folder, view],
                     ["mount", "-o", "remount,ro,bind", view]):
            if subprocess.run(args, capture_output=True).returncode:
                pytest.skip("cannot make a read-only mount here")
            mounts.append(view)
        return view

    yield make
    for view in dict.fromkeys(reversed(mounts)):
        subprocess.run(["umount", view], capture_output=True)


def test_a_collection_on_read_only_storage_can_still_be_trained_on(tmp_path, sofas, read_only,
                                                                   monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("SDF_RECON_CACHE", str(cache))
    coll = C.load(read_only(sofas))
    with pytest.raises(OSError):
        (coll.root / "probe").write_text("x")  # it really is read-only
    xyz, sdf = C.samples(coll, coll.names[0], count=2000)
    where = coll.sample_path(coll.names[0])
    assert cache in where.parents and where.is_file()
    again = C.samples(coll, coll.names[0], count=2000)  # read back from the cache
    np.testing.assert_array_equal(again[1], sdf)
    assert not (sofas / "samples").exists()


def test_a_collection_that_cannot_be_cached_anywhere_says_so(tmp_path, sofas, monkeypatch):
    monkeypatch.setattr(C, "_can_write", lambda folder: False)
    coll = C.load(sofas)
    with pytest.raises(core.SDFReconError, match="cannot be written.*SDF_RECON_CACHE"):
        C.samples(coll, coll.names[0], count=100)


# --------------------------------------------------------------------------------------------
# fixtures that need torch


@pytest.fixture(scope="module")
def space_file(tmp_path_factory):
    """A tiny DeepSDF space of two shapes named a and b (a few epochs: only its files and
    interface matter here)."""
    pytest.importorskip("torch")
    import torch

    from blender_sdf_recon.core.spaces.deepsdf import model as A

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        samples = [A.samples_from_sdf(shapes.sphere(radius=r), 2000, seed=i)
                   for i, r in enumerate((0.4, 0.7))]
        settings = A.deepsdf_preset("custom", latent_dim=8, hidden_dim=32, num_layers=3,
                                    skip_layer=0, epochs=3, shapes_per_batch=2,
                                    samples_per_shape=256, threads=1)
        space = A.train_space(samples, ["a", "b"], settings)
        path = tmp_path_factory.mktemp("space") / "tiny.safetensors"
        space.save(path)
    finally:
        torch.set_num_threads(threads)
    return path


def test_signal_handlers_restore_what_was_there(capsys):
    before = signal.getsignal(signal.SIGTERM)
    restore = safeio.install_signal_handlers()
    assert signal.getsignal(signal.SIGTERM) is not before
    restore()
    assert signal.getsignal(signal.SIGTERM) is before
    outcome = []
    thread = threading.Thread(target=lambda: outcome.append(safeio.install_signal_handlers()))
    thread.start()
    thread.join()
    outcome[0]()  # outside the main thread: nothing installed, nothing to restore
    assert signal.getsignal(signal.SIGTERM) is before
