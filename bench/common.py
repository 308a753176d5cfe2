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


def update_doc(section: str, markdown: str) -> None:
    """Replace the text between ``<!-- bench:section -->`` markers in docs/benchmarks.md."""
    DOC.parent.mkdir(parents=True, exist_ok=True)
    text = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    start, end = f"<!-- bench:{section} -->", f"<!-- /bench:{section} -->"
    stamp = time.strftime("%Y-%m-%d")
    block = f"{start}\n_Measured {stamp} on {machine()}._\n\n{markdown}\n{end}"
    if start in text:
        text = re.sub(re.escape(start) + r".*?" + re.escape(end), lambda _: block, text,
                      flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    DOC.write_text(text)


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0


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
