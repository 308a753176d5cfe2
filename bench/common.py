"""Shared helpers of the benchmark scripts: machine description, tables, docs updates."""

from __future__ import annotations

import os
import platform
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"
DOC = ROOT / "docs" / "benchmarks.md"
sys.path.insert(0, str(ROOT))


def isolate_blender_profile() -> None:
    """Point Blender's user folders at a temp dir before bpy is imported."""
    import tempfile

    root = tempfile.mkdtemp(prefix="sdf_bench_profile_")
    for key in ("BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS"):
        os.environ.setdefault(key, root)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as fh:
            kb = int(fh.readline().split()[1])
            mem = f", {kb / 1024**2:.0f} GB RAM"
    except (OSError, ValueError, IndexError):
        pass
    import numpy
    import scipy
    import skimage

    versions = f"Python {platform.python_version()}, numpy {numpy.__version__}, scipy " \
               f"{scipy.__version__}, scikit-image {skimage.__version__}"
    try:
        import importlib.metadata as md

        versions += f", torch {md.version('torch')}"
    except Exception:
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; " \
           f"{versions}"


def table(headers: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


#: the result records of the doc sections: bench/results/<section>.json
RESULTS = ROOT / "bench" / "results"


def code_hash(script=None) -> str:
    """sha256 (16 hex digits) of the code a measurement depends on: every source of the package,
    bench/common.py and bench/open3d_worker.py, and, for a bench ``script``, that script and the
    bench modules it imports (read from its import statements, transitively). A record made by
    other code than this is not this code's result; a change to another bench is no change."""
    import ast
    import hashlib

    bench = ROOT / "bench"
    files = {*(ROOT / "blender_sdf_recon").rglob("*.py"), bench / "common.py",
             bench / "open3d_worker.py"}
    todo = [Path(script).resolve()] if script else []
    while todo:
        path = todo.pop()
        if path in files or not path.is_file():
            continue
        files.add(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module
                     and not node.level else [])
            todo += [bench / f"{n}.py" for n in names if (bench / f"{n}.py").is_file()]
    digest = hashlib.sha256()
    for path in sorted(p for p in files if p.is_file()):
        digest.update(path.relative_to(ROOT).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def file_hash(path) -> str:
    """sha256 (16 hex digits) of one input file."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def parse_tables(markdown: str) -> list[dict]:
    """The pipe tables of ``markdown``: [{"headers": [...], "rows": [[cell text, ...], ...]}],
    cells exactly as printed (what a citation in the docs is compared with)."""
    tables, lines = [], markdown.splitlines()
    i = 0
    while i + 1 < len(lines):
        head, rule = lines[i].strip(), lines[i + 1].strip()
        if head.startswith("|") and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", rule):
            cells = lambda line: [c.strip() for c in line.strip().strip("|").split("|")]  # noqa: E731
            rows, j = [], i + 2
            while j < len(lines) and lines[j].strip().startswith("|"):
                rows.append(cells(lines[j]))
                j += 1
            tables.append({"headers": cells(head), "rows": rows})
            i = j
        else:
            i += 1
    return tables


def _script_name() -> str:
    script = Path(sys.argv[0]).resolve()
    return script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else sys.argv[0]


def write_record(section: str, markdown: str, data=None) -> Path:
    """bench/results/<section>.json: what a doc section shows, as data (its tables, cell by
    cell, and the script's own ``data``), with the machine, the day, the command and the hash
    of the code that measured it. tests/test_citations.py ties the docs' quoted numbers to it."""
    from blender_sdf_recon.core.io import safeio

    RESULTS.mkdir(parents=True, exist_ok=True)
    record = {"section": section, "measured": time.strftime("%Y-%m-%d"), "machine": machine(),
              "command": ["python", _script_name(), *sys.argv[1:]],
              "code": CODE_AT_START, "tables": parse_tables(markdown)}
    if data is not None:
        record["data"] = data
    path = RESULTS / f"{section}.json"
    safeio.write_json(path, record, default=float)
    return path


def update_doc(section: str, markdown: str, data=None) -> None:
    """Replace the text between ``<!-- bench:section -->`` markers in docs/benchmarks.md, and
    write the section's record (``write_record``)."""
    DOC.parent.mkdir(parents=True, exist_ok=True)
    text = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    start, end = f"<!-- bench:{section} -->", f"<!-- /bench:{section} -->"
    stamp = time.strftime("%Y-%m-%d")
    write_record(section, markdown, data)
    block = f"{start}\n_Measured {stamp} on {machine()}._\n\n{markdown}\n{end}"
    if start in text:
        text = re.sub(re.escape(start) + r".*?" + re.escape(end), lambda _: block, text,
                      flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    from blender_sdf_recon.core.io import safeio

    safeio.write_text(DOC, text)  # a killed bench leaves the old docs, not half of them


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0


#: the sofa collection the shape-space benches share: 80 sofas of seed 0, 16 test, 8 validation
SOFAS = ROOT / "out" / "bench" / "space" / "sofa"
VAL_FRACTION = 0.1


def bench_collection(path=SOFAS, family: str = "sofa", count: int = 80, seed: int = 0, **kw):
    """The benches' collection at ``path``, generated if missing, and generated again (its
    test split unchanged) if it has no validation split: every choice a bench makes is made
    on ``coll.val``, and the numbers it reports on ``coll.test`` never saw it."""
    from blender_sdf_recon.core.data import collection

    path = Path(path)
    if (path / "collection.json").is_file():
        coll = collection.load(path)
        if coll.val:
            return coll
        print(f"{path}: a collection without a validation split; generating it again",
              flush=True)
    return collection.generate(family, count, seed, path, val_fraction=VAL_FRACTION,
                               overwrite=True, **kw)


OPEN3D_PYTHON = ROOT / ".venv-open3d" / "bin" / "python"


def open3d_available() -> bool:
    """Whether bench/setup_open3d.sh has built the Open3D side environment."""
    return OPEN3D_PYTHON.exists()


def open3d_poisson(points, normals=None, depth: int = 8, k: int = 8) -> dict:
    """Open3D's screened Poisson on ``points`` (with ``normals``, or normals Open3D estimates
    and orients itself), run by bench/open3d_worker.py in .venv-open3d. Returns the mesh
    (a core.Mesh), the normals used, the solve's seconds and the estimate's seconds."""
    import subprocess
    import tempfile

    import numpy as np

    from blender_sdf_recon import core

    with tempfile.TemporaryDirectory(prefix="sdf_open3d_") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        arrays = {"points": np.asarray(points), "depth": depth, "k": k}
        if normals is not None:
            arrays["normals"] = np.asarray(normals)
        np.savez(src, **arrays)
        subprocess.run([str(OPEN3D_PYTHON), str(ROOT / "bench" / "open3d_worker.py"), str(src),
                        str(dst)], check=True, stdout=subprocess.DEVNULL)
        out = np.load(dst)
        return {"mesh": core.Mesh(out["vertices"], out["triangles"]),
                "normals": out["normals"], "seconds": float(out["seconds"]),
                "estimate_seconds": float(out["estimate_seconds"]),
                "version": str(out["version"])}


def _entry_script():
    script = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    return script if script and script.parent == ROOT / "bench" and script.suffix == ".py" \
        else None


#: the code as this process found it when it started (a record made by a long run names the
#: code that ran, not what the files hold when it ends)
CODE_AT_START = code_hash(_entry_script())
#: the package's code alone when this process started (what a trained space depends on, that
#: another bench may reuse)
PACKAGE_AT_START = code_hash()


def load_resumable(path) -> dict:
    """The results a bench cached at ``path`` (JSON) to resume an interrupted run: reused only
    when the same code made them (``CODE_AT_START``: the package and the bench's own scripts);
    otherwise an empty dict, so that everything is trained and measured afresh, with a line
    saying so. A resumed table is then this code's result, not an older one's."""
    import json

    path = Path(path)
    if not path.is_file():
        return {}
    results = json.loads(path.read_text(encoding="utf-8"))
    if results.get("_code") != CODE_AT_START:
        print(f"({path}: made by code {results.get('_code')}, this is {CODE_AT_START}: "
              f"starting afresh)", flush=True)
        return {}
    return results


def save_resumable(path, results: dict) -> None:
    """Write ``results`` for :func:`load_resumable` (atomically, with the code's hashes)."""
    from blender_sdf_recon.core.io import safeio

    results["_code"], results["_package"] = CODE_AT_START, PACKAGE_AT_START
    safeio.write_json(Path(path), results, default=float)


def same_package(path) -> bool:
    """Whether the results cached at ``path`` (by any bench) were made by the package as it is
    now: a space file another bench trained is reused only then."""
    import json

    path = Path(path)
    return path.is_file() and json.loads(path.read_text(encoding="utf-8")).get(
        "_package") == PACKAGE_AT_START
