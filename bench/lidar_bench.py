"""Reading a large LAZ: our streaming reader against laspy's whole-file read, time and memory.

    .venv/bin/python bench/lidar_bench.py [--points 10000000] [--seed 0] [--no-record]

Writes a synthetic, seeded LAZ (LAS 1.4 point format 7: a rolling terrain of --points points
over 1 km at UTM coordinates, millimetre scale, 16-bit RGB and intensity) to a temporary
folder, in blocks, then reads it in fresh processes, one after the other:

- ours: ``core.read_points(path, require_normals=False)``: positions (float64), linear colour
  (float32) and intensity (float32), streamed (core/io/lidar.py);
- laspy: ``laspy.read(path)``, then the (N, 3) float64 positions
  ``np.column_stack([las.x, las.y, las.z])`` (laspy's own whole-file read, and the least a
  caller needs from it).

Peak memory is /proc/self/status VmHWM above what the interpreter holds before the read (as
in bench/io_bench.py), and is given as a multiple of the arrays each returns (ours: positions,
colour and intensity; laspy: the positions). Writes bench/results/lidar.json unless
--no-record, and its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import ROOT, table, update_doc

SECTION = "lidar"
HWM = """
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
"""
OURS = """
import json, sys, time
""" + HWM + """sys.path.insert(0, sys.argv[1])
import numpy, laspy, lazrs
from blender_sdf_recon import core
from blender_sdf_recon.core.io import lidar
start = hwm()
t0 = time.perf_counter()
cloud = core.read_points(sys.argv[2], require_normals=False)
seconds = time.perf_counter() - t0
arrays = cloud.points.nbytes + sum(a.nbytes for a in cloud.attributes.values())
print(json.dumps({"peak": hwm() - start, "arrays": arrays, "points": len(cloud),
                  "seconds": seconds, "first": cloud.points[0].tolist()}))
"""
LASPY = """
import json, sys, time
""" + HWM + """import numpy as np, laspy, lazrs
start = hwm()
t0 = time.perf_counter()
las = laspy.read(sys.argv[2])
xyz = np.column_stack([las.x, las.y, las.z])
seconds = time.perf_counter() - t0
print(json.dumps({"peak": hwm() - start, "arrays": xyz.nbytes, "points": len(xyz),
                  "seconds": seconds, "first": xyz[0].tolist()}))
"""

#: a UTM-sized frame, millimetre steps
OFFSETS = (512000.0, 4123000.0, 0.0)
SCALE = 0.001
BLOCK = 1 << 20


def write_laz(path: Path, count: int, seed: int) -> float:
    """The synthetic scan, written a block at a time (the bench's own memory stays small).
    Returns the seconds it took."""
    import laspy

    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([SCALE] * 3)
    header.offsets = np.array(OFFSETS)
    t0 = time.perf_counter()
    with laspy.open(str(path), mode="w", header=header) as writer:
        for start in range(0, count, BLOCK):
            m = min(BLOCK, count - start)
            x, y = rng.uniform(0, 1000, m), rng.uniform(0, 1000, m)
            z = 40 + 8 * np.sin(x / 90) * np.cos(y / 130) + rng.normal(0, 0.05, m)
            points = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            points.x, points.y, points.z = x + OFFSETS[0], y + OFFSETS[1], z
            shade = np.clip((z - 30) / 20, 0, 1)
            points.red = (shade * 65535).astype(np.uint16)
            points.green = rng.integers(0, 65536, m, dtype=np.uint16)
            points.blue = ((1 - shade) * 65535).astype(np.uint16)
            points.intensity = rng.integers(0, 65536, m, dtype=np.uint16)
            points.classification = np.where(shade > 0.5, 2, 5).astype(np.uint8)
            writer.write_points(points)
    return time.perf_counter() - t0


def measure(code: str, path: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT), str(path)],
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="sdf_lidar_bench_") as tmp:
        path = Path(tmp) / "scan.laz"
        written = write_laz(path, args.points, args.seed)
        size = path.stat().st_size
        print(f"wrote {args.points:,} points, {size / 1e6:.0f} MB LAZ in {written:.1f} s",
              flush=True)
        runs = {"ours": measure(OURS, path), "laspy": measure(LASPY, path)}
    for name, run in runs.items():
        assert run["points"] == args.points, (name, run["points"])
    assert np.allclose(runs["ours"]["first"], runs["laspy"]["first"], rtol=0, atol=0)
    xyz_bytes = args.points * 24
    labels = {"ours": "core.read_points (positions, colour, intensity)",
              "laspy": "laspy.read + column_stack(x, y, z)"}
    rows = [[labels[name], run["seconds"], f"{run['arrays'] / 1e6:.0f} MB",
             f"{run['peak'] / 1e6:.0f} MB", f"{run['peak'] / run['arrays']:.2f}x",
             f"{run['peak'] / xyz_bytes:.2f}x"] for name, run in runs.items()]
    md = table(["reader", "read s", "arrays returned", "peak above start",
                "peak / arrays returned", "peak / positions (float64)"], rows)
    text = (f"### Peak memory of reading LAZ ({args.points:,} points, point format 7, "
            f"{size / 1e6:.0f} MB, {os.cpu_count()} cores)\n\n"
            "Each read in a fresh process, one after the other; VmHWM above what the "
            "interpreter held before reading.\n\n" + md)
    print(md)
    if not args.no_record:
        update_doc(SECTION, text, {"points": args.points, "laz_bytes": size, "runs": runs})


if __name__ == "__main__":
    main()
