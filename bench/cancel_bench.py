"""How soon a cancel is seen: the longest stretch between two cancel checks in each phase of a
big job, which bounds how long Cancel (or ESC) waits before the job stops.

    .venv/bin/python bench/cancel_bench.py [--points 1000000] [--neural-points 300000]
        [--methods tangent poisson neural] [--no-doc]

Each case is one reconstruction of a sampled torus at grid 64 in a fresh process (a process's
first touch of fresh memory is part of what a user's first job pays: on the test VM it cost up
to 2.6 s in one step before the steps were split). The progress object records the time
between successive ``check()`` calls, per phase the stretch began in, and where the check that
ended the longest one was made; "after the last check" is the work no cancel can stop (the
result's assembly). The neural case trains for 200 steps only (each step checks). Writes the
table to docs/benchmarks.md (``<!-- bench:cancel -->``) with the load average it ran under.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from common import ROOT, table, update_doc

CASES = ("tangent", "poisson", "neural")


def worker(method: str, n: int) -> dict:
    from blender_sdf_recon import core
    from blender_sdf_recon.core.data import shapes
    from blender_sdf_recon.core.methods.neural import neural_preset
    from blender_sdf_recon.core.progress import Progress

    class Recording(Progress):
        def __init__(self):
            super().__init__()
            self.last = time.perf_counter()
            self.began_in = "start"
            self.longest: dict[str, tuple[float, str]] = {}
            self.checks: dict[str, int] = {}

        def check(self):
            now = time.perf_counter()
            frame = sys._getframe(1)
            if frame.f_code.co_name == "update":
                frame = frame.f_back
            where = f"{frame.f_globals.get('__name__', '?').rsplit('.', 1)[-1]}." \
                    f"{frame.f_code.co_name}"
            gap = now - self.last
            phase = self.began_in
            if gap > self.longest.get(phase, (-1.0, ""))[0]:
                self.longest[phase] = (gap, where)
            self.checks[phase] = self.checks.get(phase, 0) + 1
            self.last = now
            self.began_in = self._state.phase or "start"
            super().check()

    p, normals = shapes.sample("torus", n, seed=0)
    settings = core.ReconstructionSettings(method=method, resolution=64)
    if method == "neural":
        settings.neural = neural_preset("fast", max_steps=200)
    progress = Recording()
    t0 = time.perf_counter()
    core.reconstruct(p, normals, settings, progress)
    end = time.perf_counter()
    return {"method": method, "points": n, "seconds": end - t0,
            "after_last": end - progress.last,
            "phases": {k: {"longest": v[0], "where": v[1], "checks": progress.checks[k]}
                       for k, v in progress.longest.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--neural-points", type=int, default=300_000)
    ap.add_argument("--methods", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--no-doc", action="store_true")
    ap.add_argument("--worker", nargs=2, metavar=("METHOD", "N"), help=argparse.SUPPRESS)
    ns = ap.parse_args()
    if ns.worker:
        print(json.dumps(worker(ns.worker[0], int(ns.worker[1]))))
        return
    load = os.getloadavg()[0]
    rows, worst = [], []
    for method in ns.methods:
        n = ns.neural_points if method == "neural" else ns.points
        out = subprocess.run([sys.executable, __file__, "--worker", method, str(n)],
                             capture_output=True, text=True, cwd=ROOT, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        phases = sorted(r["phases"].items(), key=lambda kv: -kv[1]["longest"])
        for phase, v in r["phases"].items():
            rows.append([method, f"{n:,}", phase, v["checks"], v["longest"], v["where"]])
        rows.append([method, f"{n:,}", "after the last check", "-", r["after_last"], "-"])
        worst.append(f"{method} {max(phases[0][1]['longest'], r['after_last']):.2f} s of "
                     f"{r['seconds']:.1f} s")
        print(f"{method}: {r['seconds']:.1f} s, longest {phases[0][0]} "
              f"{phases[0][1]['longest']:.3f} s", flush=True)
    text = table(["method", "points", "phase (stretch began in)", "checks", "longest s",
                  "ended at"], rows)
    caption = (f"Longest stretch between cancel checks, one fresh process per method "
               f"(torus, grid 64; neural: fast preset, 200 steps); load average "
               f"{load:.2f} on the cores when it began. Worst per job: {'; '.join(worst)}.")
    print(text)
    print(caption)
    if not ns.no_doc:
        update_doc("cancel", "### How soon a cancel is seen (the longest stretch between checks)"
                   "\n\n" + text + "\n\n" + caption)


if __name__ == "__main__":
    main()
