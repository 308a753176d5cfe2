"""The measurements behind issue 31's checks (docs/benchmarks.md, "Data safety").

    .venv/bin/python bench/safety_bench.py [--no-doc]

1. Normals' consistency (core.cloud.normals.inconsistency: the share of same-sheet neighbour pairs
   whose normals point to opposite sides, 8 neighbours) of the shipped clouds (data/*.pts and
   ../shared/data/*.pts) with their own normals, with 10 % of the signs flipped, with random
   signs (unoriented PCA normals exported as they are), each before and after Repair Normals;
   and of the generated shapes with noisy positions and exact normals (the hardest clean
   case). reconstruct.NORMALS_REPAIR_ABOVE and NORMALS_ESTIMATE_ABOVE are chosen from it.
2. Memory of the metrics (evaluate's samples and EMD, evaluate-set's samples), each in a fresh
   process, peak RSS above the baseline: the constants of metrics.check_evaluate_memory and
   setmetrics.check_set_memory.

Prints the tables, writes them into docs/benchmarks.md and bench/results/safety.json.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys

import numpy as np
from common import ROOT, SHARED, table, update_doc

# the peak of the process's own memory (VmHWM: ru_maxrss would carry the parent's peak over
# fork and exec on Linux), above what it held before the measured call
MEMORY_CHILD = r"""
import json, sys
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.eval import metrics, setmetrics
def hwm():
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) * 1024 for l in fh if l.startswith("VmHWM:"))
kind, a, b = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
mesh = shapes.reference_mesh("sphere", resolution=24)  # a small one: a high-water mark
base = hwm()
if kind == "evaluate":
    metrics.evaluate(mesh, metrics.Sphere(), samples=a, emd_samples=b)
else:
    setmetrics.evaluate_sets([mesh] * (b // 2), [mesh] * (b - b // 2), samples=a)
print(json.dumps({"bytes": hwm() - base}))
"""


def consistency_rows():
    from blender_sdf_recon import core
    from blender_sdf_recon.core.cloud import normals as N
    from blender_sdf_recon.core.data import shapes

    clouds = []
    for path in sorted((ROOT / "data").glob("*.pts")) + sorted(SHARED.glob("*.pts")):
        cloud = core.read_points(path)
        clouds.append((path.name, cloud.points, cloud.normals))
    rows, records = [], []
    for name, p, n in clouds:
        rng = np.random.default_rng(0)
        flipped = n * np.where(rng.random(len(p)) < 0.1, -1.0, 1.0)[:, None]
        random = n * np.where(rng.random(len(p)) < 0.5, -1.0, 1.0)[:, None]
        clean = N.inconsistency(p, n, 8)
        f_before, f_after = N.inconsistency(p, flipped, 8), N.repair(p, flipped, 8)[1]
        r_before, r_after = N.inconsistency(p, random, 8), N.repair(p, random, 8)[1]
        rec = {"cloud": name, "points": len(p), "clean": clean, "flipped10": f_before,
               "flipped10_repaired": f_after["inconsistent_after"], "random": r_before,
               "random_repaired": r_after["inconsistent_after"]}
        records.append(rec)
        rows.append([name, len(p), 100 * clean, 100 * f_before,
                     100 * rec["flipped10_repaired"], 100 * r_before,
                     100 * rec["random_repaired"]])
    noisy, noisy_records = [], []
    for name in ("sphere", "torus", "rounded_box", "thin_figure"):
        for noise in (0.01, 0.02):
            p, n = shapes.sample(name, 3000, seed=1)
            size = float((p.max(axis=0) - p.min(axis=0)).max())
            q = p + np.random.default_rng(2).normal(scale=noise * size, size=p.shape)
            value = N.inconsistency(q, n, 8)
            repaired = N.repair(q, n, 8)[1]["inconsistent_after"]
            noisy_records.append({"shape": name, "noise": noise, "clean": value,
                                  "repaired": repaired})
            noisy.append([name, f"{100 * noise:g} %", 100 * value, 100 * repaired])
    return rows, records, noisy, noisy_records


def memory_rows():
    rows, records = [], []
    cases = [("evaluate", 1_000_000, 0), ("evaluate", 2_000_000, 0), ("evaluate", 10_000, 4000),
             ("evaluate", 10_000, 8000), ("evaluate-set", 100_000, 8),
             ("evaluate-set", 200_000, 8), ("evaluate-set", 200_000, 16)]
    from blender_sdf_recon.core.eval import metrics, setmetrics

    for kind, a, b in cases:
        out = subprocess.run([sys.executable, "-c", MEMORY_CHILD, kind, str(a), str(b)],
                             capture_output=True, text=True, check=True, cwd=ROOT,
                             env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
        measured = json.loads(out.stdout)["bytes"]
        if kind == "evaluate":
            estimate = metrics.evaluate_memory(a, b)
            what = f"--samples {a:,} --emd-samples {b:,}"
        else:
            estimate = setmetrics.SET_BYTES_PER_POINT * a * b + setmetrics.SET_SLACK_BYTES
            what = f"--samples {a:,}, {b} shapes"
        records.append({"command": kind, "options": what, "measured_bytes": measured,
                        "estimate_bytes": estimate})
        rows.append([kind, what, f"{measured / 2**20:.0f} MB", f"{estimate / 2**20:.0f} MB"])
    return rows, records


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    R = importlib.import_module("blender_sdf_recon.core.reconstruct")

    rows, records, noisy, noisy_records = consistency_rows()
    t1 = table(["cloud", "points", "own normals %", "10 % flipped %", "  repaired %",
                "random signs %", "  repaired %"], rows)
    t2 = table(["shape (3,000 points)", "position noise", "exact normals %", "repaired %"],
               noisy)
    mem, mem_records = memory_rows()
    t3 = table(["command", "options", "peak above baseline", "estimate"], mem)
    note = (f"Share of same-sheet neighbour pairs whose normals disagree (8 neighbours). Clean "
            f"clouds stay below the {100 * R.NORMALS_REPAIR_ABOVE:g} % above which a "
            "reconstruction repairs the given normals by itself; 10 % of flipped signs and "
            "random signs are above it. After repair, random signs still disagree on about a "
            f"tenth of the pairs, above the {100 * R.NORMALS_ESTIMATE_ABOVE:g} % above which the "
            "normals are estimated from the positions instead; repaired flips and every clean "
            "cloud are below it.")
    md = (f"### Data safety (issue 31): normals' consistency, memory of the metrics\n\n"
          f"{note}\n\n{t1}\n\nThe hardest clean case, noisy positions with exact normals "
          f"(neighbours across thin limbs disagree):\n\n{t2}\n\nMemory of the metrics (fresh "
          f"process per row, a sphere's mesh; the checks refuse what the estimate puts above "
          f"the memory limit or 90 % of the free memory):\n\n{t3}")
    print(md)
    data = {"consistency": records, "noisy": noisy_records, "memory": mem_records,
            "repair_above": R.NORMALS_REPAIR_ABOVE, "estimate_above": R.NORMALS_ESTIMATE_ABOVE}
    if not args.no_doc:
        update_doc("safety", md, data=data)


if __name__ == "__main__":
    main()
