"""Reading and importing large point files: time, and peak memory before and after streaming.

    .venv/bin/python bench/io_bench.py [--points 1000000] [--rss 1000000 5000000 10000000]
                                       [--before REV ...] [--sizing 5000000] [--no-doc]

Times core.read_points (parse and validate) and the whole import operator (parse + point
object with its display modifier), best of 3, on --points points (0 skips it, and bpy).
Then the peak memory (the process's maximum RSS above what Python and numpy take before
reading) of reading each --rss size from .pts text and binary .ply, each read in a fresh
process, by this checkout's reader and by the readers of each --before revision (default
49272f9, before the readers streamed; a revision, not a name like HEAD that moves), extracted
from git into a temporary folder (the reader is core/io/pointio.py since issue 32, and was the
flat core module pointio before). All read the same files: .pts with 9 significant digits and
float32 binary PLY, the formats the old writers produced; each file is deleted after its row.
Then, at --sizing points, the two ways to size the text reader's arrays: a first pass counting
the lines (what the reader does) against geometric growth with a final shrink, by realloc
(ndarray.resize) or by allocating and copying. Writes docs/benchmarks.md unless --no-doc.

Peak memory is /proc/self/status VmHWM in a fresh interpreter, not ru_maxrss (Linux carries
ru_maxrss over from the bench process through fork+exec) and not tracemalloc (it counts what
numpy allocates, also pages never touched, and misses a memory-mapped file's pages and the
parser's own buffers: RSS is what the machine has to have).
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
HWM = """
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
"""
WORKER = """
import json, sys, importlib, time
""" + HWM + """sys.path.insert(0, sys.argv[1])
import numpy
for name in sys.argv[2].split(","):  # the reader's module where that revision has it
    try:
        pointio = importlib.import_module(name)
        break
    except ImportError:
        continue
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
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    listing = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev,
                              "blender_sdf_recon/core/"],
                             capture_output=True, text=True, check=True, cwd=ROOT).stdout.split()
    for name in listing:  # with the subpackages (core/methods/, core/spaces/) of later revisions
        if name.endswith(".py"):
            text = subprocess.run(["git", "show", f"{rev}:{name}"], capture_output=True,
                                  text=True, check=True, cwd=ROOT).stdout
            target = into / "old" / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
    return into / "old"


# the sizing strategies, the parse itself left out (it is the same for all): rows arrive in
# blocks as the text reader's chunks deliver them (CHUNK_BYTES of ~74-byte lines)
SIZING = """
import json, sys, time
import numpy as np
""" + HWM + """sys.path.insert(0, sys.argv[1])
from blender_sdf_recon.core.io import pointio
strategy, path, count = sys.argv[2], sys.argv[3], int(sys.argv[4])
block = np.full((pointio.CHUNK_BYTES // 74, 3), 0.5)
start = hwm()
t0 = time.perf_counter()
if strategy == "count":
    with open(path, "rb") as fh:
        import os
        capacity = pointio._count_lines(fh, os.path.getsize(path))
    counted = time.perf_counter() - t0
else:
    capacity, counted = 1024, 0.0
arrays = [np.empty((capacity, 3)) for _ in range(2)]
filled = 0
while filled < count:
    m = min(len(block), count - filled)
    if filled + m > capacity:
        capacity = max(2 * capacity, filled + m)
        if strategy == "realloc":
            for a in arrays:
                a.resize((capacity, 3), refcheck=False)
        else:
            grown = [np.empty((capacity, 3)) for _ in arrays]
            for new, old in zip(grown, arrays):
                new[:filled] = old[:filled]
            arrays = grown
    for a in arrays:
        a[filled:filled + m] = block[:m]
    filled += m
if strategy == "copy":
    arrays = [a[:filled].copy() for a in arrays]
else:
    arrays = [pointio._shrink(a, filled) for a in arrays]
print(json.dumps({"peak": hwm() - start, "seconds": time.perf_counter() - t0,
                  "count_seconds": counted, "arrays": sum(a.nbytes for a in arrays)}))
"""


def sizing(path: Path, count: int) -> list[list]:
    rows = []
    labels = {"count": "count the lines first, allocate once (the reader)",
              "realloc": "grow x2 by realloc (ndarray.resize), shrink in place",
              "copy": "grow x2 by allocate + copy, final copy"}
    for strategy, label in labels.items():
        proc = subprocess.run([sys.executable, "-c", SIZING, str(ROOT), strategy, str(path),
                               str(count)], capture_output=True, text=True, check=True)
        got = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append([label, f"{got['peak'] / 1e6:.0f} MB ({got['peak'] / got['arrays']:.2f}x)",
                     got["seconds"], got["count_seconds"] or ""])
        print(rows[-1], flush=True)
    return rows


def rss(package_dir: Path, path: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", WORKER, str(package_dir),
                           # the second is the module of revisions before issue 32
                           "blender_sdf_recon.core.io.readers,"
                           "blender_sdf_recon.core.io.pointio,"
                           "blender_sdf_recon.core.pointio",  # names-before-issue-32
                           str(path)],
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--rss", type=int, nargs="*", default=[1_000_000, 5_000_000])
    parser.add_argument("--before", nargs="*", default=["49272f9"])
    parser.add_argument("--sizing", type=int, default=5_000_000, help="0: skip")
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    from blender_sdf_recon import core

    if args.points:
        isolate_blender_profile()
        import bpy

        import blender_sdf_recon

        blender_sdf_recon.register()
    rng = np.random.default_rng(0)
    rows, mem_rows, sizing_rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        p = rng.normal(size=(args.points, 3))
        n = p / np.linalg.norm(p, axis=1, keepdims=True)
        for suffix in (".pts", ".ply") if args.points else ():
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
        del p, n
        old = {rev: old_reader(rev, tmp / rev) for rev in args.before} if args.rss else {}
        for count in args.rss:
            p = rng.normal(size=(count, 3))
            n = p / np.linalg.norm(p, axis=1, keepdims=True)
            for suffix in (".pts", ".ply"):
                path = tmp / f"rss{count}{suffix}"
                write_neutral(path, p, n)
                size = path.stat().st_size
                runs = [rss(package, path) for package in old.values()] + [rss(ROOT, path)]
                arrays = runs[-1]["arrays"]
                assert all(r["points"] == count for r in runs)
                mem_rows.append([f"{count:,}", suffix, f"{size / 1e6:.0f} MB",
                                 f"{arrays / 1e6:.0f} MB"]
                                + [f"{r['peak'] / 1e6:.0f} MB ({r['peak'] / arrays:.2f}x)"
                                   for r in runs] + [r["seconds"] for r in runs])
                print(mem_rows[-1], flush=True)
                if suffix == ".pts" and count == args.sizing:
                    sizing_rows = sizing(path, count)
                path.unlink()
            del p, n
        if args.sizing and not sizing_rows:
            p = rng.normal(size=(args.sizing, 3))
            path = tmp / "sizing.pts"
            write_neutral(path, p, p / np.linalg.norm(p, axis=1, keepdims=True))
            del p
            sizing_rows = sizing(path, args.sizing)
            path.unlink()
    text = ""
    if rows:
        md = table(["file", "read + validate s", "import operator s (point object + display)"],
                   rows)
        text = "### Importing large point files (best of 3)\n\n" + md
        print(md)
    if mem_rows:
        mem = table(["points", "file", "size", "arrays read (float64)"]
                    + [f"peak reading, {rev}" for rev in args.before] + ["peak reading, now"]
                    + [f"read s, {rev}" for rev in args.before] + ["read s, now"], mem_rows)
        text += ("\n\n### Peak memory of reading (each read in a fresh process)\n\n"
                 "VmHWM above what Python and numpy hold before the read; the ratio is to the "
                 "arrays returned (points and normals, float64). Read seconds are of one read in "
                 "a fresh process (first touch of the arrays' pages included).\n\n" + mem)
        print(mem)
    if sizing_rows:
        md = table(["sizing the text reader's arrays", "peak", "s (filling, no parsing)",
                    "of which the count pass s"], sizing_rows)
        text += (f"\n\n### Sizing the arrays ({args.sizing:,} points, .pts)\n\n"
                 "The rows as the parser's chunks deliver them, the parse itself left out (the "
                 "same for all three); peak above the baseline and its ratio to the final "
                 "arrays.\n\n" + md)
        print(md)
    text = text.strip()
    if not args.no_doc:
        update_doc("io", text)


if __name__ == "__main__":
    main()
