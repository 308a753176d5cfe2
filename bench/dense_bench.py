"""Dense clouds: the project's Poisson at its defaults against Open3D's screened Poisson.

    .venv/bin/python bench/dense_bench.py [--points 1000000] [--depths 9 10]
        [--rows NAME=ARGS ...] [--args "ARGS" ...] [--shape NAME | --mesh PATH]
        [--score-samples 1000000] [--repeat 1] [--skip-open3d] [--open3d-trim Q]
        [--no-floor] [--timeout S] [--keep DIR] [--json PATH] [--doc SECTION]

Issue 16's table. ``--points`` points are drawn area-uniformly (seeded) on a ground-truth mesh,
each with its face's exact normal: by default the Stanford bunny of ../shared/data/bunny_gt.ply
(read with the project's own reader, never copied into the repository), or with ``--shape`` a
shape the project makes itself (core.data.shapes.reference_mesh). They go to a temporary binary PLY
(positions double, normals float, what core.write_points_ply writes and the CLI reads) and,
for Open3D, an .npz of the very same values.

Every run is a fresh process, so that its memory is its own: the project's CLI
(``python -m blender_sdf_recon reconstruct IN --method poisson --out OUT.ply --json --quiet``
followed by each row's ARGS, passed through unchanged: ``--rows "defaults=" "r512=--resolution
512"``; ``--args "--resolution auto"`` adds a row named by its arguments) and Open3D's
``create_from_point_cloud_poisson(depth=D)`` in the side venv (bench/open3d_worker.py, built by
bench/setup_open3d.sh). Without ``--rows``/``--args`` the project runs once, at its defaults.

- wall s: the whole process (Python start, imports, reading the file, the solve, meshing,
  writing the mesh), best of ``--repeat``
- solve s: the method's own solve phase: ``timings.solve`` of the CLI's --json report, Open3D's
  ``create_from_point_cloud_poisson`` call
- peak GB: the process's maximum resident set (``ru_maxrss`` of the children of a small
  wrapper process, so the bench's own memory is not carried over through fork), the largest of
  the repeats
- Chamfer %diag and NC: core.eval.metrics.evaluate with ``--score-samples`` samples on each surface:
  the mean of the two one-sided mean distances (exact point-to-triangle distances, not distances
  between samples) as a percentage of the ground truth's bounding-box diagonal, and the normal
  consistency; beside them the mesh-to-truth error split in two (``near %diag``: the mean over
  the mesh within 0.2 % of the diagonal of the truth, the surface along the points; ``far area
  %``: how much of the mesh lies farther, surface invented across holes). Two floor rows: the
  ground truth scored against itself (seeds 0 and 1; with exact distances its Chamfer is 0 up
  to rounding: sampling adds no bias) and what sampling does add, the spread: the first row
  scored again with other seeds, |difference|.

Open3D's mesh is scored whole (no density trim), as bench/run_all.py and bench/normals_bench.py
score it; ``--open3d-trim 0.05`` removes the vertices below that density quantile first.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import OPEN3D_PYTHON, ROOT, SHARED, machine, open3d_available, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.io import meshio
from blender_sdf_recon.core.meshing.mesh import MeshDistance

PROJECT_PYTHON = ROOT / ".venv" / "bin" / "python"
WORKER = ROOT / "bench" / "open3d_worker.py"

# A small process between the bench and each run: Linux carries ru_maxrss over fork+exec, so
# the run's peak would include the (large) bench's; forked from this wrapper it includes ~10 MB.
WRAPPER = """
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
rc = subprocess.call(sys.argv[2:])
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # KiB on Linux
with open(sys.argv[1], "w") as fh:
    json.dump({"rc": rc, "wall": wall, "peak": peak}, fh)
"""


def measured(cmd: list[str], tmp: Path, timeout: float | None) -> dict:
    """Run ``cmd`` in a fresh process: rc, wall seconds, peak RSS bytes, stdout, stderr."""
    stats, out, err = tmp / "run.json", tmp / "run.out", tmp / "run.err"
    for f in (stats, out, err):
        f.unlink(missing_ok=True)
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen([sys.executable, "-c", WRAPPER, str(stats), *cmd], stdout=fo,
                                stderr=fe, cwd=ROOT, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the wrapper's own session: it and its run
            proc.wait()
            return {"rc": "timeout", "wall": float(timeout), "peak": None,
                    "stdout": out.read_text(errors="replace"),
                    "stderr": err.read_text(errors="replace")}
    result = json.loads(stats.read_text())
    result["stdout"] = out.read_text(errors="replace")
    result["stderr"] = err.read_text(errors="replace")
    return result


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except ValueError:
            continue
        if isinstance(value, dict):
            return value
    return {}


def ground_truth(ns) -> tuple[str, core.Mesh]:
    if ns.shape:
        return (f"{ns.shape} (core.data.shapes.reference_mesh, grid {ns.shape_resolution})",
                shapes.reference_mesh(ns.shape, resolution=ns.shape_resolution))
    path = Path(ns.mesh) if ns.mesh else SHARED / "bunny_gt.ply"
    return path.name, meshio.read_any_mesh(path)


def repeated(ns, cmd, tmp, read_run) -> dict:
    """``cmd`` run ``--repeat`` times: best wall and solve, largest peak, the last run's mesh."""
    runs = []
    for _ in range(ns.repeat):
        run = measured(cmd, tmp, ns.timeout)
        if run["rc"] != 0:
            tail = (run["stderr"].strip() or run["stdout"].strip())[-600:]
            return {"error": f"exit {run['rc']}: {tail}", "wall": run["wall"],
                    "peak": run["peak"]}
        run.update(read_run(run))
        runs.append(run)
    best = {"wall": min(r["wall"] for r in runs), "peak": max(r["peak"] for r in runs),
            "solve": min((r["solve"] for r in runs if r.get("solve") is not None), default=None),
            "mesh": runs[-1]["mesh"], "detail": runs[-1].get("detail", {})}
    return best


#: the near/far split of the mesh-to-truth distances, as a fraction of the truth's diagonal
#: (0.2 %: about 3 voxels of a 1,024 grid on the bunny)
NEAR = 0.002


def score(mesh, gt, ns, seed=0) -> dict:
    t0 = time.perf_counter()
    m = metrics.evaluate(mesh, gt, samples=ns.score_samples, emd_samples=0, seed=seed)
    # where the mesh-to-truth error comes from: the surface along the points (near) and the
    # surface a method invents across holes (far), from a sample of their own
    pts, _ = core.sample_surface(mesh, 200_000, seed + 7)
    d, _, _ = MeshDistance(gt).query(pts)
    cut = NEAR * gt.diagonal()
    near = d <= cut
    m["near_mean_rel"] = float(d[near].mean() / gt.diagonal()) if near.any() else float("nan")
    m["far_area_share"] = float(1 - near.mean())
    m["score_seconds"] = time.perf_counter() - t0
    return m


def project_rows(ns) -> list[tuple[str, str]]:
    rows = []
    for spec in ns.rows or []:
        name, _, args = spec.partition("=")
        rows.append((name.strip() or "defaults", args.strip()))
    for args in ns.args or []:
        rows.append((args.strip() or "defaults", args.strip()))
    return rows or [("defaults", "")]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--depths", type=int, nargs="*", default=[9, 10],
                        help="Open3D octree depths, one row each (none: no Open3D rows)")
    parser.add_argument("--rows", nargs="+", metavar="NAME=ARGS",
                        help='project rows: a name and CLI arguments passed through unchanged, '
                             'e.g. "defaults=" "r512=--resolution 512"')
    parser.add_argument("--args", action="append", metavar="ARGS",
                        help="one more project row with these CLI arguments (repeatable)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--shape", choices=sorted(shapes.SHAPES),
                        help="a shape the project makes instead of the bunny")
    source.add_argument("--mesh", help="another ground-truth mesh (.ply/.obj/.stl/.off)")
    parser.add_argument("--shape-resolution", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0, help="seed of the points")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="several clouds (seeds of the points): every row is run on each, "
                             "the table gives the mean and spread over them, and each of our "
                             "rows gets a verdict against each Open3D row from the paired "
                             "differences: better or worse only beyond twice their standard "
                             "error, a tie within it")
    parser.add_argument("--score-samples", type=int, default=1_000_000,
                        help="samples on each surface for Chamfer and NC")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--skip-open3d", action="store_true")
    parser.add_argument("--open3d-trim", type=float, default=0.0,
                        help="remove Open3D's vertices below this density quantile (0: none)")
    parser.add_argument("--no-floor", action="store_true", help="skip the two floor rows")
    parser.add_argument("--timeout", type=float, default=None, help="seconds per run")
    parser.add_argument("--keep", help="keep the cloud and meshes in this folder")
    parser.add_argument("--json", help="write every number (timings, metrics) here")
    parser.add_argument("--doc", metavar="SECTION",
                        help="write the table into docs/benchmarks.md between "
                             "<!-- bench:SECTION --> markers")
    ns = parser.parse_args()
    if ns.repeat < 1:
        parser.error("--repeat must be at least 1")
    use_open3d = bool(ns.depths) and not ns.skip_open3d
    if use_open3d and not open3d_available():
        print("Open3D rows skipped: bench/setup_open3d.sh has not built .venv-open3d",
              file=sys.stderr)
        use_open3d = False
    python = str(PROJECT_PYTHON if PROJECT_PYTHON.exists() else sys.executable)
    print(machine(), flush=True)

    gt_name, gt = ground_truth(ns)
    print(f"ground truth {gt_name}: {gt.num_faces:,} faces, diagonal {gt.diagonal():.4g}",
          flush=True)
    tmp_ctx = tempfile.TemporaryDirectory(prefix="sdf_dense_")
    tmp = Path(ns.keep) if ns.keep else Path(tmp_ctx.name)
    tmp.mkdir(parents=True, exist_ok=True)
    seeds = ns.seeds or [ns.seed]
    by_seed = {}
    for seed in seeds:
        ns.seed = seed
        by_seed[seed] = run_cloud(ns, gt, tmp, python, use_open3d, keep_mesh=seed == seeds[0])
    ns.seed = seeds[0]
    results = by_seed[seeds[0]]
    if len(seeds) > 1:
        write_spread(ns, gt_name, by_seed, use_open3d)
        tmp_ctx.cleanup()
        return
    write_single(ns, gt, gt_name, results, use_open3d)
    tmp_ctx.cleanup()


def run_cloud(ns, gt, tmp, python, use_open3d, keep_mesh=True) -> list[dict]:
    """Every row on the cloud of seed ``ns.seed``, scored."""
    t0 = time.perf_counter()
    points, normals = core.sample_surface(gt, ns.points, ns.seed)
    normals = normals.astype(np.float32)  # what the PLY holds, so both methods get the same
    cloud_ply, cloud_npz = tmp / "cloud.ply", tmp / "cloud.npz"
    core.write_points_ply(cloud_ply, points, normals)
    if use_open3d:
        np.savez(cloud_npz, points=points, normals=normals.astype(np.float64))
    del points, normals
    print(f"sampled {ns.points:,} points in {time.perf_counter() - t0:.1f} s "
          f"({cloud_ply.stat().st_size / 1e6:.0f} MB PLY)", flush=True)

    results = []

    def run_project(name, args):
        out = tmp / f"project-{len(results)}.ply"
        cmd = [python, "-m", "blender_sdf_recon", "reconstruct", str(cloud_ply), "--method",
               "poisson", "--out", str(out), "--json", "--quiet", *shlex.split(args)]

        def read(run):
            report = last_json(run["stdout"])
            timings = report.get("timings", {})
            return {"solve": timings.get("solve"), "mesh": core.read_mesh(out),
                    "detail": {"timings": timings, "report": {k: v for k, v in report.items()
                                                              if k != "timings"}}}
        return {"row": f"ours: {name}", "args": args, "cmd": shlex.join(cmd),
                **repeated(ns, cmd, tmp, read)}

    def run_open3d(depth):
        out = tmp / f"open3d-{depth}.npz"
        cmd = [str(OPEN3D_PYTHON), str(WORKER), str(cloud_npz), str(out), "--depth", str(depth),
               "--trim", str(ns.open3d_trim)]

        def read(run):
            data = np.load(out)
            return {"solve": float(data["seconds"]),
                    "mesh": core.Mesh(data["vertices"], data["triangles"]),
                    "detail": {"version": str(data["version"]),
                               "trimmed_vertices": int(data["trimmed"])}}
        return {"row": f"Open3D depth {depth}", "cmd": shlex.join(cmd),
                **repeated(ns, cmd, tmp, read)}

    jobs = [lambda n=n, a=a: run_project(n, a) for n, a in project_rows(ns)]
    if use_open3d:
        jobs += [lambda d=d: run_open3d(d) for d in ns.depths]
    for job in jobs:
        r = job()
        if "error" in r:
            print(f"{r['row']}: FAILED {r['error']}", flush=True)
        else:
            r["metrics"] = score(r["mesh"], gt, ns)
            r["faces"] = r["mesh"].num_faces
            print(f"{r['row']}: wall {r['wall']:.1f} s, solve {r['solve'] or 0:.1f} s, peak "
                  f"{r['peak'] / 1e9:.2f} GB, {r['faces']:,} faces, Chamfer "
                  f"{100 * r['metrics']['chamfer_l1_rel']:.4f} %, NC "
                  f"{r['metrics']['normal_consistency']:.4f}, near mean "
                  f"{100 * r['metrics']['near_mean_rel']:.5f} %, far area "
                  f"{100 * r['metrics']['far_area_share']:.2f} % (scored in "
                  f"{r['metrics']['score_seconds']:.0f} s)", flush=True)
            if not keep_mesh or any("metrics" in done for done in results):
                del r["mesh"]  # only the first scored mesh is kept (the floor rescores it)
        results.append(r)
    return results


def write_single(ns, gt, gt_name, results, use_open3d) -> None:
    floors = []
    if not ns.no_floor:
        m = score(gt, gt, ns)
        floors.append(["floor: truth vs itself (seeds 0, 1)", 100 * m["chamfer_l1_rel"],
                       m["normal_consistency"]])
        first = next((r for r in results if "metrics" in r), None)
        if first is not None:
            again = score(first["mesh"], gt, ns, seed=ns.seed + 101)
            floors.append([f"floor: change when {first['row']} is rescored (seeds 101, 102)",
                           100 * abs(again["chamfer_l1_rel"] - first["metrics"]["chamfer_l1_rel"]),
                           abs(again["normal_consistency"]
                               - first["metrics"]["normal_consistency"])])
        for f in floors:
            print(f"{f[0]}: Chamfer {f[1]:.5f} %, NC {f[2]:.5f}", flush=True)

    headers = ["row", "points", "wall s", "solve s", "peak GB", "Chamfer %diag", "NC",
               "near %diag", "far area %", "faces"]
    rows = []
    for r in results:
        if "error" in r:
            rows.append([r["row"], f"{ns.points:,}", r["wall"], "", "", "failed", "", "", "",
                         ""])
            continue
        rows.append([r["row"], f"{ns.points:,}", r["wall"],
                     "" if r["solve"] is None else r["solve"], r["peak"] / 1e9,
                     f"{100 * r['metrics']['chamfer_l1_rel']:.4f}",
                     f"{r['metrics']['normal_consistency']:.4f}",
                     f"{100 * r['metrics']['near_mean_rel']:.5f}",
                     f"{100 * r['metrics']['far_area_share']:.2f}", f"{r['faces']:,}"])
    rows += [[f[0], "", "", "", "", f"{f[1]:.5f}", f"{f[2]:.5f}", "", "", ""] for f in floors]
    text = table(headers, rows)
    args_note = "; ".join(f"`{r['row']}` = `{r['args'] or '(defaults)'}`"
                          for r in results if "args" in r)
    caption = (
        f"{ns.points:,} points drawn area-uniformly on {gt_name} (seed {ns.seed}) with exact face "
        f"normals, as a binary PLY. Ours: `python -m blender_sdf_recon reconstruct --method "
        f"poisson` with {args_note}. "
        + ("" if not use_open3d else
           "Open3D: `create_from_point_cloud_poisson(depth)` on the same points and normals, its "
           "mesh " + (f"trimmed below the {ns.open3d_trim:g} density quantile. "
                      if ns.open3d_trim > 0
                      else "scored whole (no density trim, as in the other benches). "))
        + "Every run is a fresh process: wall s is the whole process (start, reading, solve, "
        "meshing, writing), solve s the method's own solve, peak GB its maximum resident set"
        + (f" (best wall of {ns.repeat})" if ns.repeat > 1 else "") + ". Chamfer (mean of the "
        "two one-sided mean distances, % of the ground truth's diagonal) and normal consistency "
        "from core.eval.metrics.evaluate with "
        f"{ns.score_samples:,} samples on each surface and exact "
        "point-to-triangle distances; near %diag is the mean distance to the truth of 200,000 "
        f"samples of the mesh within {100 * NEAR:g} % of the diagonal from it (the surface "
        "along the points), far area % the share of the mesh farther (surface invented across "
        "holes, such as the bunny's open base)"
        + ("." if ns.no_floor else "; the floor rows are the truth against itself and the "
           "seed-to-seed spread of one row's score."))
    if ns.points >= 10_000_000:
        verdicts = [f"{r['row']}: {'meets' if r['wall'] <= 300 and r['peak'] <= 8e9 else 'misses'}"
                    for r in results if "error" not in r and "args" in r]
        caption += " Target at 10 M points: <= 5 min and <= 8 GB; " + "; ".join(verdicts) + "."
    failures = [f"{r['row']} failed: {' '.join(r['error'].split())}" for r in results
                if "error" in r]
    if failures:
        caption += "\n\n" + "\n".join(f"- {f}" for f in failures)
    print()
    print(text)
    print()
    print(caption)
    if ns.json:
        dump = [{k: v for k, v in r.items() if k != "mesh"} for r in results]
        Path(ns.json).write_text(json.dumps({"points": ns.points, "truth": gt_name,
                                             "rows": dump, "floors": floors,
                                             "machine": machine()}, indent=1, default=float))
    if ns.doc:
        update_doc(ns.doc, text + "\n\n" + caption,
                   data={"rows": [{k: v for k, v in r.items() if k != "mesh"} for r in results],
                         "floors": floors})
        print(f"\nwrote section {ns.doc!r} of docs/benchmarks.md")


def _spread(values) -> tuple[float, float]:
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0


def write_spread(ns, gt_name, by_seed, use_open3d) -> None:
    """The table over several clouds: each row's mean ± standard deviation, and verdicts from
    the paired differences (the same cloud under both methods)."""
    seeds = list(by_seed)
    names = [r["row"] for r in by_seed[seeds[0]]]

    def values(name, get):
        out = []
        for seed in seeds:
            r = next(x for x in by_seed[seed] if x["row"] == name)
            if "error" in r:
                return None
            out.append(get(r))
        return out

    getters = {"wall": lambda r: r["wall"], "peak": lambda r: r["peak"] / 1e9,
               "chamfer": lambda r: 100 * r["metrics"]["chamfer_l1_rel"],
               "nc": lambda r: r["metrics"]["normal_consistency"],
               "faces": lambda r: r["faces"]}
    digits = {"wall": 1, "peak": 2, "chamfer": 5, "nc": 5, "faces": 0}
    rows, data = [], {}
    for name in names:
        got = {k: values(name, g) for k, g in getters.items()}
        if got["wall"] is None:
            rows.append([name, "failed on a cloud", "", "", "", ""])
            continue
        data[name] = got
        cells = []
        for key in ("wall", "peak", "chamfer", "nc", "faces"):
            mean, std = _spread(got[key])
            cells.append(f"{mean:,.{digits[key]}f} ± {std:,.{digits[key]}f}")
        rows.append([name, *cells])
    text = table(["row", "wall s", "peak GB", "Chamfer %diag", "NC", "faces"], rows)
    verdicts = []
    ours = [n for n in names if n.startswith("ours") and n in data]
    theirs = [n for n in names if n.startswith("Open3D") and n in data]
    for a in ours:
        for b in theirs:
            row = [f"{a} vs {b}"]
            for key, better in (("chamfer", -1), ("nc", 1)):
                diff = np.subtract(data[a][key], data[b][key])
                mean, std = _spread(diff)
                err = std / np.sqrt(len(diff))
                word = ("tie" if abs(mean) <= 2 * err
                        else "better" if np.sign(mean) == better else "worse")
                row += [f"{mean:+.5f} ± {err:.5f}", word]
            speed = np.divide(data[b]["wall"], data[a]["wall"])
            memory = np.divide(data[a]["peak"], data[b]["peak"])
            row += [f"{np.mean(speed):.2f} ({np.min(speed):.2f}-{np.max(speed):.2f})",
                    f"{np.mean(memory):.2f}"]
            verdicts.append(row)
    args_note = "; ".join(f"`{r['row']}` = `{r['args'] or '(defaults)'}`"
                          for r in by_seed[seeds[0]] if "args" in r)
    caption = (
        f"{ns.points:,} points drawn area-uniformly on {gt_name} with exact face normals, "
        f"{len(seeds)} clouds (point seeds {', '.join(map(str, seeds))}), every row run on each "
        "as a fresh process; mean ± standard deviation over the clouds. Ours: `python -m "
        f"blender_sdf_recon reconstruct --method poisson` with {args_note}"
        + (". Open3D: `create_from_point_cloud_poisson(depth)` on the same points and normals, "
           "its mesh scored whole" if use_open3d else "")
        + f". Chamfer (% of the truth's diagonal) and NC from core.eval.metrics.evaluate with "
        f"{ns.score_samples:,} samples on each surface. The verdicts compare the same clouds: "
        "the mean paired difference ± its standard error, better or worse only where it "
        "exceeds twice the standard error, otherwise a tie; × faster: Open3D's wall time over "
        "ours, the mean over the clouds and its range.")
    if verdicts:
        text += "\n\n" + table(["comparison", "Chamfer %diag difference", "Chamfer",
                                "NC difference", "NC", "× faster (range)", "× the memory"],
                               verdicts)
    text += "\n\n" + caption
    print()
    print(text)
    if ns.doc:
        update_doc(ns.doc, text, data={"seeds": seeds, "rows": data})
        print(f"\nwrote section {ns.doc!r} of docs/benchmarks.md")


if __name__ == "__main__":
    main()
