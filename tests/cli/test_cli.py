"""The headless entry point as a user runs it: a separate process, exit codes, files."""

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from conftest import ROOT, write_text

from blender_sdf_recon import core


def run(*args, cwd=ROOT, timeout=600):
    return subprocess.run([sys.executable, "-m", "blender_sdf_recon", *map(str, args)],
                          cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_reconstruct_writes_a_mesh(shared_data, tmp_path, suffix):
    out = tmp_path / f"bunny{suffix}"
    proc = run("reconstruct", shared_data("bunny-1000.pts"), "--method", "tangent",
               "--resolution", 64, "--out", out)
    assert proc.returncode == 0, proc.stderr
    mesh = core.read_mesh(out)
    assert mesh.num_faces > 1000 and mesh.is_closed()
    assert "faces" in proc.stdout


def test_json_summary_and_quiet(shared_data, tmp_path):
    out = tmp_path / "s.ply"
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", out, "--json", "-q",
               "--resolution", 48, "--cutoff", 3)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["faces"] > 0 and "total" in summary["timings"]
    assert proc.stderr == ""


def test_help_documents_every_setting():
    proc = run("reconstruct", "--help")
    assert proc.returncode == 0
    from blender_sdf_recon.core import settings as S

    for cls in [S.ReconstructionSettings, *S.GROUPS.values()]:
        for f, meta in S.iter_fields(cls):
            flag = meta.get("cli") or "--" + f.name.replace("_", "-")
            assert flag in proc.stdout, flag


@pytest.mark.parametrize("content, fragment", [
    ("0 0 0\n1 0 0\n0 1 0\n0 0 1\n", "no normals"),
    ("0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 q 0 1 0\n0 0 1 0 0 1\n", "line 3"),
])
def test_bad_input_is_one_line_and_nonzero(tmp_path, content, fragment):
    src = write_text(tmp_path, "bad.pts", content)
    proc = run("reconstruct", src, "--out", tmp_path / "x.ply")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0]
    assert not (tmp_path / "x.ply").exists()


def test_evaluating_a_mesh_without_area_is_one_line(tmp_path, shared_data):
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # one degenerate triangle
    proc = run("evaluate", flat, "--gt", shared_data("bunny_gt.ply"))
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "zero area" in lines[0] and "reconstruction" in lines[0]


def test_bad_options(tmp_path, shared_data):
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", tmp_path / "x.stl")
    assert proc.returncode == 1 and ".ply or .obj" in proc.stderr
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", tmp_path / "x.ply",
               "--resolution", 1)
    assert proc.returncode == 1 and "resolution" in proc.stderr
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", tmp_path / "x.ply",
               "--method", "magic")
    assert proc.returncode == 2


def test_blend_output(shared_data, tmp_path):
    blend = tmp_path / "scene.blend"
    proc = run("reconstruct", shared_data("sphere.pts"), "--out", tmp_path / "s.ply",
               "--resolution", 32, "--blend", blend, "-q")
    assert proc.returncode == 0, proc.stderr
    assert blend.exists() and blend.stat().st_size > 10_000


def test_core_never_imports_bpy():
    code = ("import sys; import blender_sdf_recon.core as c; import blender_sdf_recon.cli; "
            "import blender_sdf_recon.core.meshing.extract, blender_sdf_recon.core.eval.metrics; "
            "print('bpy' in sys.modules, 'torch' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout.split() == ["False", "False"], proc.stderr


def _blender_command(tmp_path):
    """(command prefix, folder visible to it): ``blender`` on PATH, else the real Blender of the
    real-window chroot (which sees the host's /tmp), else None."""
    if shutil.which("blender"):
        return ["blender"], tmp_path
    listing = ROOT / ".venv" / "real_blender.txt"
    root = Path(listing.read_text().strip()) if listing.exists() else None
    if root is None or not (root / "usr" / "bin" / "blender").exists() or os.geteuid() != 0:
        return None, None
    work = Path(tempfile.mkdtemp(prefix="sdf_cli_blender_", dir="/tmp"))
    shutil.copytree(ROOT / "blender_sdf_recon", work / "blender_sdf_recon",
                    ignore=shutil.ignore_patterns("__pycache__"))
    return ["chroot", str(root), "env", "HOME=/tmp", "blender"], work


@pytest.mark.slow
def test_real_blender_background(shared_data, tmp_path):
    """The README's ``blender --background --python <addon>/cli.py -- reconstruct …``, in a real
    Blender (Debian's 4.3 in the real-window chroot when no ``blender`` is on PATH)."""
    blender, work = _blender_command(tmp_path)
    if blender is None:
        if os.environ.get("SDF_RECON_REQUIRE_MATRIX") == "1":
            pytest.fail("no real Blender: run ./scripts/setup.sh --tests (as root)")
        pytest.skip("no blender binary on PATH and no real-window chroot")
    out = work / "b.ply"
    pts = work / "bunny-1000.pts"
    shutil.copy(shared_data("bunny-1000.pts"), pts)
    cli = work / "blender_sdf_recon" / "cli.py" if work != tmp_path else \
        Path(ROOT, "blender_sdf_recon", "cli.py")
    proc = subprocess.run([*blender, "--background", "--factory-startup", "--python-exit-code",
                           "1", "--python", str(cli), "--", "reconstruct", str(pts), "--out",
                           str(out), "--resolution", "64"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert core.read_mesh(out).num_faces > 1000
    # a bad input is the same one line and exit code as from python -m
    proc = subprocess.run([*blender, "--background", "--factory-startup", "--python-exit-code",
                           "1", "--python", str(cli), "--", "reconstruct", str(work / "none.pts"),
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and "error: " in proc.stderr + proc.stdout


@pytest.mark.parametrize("given, expect", [(None, "0"), ("1", "1")])
def test_the_command_line_turns_numpy_huge_page_advice_off_unless_told(given, expect):
    # numpy's madvise(MADV_HUGEPAGE) on large arrays stalled 1 M-point runs by about 8 s on
    # Linux's "madvise" defrag; the variable must be set before numpy is first imported
    code = ("import os, runpy, sys\nsys.argv = ['blender_sdf_recon', '--help']\n"
            "try:\n    runpy.run_module('blender_sdf_recon', run_name='__main__')\n"
            "except SystemExit:\n    pass\n"
            "try:\n    import numpy._core.multiarray as m\n"
            "except ImportError:\n    import numpy.core.multiarray as m\n"
            "print(os.environ.get('NUMPY_MADVISE_HUGEPAGE'), m._set_madvise_hugepage(False))")
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if given is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = given
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=ROOT, check=True).stdout.splitlines()[-1]
    # _set_madvise_hugepage returns the setting it replaces: what numpy took from the variable
    assert out == f"{expect} {expect == '1'}"


def _error_lines(text: str) -> list[str]:
    import re

    return [line for line in text.splitlines() if re.search(r"\bError\b|Traceback", line)]


def test_a_small_demo_prints_no_error_that_is_not_one(tmp_path):
    """The first headless render makes Blender's EGL backend print 'EGL Error (0x3009):
    EGL_BAD_MATCH' three times on a machine without a GPU, though the render works."""
    proc = run("demo", "--methods", "tangent", "--inputs", ROOT / "data" / "torus.pts",
               "--resolution", 40, "--cell-size", 64, "--out", tmp_path / "demo", timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "demo" / "comparison.png").stat().st_size > 2000
    assert not _error_lines(proc.stderr), _error_lines(proc.stderr)


@pytest.mark.slow
def test_the_readme_demo_is_quiet(tmp_path):
    """The README's first command, as a newcomer runs it: its stderr has no 'Error' line."""
    proc = run("demo", "--out", tmp_path / "demo", timeout=1200)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not _error_lines(proc.stderr), _error_lines(proc.stderr)
    assert (tmp_path / "demo" / "comparison.md").is_file()


def test_collection_generate_takes_a_validation_fraction(tmp_path, capsys):
    from blender_sdf_recon import cli as cli_mod

    code = cli_mod.main(["collection", "generate", "--family", "table", "--count", "10",
                         "--resolution", "24", "--val-fraction", "0.2", "--out",
                         str(tmp_path / "t"), "--json", "-q"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and (summary["train"], summary["test"], summary["val"]) == (6, 2, 2)
    code = cli_mod.main(["collection", "generate", "--family", "table", "--count", "10",
                         "--test-fraction", "0.5", "--val-fraction", "0.5", "--out",
                         str(tmp_path / "u"), "-q"])
    assert code == 1 and "leave shapes to train on" in capsys.readouterr().err
