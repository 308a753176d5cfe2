"""Every module, name and file of the package that the code, the tests, the benches and the docs
spell out exists: ``blender_sdf_recon.core.data.shapes``, ``from blender_sdf_recon.core.eval
import metrics``, ``core.meshing.mesh.taubin_smooth``, ``core/io/pointio.py``.

Such names live in strings (the child scripts of the memory tests and benches, the docs' snippets
and prose) that no import checks until the line runs; after the restructure of issue 32 five slow
tests failed in CI only, on ``from blender_sdf_recon.core import shapes``. This reads every
tracked text file instead, and fails naming the file and line of each name that does not resolve.
"""

from __future__ import annotations

import ast
import re
import subprocess
from functools import cache
from pathlib import Path

from conftest import ROOT

PKG = ROOT / "blender_sdf_recon"
SUFFIXES = {".py", ".md", ".sh", ".toml", ".txt", ".cfg", ".ini"}
# dotted names: blender_sdf_recon.a.b, or core.a.b where "core" starts a word
DOTTED = re.compile(r"(?<![\w.])(blender_sdf_recon|core)((?:\.[A-Za-z_]\w*)+)")
FROM_IMPORT = re.compile(
    r"from\s+(blender_sdf_recon(?:\.\w+)*)\s+import\s+\(?\s*([\w\s,]+?)\s*\)?\s*(?:$|#|;|\\n|\"|')",
    re.M)
FILE_PATH = re.compile(r"(?<![\w/.])((?:blender_sdf_recon/)?core/[\w/]+\.py)\b")


@cache
def format_ids() -> frozenset[str]:
    """The files' format tags (``FORMAT = "blender_sdf_recon.collection"``): strings, not names."""
    tag = re.compile(r'FORMAT\s*=\s*"(blender_sdf_recon\.\w+)"')
    return frozenset(m.group(1) for f in PKG.rglob("*.py")
                     for m in tag.finditer(f.read_text(encoding="utf-8")))


def tracked_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    return [ROOT / p for p in out if Path(p).suffix in SUFFIXES and (ROOT / p).is_file()]


@cache
def top_level_names(path: Path) -> frozenset[str]:
    """The names a module defines or imports at its top level (functions, classes,
    assignments, imports), which is what ``module.name`` can reach."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()

    def visit(body):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.Assign):
                for target in node.targets:
                    for sub in ast.walk(target):
                        if isinstance(sub, ast.Name):
                            names.add(sub.id)
            elif isinstance(node, (ast.AnnAssign, ast.AugAssign)) and \
                    isinstance(node.target, ast.Name):
                names.add(node.target.id)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                for alias in node.names:
                    names.add((alias.asname or alias.name).split(".")[0])
            elif isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
                visit(getattr(node, "finalbody", []))
    visit(tree.body)
    return frozenset(names)


def module_file(parts: list[str]) -> Path | None:
    base = PKG.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def resolves(parts: list[str]) -> bool:
    """``parts`` below the package root: modules as far as they go, then one name that the last
    module defines (anything after it, a method or a field, is not checked)."""
    if not parts:
        return True
    for i in range(len(parts), 0, -1):
        if module_file(parts[:i]) is not None:
            if i == len(parts):
                return True
            return parts[i] in top_level_names(module_file(parts[:i]))
    return parts[0] in top_level_names(PKG / "__init__.py")


def problems_in(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8", errors="replace")
    found = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if "names-before-issue-32" in line:  # a bench reading an older revision's package
            continue
        for match in DOTTED.finditer(line):
            if match.group(0) in format_ids():
                continue
            head, tail = match.group(1), match.group(2)
            parts = tail.strip(".").split(".")
            if head == "core":
                parts = ["core", *parts]
            # a trailing file suffix (core.py, metrics.json) is a file name, not a name
            if parts[-1] in {"py", "json", "md", "png", "csv", "txt", "pts", "ply", "npz"}:
                parts = parts[:-1]
            if not resolves(parts):
                found.append(f"{path.relative_to(ROOT)}:{lineno}: {match.group(0)}")
        for match in FROM_IMPORT.finditer(line):
            module = match.group(1).split(".")[1:]
            if module_file(module) is None:
                continue                      # reported above as a dotted name
            for item in match.group(2).split(","):
                name = item.split()[0] if item.split() else ""
                if name and not resolves([*module, name]):
                    found.append(f"{path.relative_to(ROOT)}:{lineno}: from "
                                 f"{match.group(1)} import {name}")
                    break
        for match in FILE_PATH.finditer(line):
            rel = match.group(1)
            if not rel.startswith("blender_sdf_recon/"):
                rel = "blender_sdf_recon/" + rel
            if not (ROOT / rel).is_file():
                found.append(f"{path.relative_to(ROOT)}:{lineno}: {match.group(1)}")
    return found


def test_every_named_module_name_and_file_exists():
    this = Path(__file__).resolve()
    problems = [p for f in tracked_files() if f.resolve() != this for p in problems_in(f)]
    assert not problems, ("names of the package that do not exist (moved or removed?):\n  "
                          + "\n  ".join(problems))


def test_the_check_finds_a_stale_name(tmp_path):
    stale = tmp_path / "stale.py"
    stale.write_text('CODE = """\nfrom blender_sdf_recon.core import shapes\n"""\n'
                     "# see core.metrics.evaluate and core/onet.py\n"
                     "from blender_sdf_recon.core.data import shapes, nosuchname\n")
    # problems_in names paths relative to the repository
    inside = ROOT / "tests" / "_stale_probe.py"
    inside.write_text(stale.read_text())
    try:
        found = problems_in(inside)
    finally:
        inside.unlink()
    text = "\n".join(found)
    assert "import shapes" in text and "core.metrics.evaluate" in text
    assert "core/onet.py" in text and "nosuchname" in text
    good = ROOT / "tests" / "_good_probe.py"
    good.write_text("from blender_sdf_recon.core.data import shapes\n"
                    "# core.eval.metrics.evaluate, core/io/pointio.py, blender_sdf_recon.core\n")
    try:
        assert problems_in(good) == []
    finally:
        good.unlink()
