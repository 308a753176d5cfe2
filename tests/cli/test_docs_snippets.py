"""The Python snippets of docs/cli.md run as written (on the shared bunny in a temporary
folder), so a moved module or a renamed setting breaks this test, not a reader's first script."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import ROOT, shared

DOC = ROOT / "docs" / "cli.md"


def snippets() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)


def test_docs_has_both_snippets():
    blocks = snippets()
    assert len(blocks) == 2
    assert "import bpy" not in blocks[0] and "from blender_sdf_recon import blender" in blocks[1]


def _link_data(tmp_path):
    (tmp_path / "bunny.pts").symlink_to(shared("bunny-1000.pts"))
    (tmp_path / "bunny_gt.ply").symlink_to(shared("bunny_gt.ply"))


def test_the_python_api_snippet_runs(tmp_path):
    _link_data(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", snippets()[0]], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "bunny.ply").stat().st_size > 10_000
    assert "chamfer" in proc.stdout.lower()


def test_the_blender_snippet_runs(bpy_clean, tmp_path, monkeypatch):
    _link_data(tmp_path)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(snippets()[1], str(DOC), "exec"), scope)
    bpy = bpy_clean
    assert "my_mesh" in bpy.data.objects
    assert len(bpy.data.objects["my_mesh"].data.polygons) > 1000
    assert scope["result_obj"].name in bpy.data.objects
