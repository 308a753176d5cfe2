"""Reading and importing large point files: time, and peak memory before and after streaming.

    .venv/bin/python bench/io_bench.py [--points 1000000] [--rss 1000000 5000000]
                                       [--before REV] [--no-doc]

Times core.read_points (parse and validate) and the whole import operator (parse + point
object with its display modifier), best of 3, on --points points. Then the peak memory (the
process's maximum RSS above what Python and numpy take before reading) of reading each --rss
size from .pts text and binary .ply, each read in a fresh process, by this checkout's reader
and by the reader of --before (default 49272f9, before the readers streamed), extracted
from git into a temporary folder. Both read the same files: .pts with 9 significant digits
and float32 binary PLY, the formats the old writers produced. Writes docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from common import ROOT, Timer, isolate_blender_profile, table, update_doc

# VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the (big) parent through fork+exec
WORKER = """
import json, sys, importlib, time
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
sys.path.insert(0, sys.argv[1])
import numpy
pointio = importlib.import_module(sys.argv[2])
start = hwm()
t0 = time.perf_counter()
cloud = pointio.read_points(sys.argv[3])
seconds = time.perf_counter() - t0
arrays = cloud.points.nbytes + (cloud.normals.nbytes if cloud.normals is not None else 0)
print(json.dumps({"peak": hwm() - start, "arrays": arrays, "points": len(cloud),
                  "seconds": seconds}))
"""


def best(n, fn):
    times = []
    for _ in range(n):
        with Timer() as t:
            fn()
        times.append(t.seconds)
    return min(times)


def write_neutral(path: Path, p: np.ndarray, n: np.ndarray) -> None:
    """The old writers' formats, so both readers read the very same bytes."""
    if path.suffix == ".ply":
        header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n"
                  + "".join(f"property float {a}\n" for a in ("x", "y", "z", "nx", "ny", "nz"))
                  + "end_header\n")
        with open(path, "wb") as fh:
            fh.write(header.encode())
            fh.write(np.hstack([p, n]).astype("<f4").tobytes())
    else:
        np.savetxt(path, np.hstack([p, n]), fmt="%.9g")


def old_reader(rev: str, into: Path) -> Path:
    """The package of ``rev`` (its core, enough to import its pointio) under ``into``."""
    package = into / "old" / "blender_sdf_recon"
    (package / "core").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    listing = subprocess.run(["git", "ls-tree", "--name-only", rev, "blender_sdf_recon/core/"],
                             capture_output=True, text=True, check=True, cwd=ROOT).stdout.split()
    for name in listing:
        if name.endswith(".py"):
            text = subprocess.run(["git", "show", f"{rev}:{name}"], capture_output=True,
                                  text=True, check=True, cwd=ROOT).stdout
            (package / "core" / Path(name).name).write_text(text)
    return into / "old"


def rss(package_dir: Path, path: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", WORKER, str(package_dir),
                           "blender_sdf_recon.core.pointio", str(path)],
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--rss", type=int, nargs="*", default=[1_000_000, 5_000_000])
    parser.add_argument("--before", default="49272f9")
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    isolate_blender_profile()
    import bpy

    import blender_sdf_recon
    from blender_sdf_recon import core

    blender_sdf_recon.register()
    rng = np.random.default_rng(0)
    rows, mem_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        p = rng.normal(size=(args.points, 3))
        n = p / np.linalg.norm(p, axis=1, keepdims=True)
        for suffix in (".pts", ".ply"):
            path = tmp / f"big{suffix}"
            core.write_points(path, p, n)
            size = path.stat().st_size / 1e6
            read = best(3, lambda path=path: core.read_points(path))

            def imp(path=path):
                bpy.ops.wm.read_homefile(use_empty=True)
                bpy.ops.sdf_recon.import_pts(filepath=str(path))
            full = best(3, imp)
            rows.append([f"{args.points:,} points, {suffix} ({size:.0f} MB)", read, full])
            print(rows[-1], flush=True)
        old = old_reader(args.before, tmp) if args.rss else None
        for count in args.rss:
            p = rng.normal(size=(count, 3))
            n = p / np.linalg.norm(p, axis=1, keepdims=True)
            for suffix in (".pts", ".ply"):
                path = tmp / f"rss{count}{suffix}"
                write_neutral(path, p, n)
                size = path.stat().st_size
                before, after = rss(old, path), rss(ROOT, path)
                arrays = after["arrays"]
                mem_rows.append([f"{count:,}", suffix, f"{size / 1e6:.0f} MB",
                                 f"{arrays / 1e6:.0f} MB",
                                 f"{before['peak'] / 1e6:.0f} MB ({before['peak'] / arrays:.2f}x)",
                                 f"{after['peak'] / 1e6:.0f} MB ({after['peak'] / arrays:.2f}x)",
                                 before["seconds"], after["seconds"]])
                print(mem_rows[-1], flush=True)
                path.unlink()
    md = table(["file", "read + validate s", "import operator s (point object + display)"], rows)
    text = "### Importing large point files (best of 3)\n\n" + md
    if mem_rows:
        mem = table(["points", "file", "size", "arrays read (float64)",
                     f"peak reading, {args.before}", "peak reading, now",
                     f"read s, {args.before}", "read s, now"], mem_rows)
        text += ("\n\n### Peak memory of reading (each read in a fresh process)\n\n"
                 "Above what Python and numpy hold before the read; the ratio is to the arrays "
                 "returned (points and normals, float64).\n\n" + mem)
        print(mem)
    print(md)
    if not args.no_doc:
        update_doc("io", text)


if __name__ == "__main__":
    main()
