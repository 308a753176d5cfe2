"""Neural training time on the CPU by torch thread count, on a quiet machine and beside other
busy processes (as inside Blender, whose window, viewport and other programs share the cores).

    .venv/bin/python bench/threads_bench.py [--repeat 2] [--no-doc]

Every run is a fresh process (thread settings are per process): the fast preset reconstructing
bunny-1000 at grid 128 end to end, and 150 training steps of the reference network (8 x 512).
"busy" processes each spin one core in a Python loop. "auto" is what the add-on picks
(``runtime.training_threads``: one fewer than the cores, at least one). Writes docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from common import ROOT, SHARED, table, update_doc

BUSY = "while True: pass"


def worker(preset: str, threads: int) -> dict:
    from blender_sdf_recon import core
    from blender_sdf_recon.core import runtime
    from blender_sdf_recon.core import settings as S

    cloud = core.read_points(SHARED / "bunny-1000.pts")
    settings = core.ReconstructionSettings(method="neural", resolution=128)
    if preset == "reference":
        settings.neural = S.neural_preset("reference", max_steps=150)
    settings.neural.threads = threads
    t0 = time.perf_counter()
    result = core.reconstruct(cloud.points, cloud.normals, settings)
    return {"total": time.perf_counter() - t0, "training": result.timings["training"],
            "steps": result.stats["training"].get("steps"),
            "threads": result.stats["training"]["threads"],
            "auto": runtime.training_threads(0)}


def run(preset: str, threads: int, busy: int) -> dict:
    spinners = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(busy)]
    try:
        time.sleep(0.5)
        proc = subprocess.run([sys.executable, __file__, "--worker", preset, str(threads)],
                              capture_output=True, text=True, check=True, cwd=ROOT)
        return json.loads(proc.stdout.strip().splitlines()[-1])
    finally:
        for p in spinners:
            p.kill()
            p.wait()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--presets", nargs="+", default=["fast", "reference"])
    parser.add_argument("--no-doc", action="store_true")
    parser.add_argument("--worker", nargs=2, metavar=("PRESET", "THREADS"))
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], int(args.worker[1]))))
        return
    cores = os.cpu_count() or 1
    choices = list(range(1, cores + 1))
    rows = []
    for preset in args.presets:
        for busy in (0, 1):
            for threads in choices + [0]:
                runs = [run(preset, threads, busy) for _ in range(args.repeat)]
                best = min(runs, key=lambda r: r["training"])
                label = f"auto ({best['threads']})" if threads == 0 else str(threads)
                rows.append([preset, f"{busy} busy" if busy else "quiet", label,
                             best["training"], best["total"], best["steps"]])
                print(rows[-1], flush=True)
    md = table(["preset", "other load", "torch threads", "training s", "whole run s",
                "steps"], rows)
    note = (f"Best of {args.repeat} fresh processes per row; fast = the default preset "
            "reconstructing bunny-1000 at grid 128; reference = 150 steps of the 8 x 512 "
            "network. A busy process spins one core. The add-on's automatic choice is the "
            "'auto' row; where it picks the same count as another row, the two differ only by "
            "this machine's run-to-run noise.")
    print(md)
    if not args.no_doc:
        update_doc("threads", f"### Neural training by torch threads, quiet and under load\n\n"
                              f"{note}\n\n{md}")


if __name__ == "__main__":
    main()
