"""Batch reconstruction on Dask against one ``reconstruct`` process at a time, and a worker
killed mid-batch.

    .venv/bin/python bench/batch_bench.py [--clouds 32] [--points 20000] [--method poisson]
        [--doc batch]

- **Speed**: ``--clouds`` clouds (four generated shapes, each sampled with a different seed,
  ``--points`` points with exact normals) reconstructed (a) by one ``python -m
  blender_sdf_recon reconstruct`` process after another, as a shell loop does, and (b) by one
  ``batch`` command on its default local cluster; same run, same settings, wall times of the
  whole commands.
- **A killed worker**: the same clouds with ``batch --scheduler`` on a ``dask scheduler`` and two
  ``dask worker`` processes of this machine; one worker is killed (SIGKILL) after the first
  item is done. Counted: items that ended with a mesh, with an error, and what a rerun redid.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, machine, table, update_doc, write_record

from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.io import pointio

SHAPES = ("torus", "rounded_box", "thin_figure", "sphere")
PY = [sys.executable, "-m", "blender_sdf_recon"]
DASK = str(Path(sys.executable).with_name("dask"))


def make_clouds(folder: Path, count: int, points: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        shape = SHAPES[i % len(SHAPES)]
        p, n = shapes.sample(shape, points, seed=i)
        path = folder / f"{shape}_{i:02d}.ply"
        pointio.write_points_ply(path, p, n)
        paths.append(path)
    return paths


def env():
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def sequential(paths, out: Path, options) -> float:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for p in paths:
        subprocess.run([*PY, "reconstruct", str(p), "--out", str(out / f"{p.stem}.ply"), "-q",
                        *options], check=True, capture_output=True, env=env(), cwd=ROOT)
    return time.perf_counter() - t0


def batch(folder, out, options, extra=()) -> tuple[float, dict, int]:
    t0 = time.perf_counter()
    proc = subprocess.run([*PY, "batch", str(folder), "--out", str(out), "--json", "-q",
                           *options, *extra], capture_output=True, text=True, env=env(),
                          cwd=ROOT)
    seconds = time.perf_counter() - t0
    return seconds, json.loads(proc.stdout), proc.returncode


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def killed_worker(folder, out: Path, options, log: Path) -> dict:
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=open(log / "scheduler.log", "w"),
                              stderr=subprocess.STDOUT, env=env(), start_new_session=True)]
    try:
        for name in ("w1", "w2"):
            procs.append(subprocess.Popen(
                [DASK, "worker", address, "--name", name, "--nthreads", "1", "--resources",
                 "memory=8e9", "--no-dashboard", "--no-nanny", "--memory-limit", "0"],
                stdout=open(log / f"{name}.log", "w"), stderr=subprocess.STDOUT, env=env(),
                start_new_session=True))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        run = subprocess.Popen([*PY, "batch", str(folder), "--out", str(out), "--json", "-q",
                                "--scheduler", address, "--retries", "2", *options],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=env(), cwd=ROOT)
        while not list(out.glob("*.json")) and run.poll() is None:
            time.sleep(0.1)
        os.killpg(procs[2].pid, signal.SIGKILL)
        killed_at = len(list(out.glob("*.json")))
        stdout, _ = run.communicate(timeout=3600)
        first = json.loads(stdout)
        t0 = time.perf_counter()
        rerun = subprocess.run([*PY, "batch", str(folder), "--out", str(out), "--json", "-q",
                                "--scheduler", address, *options], capture_output=True,
                               text=True, env=env(), cwd=ROOT)
        again = json.loads(rerun.stdout)
        meshes = sum(1 for r in first["rows"] if r["status"] == "done" and Path(r["mesh"]).exists())
        return {"items": first["items"], "records_when_killed": killed_at, "meshes": meshes,
                "errors": first.get("failed", 0), "rerun_done": again.get("done", 0),
                "rerun_up_to_date": again.get("up to date", 0),
                "rerun_seconds": time.perf_counter() - t0}
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clouds", type=int, default=32)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--method", default="poisson")
    parser.add_argument("--doc", default=None)
    ns = parser.parse_args()
    print(machine(), flush=True)
    options = ["--method", ns.method]
    with tempfile.TemporaryDirectory(prefix="batch_bench_") as tmp:
        tmp = Path(tmp)
        paths = make_clouds(tmp / "in", ns.clouds, ns.points)
        seq = sequential(paths, tmp / "seq", options)
        print(f"one process at a time: {seq:.1f} s", flush=True)
        bat, result, code = batch(tmp / "in", tmp / "batch", options)
        print(f"batch: {bat:.1f} s ({result})"[:300], flush=True)
        killed = killed_worker(tmp / "in", tmp / "killed", options, tmp)
        print(killed, flush=True)
    speed = table(["clouds", "points each", "method", "one reconstruct at a time s",
                   "batch (local cluster) s", "speed-up"],
                  [[ns.clouds, f"{ns.points:,}", ns.method, f"{seq:.1f}", f"{bat:.1f}",
                    f"{seq / bat:.2f}x"]])
    kill = table(["items", "worker killed after", "ended with a mesh", "ended with an error",
                  "rerun: redone", "rerun: up to date", "rerun s"],
                 [[killed["items"], f"{killed['records_when_killed']} item(s)", killed["meshes"],
                   killed["errors"], killed["rerun_done"], killed["rerun_up_to_date"],
                   f"{killed['rerun_seconds']:.1f}"]])
    md = (f"Batch against a shell loop of `reconstruct` processes (same clouds, same "
          f"settings, whole commands):\n\n{speed}\n\nOne of two `dask worker` processes "
          f"killed (SIGKILL) mid-batch, then the same command again:\n\n{kill}\n")
    print(md)
    data = {"sequential": seq, "batch": bat, "batch_ok": code == 0, "killed": killed}
    if ns.doc:
        update_doc(ns.doc, md, data)
    else:
        write_record("batch-scratch", md, data)


if __name__ == "__main__":
    main()
