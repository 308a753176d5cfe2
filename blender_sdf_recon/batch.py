"""Batch reconstruction on Dask distributed: many clouds, one command, nothing lost.

    python -m blender_sdf_recon batch scans/ more/*.laz --method poisson --out meshes/
    python -m blender_sdf_recon batch scans/ --out meshes/ --scheduler tcp://HOST:8786

**Where it runs.** By default an in-process ``distributed.LocalCluster``: one worker process
with one thread per core and a ``memory`` resource of :data:`USABLE_MEMORY` of the machine's
memory. On an existing cluster (``--scheduler``), each worker must be started with its
``memory`` resource, in bytes (``dask worker tcp://HOST:8786 --nthreads 4 --resources
memory=16e9``), which the batch checks before it submits anything.

**Memory.** Each item asks Dask for ``memory`` = its job's estimate (the point count read from
the file's header or sampled from its size, and the whole job's estimate of
:func:`.core.meshing.budget.estimate_job` at the automatic or given resolution, plus the
process's own :data:`PROCESS_BYTES`), or ``--item-memory-gb``. Dask runs a task only where the
worker's ``memory`` left covers it, so two 8 GB items never run side by side on a worker of
16 GB; an item that needs more than any worker has is failed at once, with the numbers.

**Each item** is one ``python -m blender_sdf_recon reconstruct`` process started by a worker
thread (the worker only waits on it: a crash, a leak or an out-of-memory kill ends that item,
not the worker; the process is told to die with its worker). It writes the mesh atomically and
then ``<name>.json``, the item's record: the settings hash, the input's size, time and SHA-256,
the run's report and timings, the worker. A rerun skips every item whose record matches (same
settings, same input file, mesh present) and redoes the rest, so a killed batch resumes.

**Failures.** An item whose reconstruction refuses its input (a bad file: exit code 1 with the
project's one-line error) is reported at once: it would fail the same way again. A crash
(a signal, an out-of-memory kill, a worker that died) is retried ``--retries`` times (Dask's
``retries`` and its rescheduling of a dead worker's tasks), then reported. The batch always
goes on; it ends with ``batch.csv`` and ``batch.md`` in the output folder (item, status,
method, faces, seconds, error, worker) and exit code 0 only when every item has its mesh.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .core.errors import SDFReconError

#: share of the machine's memory the default local cluster offers its items
USABLE_MEMORY = 0.8
#: what one reconstruct process costs before its job (Python, numpy, scipy, the package)
PROCESS_BYTES = 400 << 20
#: exit codes of a reconstruct process that mean "this input/setting is refused" (retrying
#: would fail the same way): the CLI's error exit and argparse's
REFUSED_CODES = (1, 2)
#: columns of batch.csv / batch.md
COLUMNS = ("item", "status", "method", "faces", "seconds", "error", "worker")


class ItemCrashed(RuntimeError):
    """A reconstruct process that ended without its answer (a signal, an out-of-memory kill):
    Dask retries the task."""


@dataclass
class Item:
    input: str
    name: str
    mesh: str
    record: str
    memory: int = 0
    fingerprint: dict = field(default_factory=dict)
    method: str = ""


# --------------------------------------------------------------------------------------------
# inputs


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files, folders (their point files, not recursing) and glob patterns -> existing point
    files, each once, in the order given (sorted within a folder or pattern)."""
    from .core.io.pointio import POINT_SUFFIXES

    found: list[Path] = []
    seen = set()
    for text in inputs:
        p = Path(text)
        if p.is_dir():
            paths = sorted(q for q in p.iterdir() if q.suffix.lower() in POINT_SUFFIXES
                           and q.is_file())
            if not paths:
                raise SDFReconError(f"'{text}' holds no point files ({', '.join(POINT_SUFFIXES)})"
                                    ".")
        elif p.exists():
            paths = [p]
        elif glob.has_magic(text):
            paths = sorted(Path(q) for q in glob.glob(text, recursive=True)
                           if Path(q).is_file())
            if not paths:
                raise SDFReconError(f"'{text}' matches no file.")
        else:
            raise SDFReconError(f"'{text}': no such file, folder or pattern.")
        for q in paths:
            key = q.resolve()
            if key not in seen:
                seen.add(key)
                found.append(q)
    return found


def item_names(paths: list[Path]) -> list[str]:
    """A unique output name per input: its stem, with as many parent folders as it takes to
    tell it from inputs of the same stem elsewhere (``a/scan.pts``, ``b/scan.pts`` ->
    ``a_scan``, ``b_scan``), and its suffix when a file of the same stem sits beside it
    (``scan.pts``, ``scan.xyz`` -> ``scan_pts``, ``scan_xyz``)."""
    bases = [p.resolve().with_suffix("") for p in paths]
    names = []
    for i, (p, base) in enumerate(zip(paths, bases, strict=True)):
        others = [b for j, b in enumerate(bases) if j != i and b != base]
        depth = 1
        while depth < len(base.parts):
            name = "_".join(base.parts[-depth:])
            if not any("_".join(b.parts[-depth:]) == name for b in others):
                break
            depth += 1
        name = "_".join(base.parts[-depth:])
        if any(b == base for j, b in enumerate(bases) if j != i):
            name += "_" + p.suffix.lstrip(".").lower()
        names.append(name)
    return names


def fingerprint(path: Path, full_hash: bool = True) -> dict:
    st = path.stat()
    out = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if full_hash:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        out["sha256"] = h.hexdigest()
    return out


def estimate_points(path: Path) -> int:
    """The point count, from the header where the format has one (PLY, LAS/LAZ, E57), else
    from the file's size and the length of its first lines (text)."""
    suffix = path.suffix.lower()
    size = path.stat().st_size
    try:
        if suffix in (".las", ".laz"):
            import laspy

            with laspy.open(str(path)) as fh:
                return int(fh.header.point_count)
        if suffix == ".e57":
            import pye57

            e57 = pye57.E57(str(path))
            return int(sum(e57.get_header(i).point_count for i in range(e57.scan_count)))
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
        if suffix == ".ply":
            for line in head.split(b"\n"):
                words = line.split()
                if words[:2] == [b"element", b"vertex"] and len(words) == 3:
                    return int(words[2])
        lines = head.count(b"\n")
        return max(1, int(size / max(len(head) / max(lines, 1), 1)))
    except Exception:  # a broken file: the item's own run says what is wrong with it
        return max(1, size // 24)


def memory_estimate(path: Path, settings) -> int:
    """Bytes the item's process needs at its peak (see the module docstring)."""
    import numpy as np

    from .core.meshing import budget
    from .core.meshing.grid import make_grid

    n = estimate_points(path)
    box = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # the resolution depends on n only
    resolved = budget.resolved(settings, box, n)
    grid = make_grid(box, resolved.resolution, resolved.padding)
    need = budget.job_total(budget.estimate_job(n, grid, resolved))
    return int(min(need, settings.max_memory_gb * 1024**3)) + PROCESS_BYTES


def settings_hash(settings, classes, suffix: str) -> str:
    text = json.dumps({"settings": settings.to_dict(), "classes": classes, "format": suffix,
                       "version": sys.modules[__package__].__version__}, sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def up_to_date(item: Item, digest: str) -> dict | None:
    """The item's record when it matches (same settings, same input, mesh present)."""
    try:
        record = json.loads(Path(item.record).read_text())
    except (OSError, ValueError):
        return None
    if (record.get("status") != "done" or record.get("settings_hash") != digest
            or not Path(item.mesh).is_file()):
        return None
    given = record.get("input_file", {})
    now = item.fingerprint
    if given.get("size") != now["size"]:
        return None
    if given.get("mtime_ns") != now["mtime_ns"]:  # touched: the content decides
        if given.get("sha256") != fingerprint(Path(item.input))["sha256"]:
            return None
    return record


# --------------------------------------------------------------------------------------------
# one item, on a worker


#: the reconstruct process's first lines: on Linux it asks for SIGKILL when the worker that
#: started it dies (PR_SET_PDEATHSIG; and leaves at once if that happened already), so that a
#: killed worker leaves no orphan writing its item beside the retry; then it is
#: ``python -m blender_sdf_recon``
_LAUNCH = """
import os, sys
parent = int(sys.argv.pop(1))
if sys.platform.startswith("linux"):
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").prctl(1, 9)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        raise SystemExit(137)
import runpy
sys.argv[0] = "blender_sdf_recon"
runpy.run_module("blender_sdf_recon", run_name="__main__", alter_sys=True)
"""


def run_item(item: dict, argv: list[str], digest: str, timeout: float | None = None) -> dict:
    """Reconstruct one item in its own process (on a Dask worker); returns its record.
    Raises :class:`ItemCrashed` for a run that ended without an answer (Dask retries it)."""
    try:
        from distributed import get_worker

        worker = get_worker().name or get_worker().address
    except (ImportError, ValueError):
        worker = "local"
    host = os.uname().nodename if hasattr(os, "uname") else ""
    cmd = [sys.executable, "-c", _LAUNCH, str(os.getpid()), "reconstruct", item["input"],
           "--out", item["mesh"], "--json", "--quiet", *argv]
    started = time.time()
    t0 = time.perf_counter()
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = package_root + os.pathsep + env.get("PYTHONPATH", "")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise ItemCrashed(f"took longer than {timeout:g} s (--item-timeout)") from None
    seconds = time.perf_counter() - t0
    base = {"input": item["input"], "mesh": item["mesh"], "settings_hash": digest,
            "input_file": item["fingerprint"], "worker": f"{worker} on {host}",
            "started": started, "seconds": seconds, "command": cmd[1:]}
    if proc.returncode == 0:
        try:
            report = json.loads(proc.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            raise ItemCrashed(f"exit 0 without its report: {proc.stdout[-300:]!r}") from None
        base["input_file"] = {**item["fingerprint"], **fingerprint(Path(item["input"]))}
        record = {**base, "status": "done", "method": item["method"], "faces": report.get("faces"),
                  "vertices": report.get("vertices"), "report": report,
                  "ended": time.time()}
        from .core.io import safeio

        safeio.write_json(item["record"], record, default=float)
        return record
    error = _error_line(proc.stderr)
    if proc.returncode in REFUSED_CODES and error:
        return {**base, "status": "failed", "method": item["method"], "error": error,
                "exit_code": proc.returncode,
                "ended": time.time()}
    how = (f"killed by {signal.Signals(-proc.returncode).name}" if proc.returncode < 0
           else f"exit code {proc.returncode}")
    raise ItemCrashed(f"{how}{': ' + error if error else ''}")


def _error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("error:")]
    return lines[-1][len("error:"):].strip() if lines else ""


# --------------------------------------------------------------------------------------------
# the batch


@dataclass
class Outcome:
    rows: list
    ok: bool
    summary: dict


def connect(scheduler: str | None, threads: int | None, memory_gb: float | None,
            echo=None):
    """(client, cluster or None, per-worker memory): an existing scheduler, or a local cluster
    of one worker process, ``threads`` threads (default: the cores) and ``memory`` resource."""
    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        info = client.scheduler_info()
        workers = info.get("workers", {})
        deadline = time.monotonic() + 30
        while not workers and time.monotonic() < deadline:
            time.sleep(0.5)
            workers = client.scheduler_info().get("workers", {})
        if not workers:
            client.close()
            raise SDFReconError(f"the scheduler at {scheduler} has no workers; start some with "
                                f"'dask worker {scheduler} --resources memory=BYTES'.")
        memory = {w: (v.get("resources") or {}).get("memory") for w, v in workers.items()}
        without = [w for w, m in memory.items() if not m]
        if len(without) == len(memory):
            client.close()
            raise SDFReconError(
                "no worker of the scheduler declares its memory resource, so no item could be "
                "placed; start the workers with --resources memory=BYTES (e.g. 'dask worker "
                f"{scheduler} --nthreads 4 --resources memory=16e9').")
        if without and echo:
            echo(f"batch: {len(without)} worker(s) without a memory resource get no items: "
                 f"{', '.join(without)}")
        return client, None, max(m for m in memory.values() if m)
    import psutil

    total = psutil.virtual_memory().total
    memory = int((memory_gb * 1024**3) if memory_gb else USABLE_MEMORY * total)
    threads = threads or os.cpu_count() or 1
    try:
        import bokeh  # noqa: F401

        dashboard = ":0"
    except ImportError:
        dashboard = None
    cluster = LocalCluster(n_workers=1, threads_per_worker=threads, processes=True,
                           resources={"memory": memory}, dashboard_address=dashboard,
                           memory_limit=0, silence_logs=50)
    cluster.has_dashboard = dashboard is not None  # (its link is formatted either way)
    return Client(cluster), cluster, memory


def run_batch(paths: list[Path], settings, argv: list[str], out: Path, *, classes=None,
              suffix: str = ".ply", scheduler: str | None = None, threads: int | None = None,
              memory_gb: float | None = None, item_memory_gb: float | None = None,
              retries: int = 1, item_timeout: float | None = None, echo=None,
              show_progress: bool = True) -> Outcome:
    """Reconstruct every path into ``out`` (see the module docstring); returns the table."""
    from .core.io import safeio

    out.mkdir(parents=True, exist_ok=True)
    digest = settings_hash(settings, classes, suffix)
    names = item_names(paths)
    items = [Item(str(p.resolve()), n, str(out / f"{n}{suffix}"), str(out / f"{n}.json"),
                  fingerprint=fingerprint(p, full_hash=False), method=settings.method)
             for p, n in zip(paths, names, strict=True)]
    outputs = {Path(i.mesh).resolve() for i in items} | {Path(i.record).resolve() for i in items}
    clash = [i.input for i in items if Path(i.input).resolve() in outputs]
    if clash:
        raise SDFReconError(f"'{clash[0]}' is an input and would be an output; write to "
                            "another --out folder.")
    rows: dict[str, dict] = {}
    todo = []
    for item in items:
        record = up_to_date(item, digest)
        if record is not None:
            rows[item.name] = _row(item, record, "up to date")
        else:
            todo.append(item)
    if echo and rows:
        echo(f"batch: {len(rows)} of {len(items)} item(s) up to date (their records match); "
             f"{len(todo)} to do")
    if todo:
        client, cluster, capacity = connect(scheduler, threads, memory_gb, echo)
        try:
            if echo and cluster is not None and cluster.has_dashboard:
                echo(f"batch: Dask dashboard at {client.dashboard_link}")
            _submit_all(client, todo, settings, argv, digest, capacity, item_memory_gb, retries,
                        item_timeout, rows, echo if show_progress else None)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[i.name] for i in items]
    _write_summary(out, ordered, safeio)
    ok = all(r["status"] in ("done", "up to date") for r in ordered)
    counts = {}
    for r in ordered:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return Outcome(ordered, ok, {"items": len(ordered), **counts, "out": str(out),
                                 "csv": str(out / "batch.csv"), "md": str(out / "batch.md")})


def _submit_all(client, todo, settings, argv, digest, capacity, item_memory_gb, retries,
                item_timeout, rows, echo):
    from distributed import as_completed

    futures = {}
    for item in todo:
        need = (int(item_memory_gb * 1024**3) if item_memory_gb
                else memory_estimate(Path(item.input), settings))
        item.memory = need
        if need > capacity:
            rows[item.name] = _row(item, {"method": item.method, "error": (
                f"needs about {need / 1024**3:.1f} GB, more than any worker offers "
                f"({capacity / 1024**3:.1f} GB); lower --resolution or give the workers more "
                "memory")}, "failed")
            continue
        future = client.submit(run_item, item.__dict__, argv, digest, item_timeout,
                               key=f"reconstruct-{item.name}-{digest}", retries=retries,
                               resources={"memory": need}, pure=False)
        futures[future] = item
    watch = _Watch(len(todo), len(todo) - len(futures), echo, client)
    watch.start()
    try:
        for future in as_completed(list(futures)):
            item = futures[future]
            try:
                record = future.result()
            except Exception as exc:  # the crash after its retries, or a worker that died
                text = str(exc) or type(exc).__name__
                if type(exc).__name__ == "KilledWorker":
                    text = f"its worker died {retries + 1} or more times while running it"
                record = {"error": text, "worker": "", "method": item.method}
                rows[item.name] = _row(item, record, "failed")
                watch.failed += 1
                continue
            status = record["status"]
            rows[item.name] = _row(item, record, status)
            if status == "done":
                watch.done += 1
            else:
                watch.failed += 1
    finally:
        watch.stop()


def _row(item: Item, record: dict, status: str) -> dict:
    return {"item": item.name, "status": status, "method": record.get("method", ""),
            "faces": record.get("faces") if record.get("faces") is not None else "",
            "seconds": round(record["seconds"], 2) if record.get("seconds") else "",
            "error": record.get("error", ""), "worker": record.get("worker", ""),
            "input": item.input, "mesh": item.mesh if status in ("done", "up to date") else ""}


def _write_summary(out: Path, rows: list[dict], safeio) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for r in rows:
        writer.writerow([r[c] for c in COLUMNS])
    safeio.write_text(out / "batch.csv", buf.getvalue())
    md = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        md.append("| " + " | ".join(str(r[c]).replace("|", "\\|") for c in COLUMNS) + " |")
    safeio.write_text(out / "batch.md", "\n".join(md) + "\n")


class _Watch:
    """The terminal's progress line: items done / failed / running, and the ETA."""

    def __init__(self, total: int, failed: int, echo, client):
        self.total, self.done, self.failed = total, 0, failed
        self.echo, self.client = echo, client
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()

    def start(self):
        if self.echo:
            self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if self.echo:
            self._print(final=True)

    def _running(self) -> int:
        try:
            return sum(len(v) for v in self.client.processing().values())
        except Exception:
            return 0

    def line(self, running: int) -> str:
        finished = self.done + self.failed
        elapsed = time.monotonic() - self.t0
        width = 24
        fill = int(width * finished / max(self.total, 1))
        eta = ""
        if 0 < finished < self.total:
            left = elapsed / finished * (self.total - finished)
            eta = f", ETA {int(left // 60)}m{int(left % 60):02d}s"
        return (f"[{'#' * fill}{'-' * (width - fill)}] {finished}/{self.total}: "
                f"{self.done} done, {self.failed} failed, {running} running, "
                f"{elapsed:.0f} s{eta}")

    def _print(self, final=False):
        text = self.line(0 if final else self._running())
        if self.tty:
            sys.stderr.write("\r" + text + ("\n" if final else ""))
            sys.stderr.flush()
        else:
            self.echo(text)

    def _run(self):
        period = 0.5 if self.tty else 5.0
        while not self._stop.wait(period):
            self._print()


# --------------------------------------------------------------------------------------------
# command line


def settings_argv(ns) -> list[str]:
    """The reconstruct options given to ``batch``, as a reconstruct command line."""
    from .core import settings as S

    argv = []
    if ns.estimate_normals:
        argv.append("--estimate-normals")
    if ns.repair_normals:
        argv.append("--repair-normals")
    groups = [(None, S.ReconstructionSettings)] + list(S.GROUPS.items())
    for group, cls in groups:
        for f, meta in S.iter_fields(cls):
            value = getattr(ns, f"{group}.{f.name}" if group else f.name, None)
            if value is None:
                continue
            flag = S.option(f.name, meta)
            if isinstance(f.default, bool):
                argv.append(flag if value else "--no-" + flag[2:])
            else:
                argv += [flag, str(value)]
    if ns.classes:
        argv += ["--classes", ",".join(str(c) for c in ns.classes)]
    return argv


def add_parser(sub, add_settings_arguments, parse_classes, settings_from_args, echo) -> None:
    """The ``batch`` subcommand, with the command line's own helpers passed in (so that this
    module does not import the command line that imports it)."""
    bat = sub.add_parser(
        "batch", help="reconstruct many clouds on Dask (a local cluster or yours)",
        description="Reconstruct every input (files, folders, glob patterns) into --out, one "
                    "mesh and one record each, on Dask distributed; a rerun skips what is up "
                    "to date. Every reconstruct option applies to each item.")
    bat.add_argument("inputs", nargs="+", help="point files, folders of them, or patterns")
    bat.add_argument("--out", "-o", required=True, help="output folder")
    bat.add_argument("--format", choices=("ply", "obj"), default="ply",
                     help="mesh format (default: ply)")
    bat.add_argument("--scheduler", help="an existing Dask scheduler, tcp://HOST:8786 "
                                         "(default: a local cluster on this machine)")
    bat.add_argument("--parallel", type=int, help="local cluster: items at a time at most "
                                                 "(default: the cores)")
    bat.add_argument("--memory-gb", type=float, help="local cluster: memory the items may use "
                                                     f"together (default: {USABLE_MEMORY:.0%} "
                                                     "of the machine's)")
    bat.add_argument("--item-memory-gb", type=float,
                     help="memory each item reserves (default: its job's estimate)")
    bat.add_argument("--retries", type=int, default=1,
                     help="times a crashed item (signal, out of memory, dead worker) is tried "
                          "again (default: 1); a refused input is not retried")
    bat.add_argument("--item-timeout", type=float, help="seconds an item may take")
    bat.add_argument("--classes", type=parse_classes, metavar="CODES",
                     help="LAS/LAZ only: classification codes to keep, e.g. 2,6")
    bat.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    bat.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    add_settings_arguments(bat)
    bat.set_defaults(func=lambda ns: cmd_batch(ns, settings_from_args, echo))


def cmd_batch(ns, settings_from_args, echo_line) -> int:
    settings = settings_from_args(ns)
    if ns.retries < 0:
        raise SDFReconError(f"--retries is {ns.retries}; give 0 or more.")
    paths = expand_inputs(ns.inputs)
    out = Path(ns.out)
    echo = None if ns.quiet else echo_line
    outcome = run_batch(paths, settings, settings_argv(ns), out, classes=ns.classes,
                        suffix="." + ns.format, scheduler=ns.scheduler, threads=ns.parallel,
                        memory_gb=ns.memory_gb, item_memory_gb=ns.item_memory_gb,
                        retries=ns.retries, item_timeout=ns.item_timeout, echo=echo,
                        show_progress=not ns.quiet)
    if ns.json:
        print(json.dumps({**outcome.summary, "rows": outcome.rows}, default=str))
    else:
        s = outcome.summary
        print(f"{s['items']} item(s): {s.get('done', 0)} done, {s.get('up to date', 0)} up to "
              f"date, {s.get('failed', 0)} failed; {s['md']}")
        for r in outcome.rows:
            if r["status"] == "failed":
                print(f"failed: {r['item']}: {r['error']}", file=sys.stderr)
    return 0 if outcome.ok else 1
