"""``batch`` on Dask: good and broken inputs, the summary, the records and the resume; a real
``dask scheduler`` with two ``dask worker`` processes on this machine, one killed mid-batch;
and the memory resource that keeps two big items apart."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import batch
from blender_sdf_recon.core.io import pointio

DASK = Path(sys.executable).with_name("dask")


def sphere_file(path: Path, n: int = 1500, seed: int = 0, radius: float = 1.0) -> Path:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    pointio.write_points(path, radius * p, p)
    return path


def inputs(folder: Path, good: int = 3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(good):
        sphere_file(folder / f"s{i}.pts", seed=i, radius=1 + i)
    (folder / "broken.pts").write_text("0 0 0 1 0 0\n1 1 oops 0 1 0\n")
    (folder / "notes.md").write_text("not a cloud")  # not a point file: not an item
    return folder


def run(args, timeout=300, env=None):
    return subprocess.run([sys.executable, "-m", "blender_sdf_recon", "batch", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=timeout,
                          env=env or {**os.environ, "PYTHONPATH": str(ROOT)})


def summary(out: Path) -> dict:
    with open(out / "batch.csv", newline="") as fh:
        return {r["item"]: r for r in csv.DictReader(fh)}


def test_names_stay_unique_and_inputs_expand(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        sphere_file(tmp_path / sub / "scan.pts")
    sphere_file(tmp_path / "a" / "scan.xyz")
    paths = batch.expand_inputs([str(tmp_path / "a"), str(tmp_path / "b" / "*.pts"),
                                 str(tmp_path / "a" / "scan.pts")])
    assert [p.name for p in paths] == ["scan.pts", "scan.xyz", "scan.pts"]
    names = batch.item_names(paths)
    assert names == ["a_scan_pts", "a_scan_xyz", "b_scan"], names
    with pytest.raises(Exception, match="matches no file"):
        batch.expand_inputs([str(tmp_path / "none*.pts")])


def test_local_batch_reports_every_item_and_resumes(tmp_path):
    folder = inputs(tmp_path / "in")
    out = tmp_path / "out"
    args = [str(folder), "--out", str(out), "--method", "tangent", "--resolution", "48",
            "--json", "--parallel", "2"]
    first = run(args)
    assert first.returncode == 1, first.stderr  # one item failed
    result = json.loads(first.stdout)
    assert result["items"] == 4 and result["done"] == 3 and result["failed"] == 1
    rows = summary(out)
    assert set(rows) == {"s0", "s1", "s2", "broken"}
    assert "line 2" in rows["broken"]["error"] and rows["broken"]["status"] == "failed"
    for i in range(3):
        assert rows[f"s{i}"]["status"] == "done" and int(rows[f"s{i}"]["faces"]) > 1000
        record = json.loads((out / f"s{i}.json").read_text())
        assert record["input_file"]["sha256"] and record["settings_hash"]
        assert record["worker"] and record["report"]["faces"] == int(rows[f"s{i}"]["faces"])
        mesh = pointio.read_mesh(out / f"s{i}.ply")
        r = np.linalg.norm(mesh.vertices, axis=1)
        assert abs(np.median(r) - (1 + i)) < 0.05 * (1 + i)  # each its own cloud
    assert "| s0 | done | tangent |" in (out / "batch.md").read_text()

    # the rerun redoes only what is not up to date: the broken item, and one whose input
    # changed; a touched but unchanged input stays up to date (its hash decides)
    (folder / "broken.pts").write_text("")
    sphere_file(folder / "s1.pts", seed=9, radius=5.0)
    os.utime(folder / "s2.pts")
    stamp = (out / "s0.ply").stat().st_mtime_ns
    second = json.loads(run(args).stdout)
    rows = summary(out)
    assert rows["s0"]["status"] == "up to date" and rows["s2"]["status"] == "up to date"
    assert rows["s1"]["status"] == "done" and rows["broken"]["status"] == "failed"
    assert (out / "s0.ply").stat().st_mtime_ns == stamp
    assert second["up to date"] == 2
    # other settings: everything again
    third = json.loads(run([a if a != "48" else "40" for a in args]).stdout)
    assert third.get("up to date", 0) == 0 and third["done"] == 3


def test_an_item_may_not_be_written_over_its_input(tmp_path):
    sphere_file(tmp_path / "s.ply")
    proc = run([str(tmp_path / "s.ply"), "--out", str(tmp_path), "--method", "tangent"])
    assert proc.returncode == 1 and "is an input and would be an output" in proc.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cmd, log: Path, env):
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)


def _wait_workers(address: str, count: int, timeout: float = 60):
    from distributed import Client

    with Client(address, timeout="30s") as client:
        client.wait_for_workers(count, timeout=timeout)


@pytest.fixture
def cluster(tmp_path):
    """A real ``dask scheduler`` and worker processes on localhost; yields a starter of
    workers, the address, and the processes."""
    if not DASK.exists():
        pytest.skip("the dask command is not installed here")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_start([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                     "--no-dashboard"], tmp_path / "scheduler.log", env)]

    def worker(name, nthreads=1, memory=8e9):
        p = _start([str(DASK), "worker", address, "--name", name, "--nthreads", str(nthreads),
                    "--resources", f"memory={memory:.0f}", "--no-dashboard", "--no-nanny",
                    "--memory-limit", "0"], tmp_path / f"{name}.log", env)
        procs.append(p)
        return p

    yield address, worker, env
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=30)


@pytest.mark.slow
def test_scheduler_and_two_workers_one_killed_mid_batch(tmp_path, cluster):
    address, worker, env = cluster
    w1, w2 = worker("w1"), worker("w2")
    _wait_workers(address, 2)
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(8):
        sphere_file(folder / f"s{i}.pts", n=3000, seed=i)
    (folder / "broken.pts").write_text("nan nan nan 0 0 1\n" * 10)
    out = tmp_path / "out"
    args = [str(folder), "--out", str(out), "--scheduler", address, "--method", "tangent",
            "--resolution", "200", "--no-adaptive", "--retries", "2", "--json"]
    proc = subprocess.Popen([sys.executable, "-m", "blender_sdf_recon", "batch", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=env)
    deadline = time.monotonic() + 240
    while not list(out.glob("s*.json")) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert list(out.glob("s*.json")), "no item finished"
    os.killpg(w2.pid, signal.SIGKILL)  # the worker dies mid-batch, its running item with it
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 1, stderr  # the broken item
    rows = summary(out)
    assert len(rows) == 9
    assert rows["broken"]["status"] == "failed" and "NaN" in rows["broken"]["error"]
    for i in range(8):  # every good item has its mesh, whichever worker ran it
        assert rows[f"s{i}"]["status"] == "done", rows[f"s{i}"]
        assert pointio.read_mesh(out / f"s{i}.ply").num_faces > 1000
    workers = {rows[f"s{i}"]["worker"].split(" on ")[0] for i in range(8)}
    assert "w1" in workers
    assert not list(out.glob(".*")), "temporaries left behind"
    # the rerun does only what was missing: the broken item
    again = json.loads(run(args, env=env).stdout)
    assert again["up to date"] == 8 and again["failed"] == 1 and again.get("done", 0) == 0
    w1.poll()
    assert w1.returncode is None


@pytest.mark.slow
def test_two_big_items_never_run_side_by_side(tmp_path, cluster):
    address, worker, env = cluster
    worker("big", nthreads=2, memory=10e9)
    _wait_workers(address, 1)
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(2):
        sphere_file(folder / f"s{i}.pts", n=4000, seed=i)

    def spans(item_gb, out):
        args = [str(folder), "--out", str(out), "--scheduler", address, "--method",
                "tangent", "--resolution", "192", "--no-adaptive", "--item-memory-gb",
                str(item_gb), "--json"]
        proc = run(args, env=env)
        assert proc.returncode == 0, proc.stderr
        records = [json.loads((out / f"s{i}.json").read_text()) for i in range(2)]
        return sorted((r["started"], r["ended"]) for r in records)

    (a0, a1), (b0, b1) = spans(6 * 1e9 / 1024**3, tmp_path / "big")  # 6 GB each of 10
    assert b0 >= a1, "two 6 GB items ran together on a 10 GB worker"
    (a0, a1), (b0, b1) = spans(1e9 / 1024**3, tmp_path / "small")  # 1 GB each: together
    assert b0 < a1, "the control: small items should overlap on a two-thread worker"
    # one that fits no worker fails at once, with the numbers
    proc = run([str(folder), "--out", str(tmp_path / "huge"), "--scheduler", address,
                "--method", "tangent", "--item-memory-gb", "50", "--json"], env=env)
    assert proc.returncode == 1
    rows = summary(tmp_path / "huge")
    assert "more than any worker offers" in rows["s0"]["error"]


def test_a_scheduler_whose_workers_declare_no_memory_is_refused(tmp_path):
    if not DASK.exists():
        pytest.skip("the dask command is not installed here")
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as local:
        sphere_file(tmp_path / "s.pts")
        with pytest.raises(Exception, match="--resources memory=BYTES"):
            batch.connect(local.scheduler_address, None, None)
