"""The package's rooms and the direction of its imports: no module imports one of a higher
layer (not even inside a function), so there is no import circle; the folders of ``core/``
each say what lives there.

The layers, lowest first (a module may import its own layer and the ones below):

0. errors, spec, progress; meshing.mesh (the Mesh type every layer passes around) and
   meshing.frame (the unit-sphere frame)
1. io (files), runtime (torch)
2. cloud.neighbors, meshing.grid, meshing.extract
3. cloud.clean
4. fields (the per-shape maths)
5. cloud.normals (it refines orientations with the Poisson field)
6. data, eval.metrics, eval.setmetrics
7. methods, spaces (the plug-ins)
8. settings (it gathers the plug-ins' settings), meshing.budget (it asks the registry), jobs
9. reconstruct
10. eval.compare, eval.report (they run reconstructions), core (the package's API)
11. blender
12. ui, cli, spaces_cli
13. the package root and __main__
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

PKG = "blender_sdf_recon"
LAYERS = [
    (0, ["core.errors", "core.spec", "core.progress", "core.meshing.mesh",
         "core.meshing.frame"]),
    (1, ["core.io", "core.runtime", "core.cloud.attributes"]),
    (2, ["core.cloud.neighbors", "core.meshing.grid", "core.meshing.extract",
         "core.meshing"]),
    (3, ["core.cloud.clean", "core.cloud"]),
    (4, ["core.fields"]),
    (5, ["core.cloud.normals"]),
    (6, ["core.data", "core.eval.metrics", "core.eval.setmetrics", "core.eval"]),
    (7, ["core.methods", "core.spaces"]),
    (8, ["core.settings", "core.meshing.budget", "core.jobs"]),
    (9, ["core.reconstruct"]),
    (10, ["core.eval.compare", "core.eval.report", "core"]),
    (11, ["blender"]),
    (12, ["ui", "cli", "spaces_cli", "batch"]),
    (13, ["", "__main__"]),
]


def layer(module: str) -> int:
    rel = module[len(PKG) + 1:] if module != PKG else ""
    best, found = -1, None
    for rank, prefixes in LAYERS:
        for prefix in prefixes:
            if (rel == prefix or (prefix and rel.startswith(prefix + "."))) and \
                    len(prefix) > best:
                best, found = len(prefix), rank
    assert found is not None, f"{module} is in no layer: add it to LAYERS"
    return found


def modules() -> dict[str, Path]:
    found = {}
    for path in sorted((ROOT / PKG).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def _type_checking(node) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports(module: str, path: Path, known: dict[str, Path]):
    """(imported module, line) of every import in the file, at any depth (a function's own
    imports count: they run), those under ``if TYPE_CHECKING:`` excepted."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == PKG or target.startswith(PKG + "."):
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    yield (sub if sub in known else target), node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith(PKG):
                    yield alias.name, node.lineno
        stack.extend(ast.iter_child_nodes(node))


def test_no_module_imports_from_a_higher_layer_and_there_is_no_circle():
    known = modules()
    upward, edges = [], {m: set() for m in known}
    for module, path in known.items():
        for target, line in imports(module, path, known):
            if target == module or target not in known:
                continue
            edges[module].add(target)
            if layer(target) > layer(module):
                upward.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert not upward, "\n".join(upward)
    # and so no circle; checked on its own, so that a cycle inside one layer shows too
    seen, on_path = set(), []

    def visit(m):
        if m in on_path:
            cycle = on_path[on_path.index(m):] + [m]
            raise AssertionError("import circle: " + " -> ".join(cycle))
        if m in seen:
            return
        on_path.append(m)
        for t in sorted(edges[m]):
            if t != m and not (known[m].name == "__init__.py" and t.startswith(m + ".")) \
                    and not (known[t].name == "__init__.py" and m.startswith(t + ".")):
                visit(t)
        on_path.pop()
        seen.add(m)

    for m in sorted(edges):
        visit(m)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The test above can fail: an upward import in a function is found."""
    fake = tmp_path / "grid.py"
    fake.write_text("def f():\n    from .. import methods\n")
    found = list(imports(f"{PKG}.core.meshing.grid", fake, {f"{PKG}.core.methods": fake}))
    assert found == [(f"{PKG}.core.methods", 2)]
    assert layer(f"{PKG}.core.methods") > layer(f"{PKG}.core.meshing.grid")
    hidden = tmp_path / "neural.py"
    hidden.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                      "    from ..settings import ReconstructionSettings\n")
    assert list(imports(f"{PKG}.core.fields.neural", hidden, {})) == []


def test_every_folder_of_core_says_what_lives_there():
    for init in sorted((ROOT / PKG / "core").rglob("__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
        assert doc and len(doc) > 30, f"{init.relative_to(ROOT)} has no docstring"
    flat = [p.name for p in (ROOT / PKG / "core").glob("*.py") if p.name != "__init__.py"]
    assert len(flat) <= 8, f"core/ holds {len(flat)} modules flat: {flat}"
