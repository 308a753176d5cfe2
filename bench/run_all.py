"""Every benchmark in one run on one machine; writes its tables into docs/benchmarks.md.

    .venv/bin/python bench/run_all.py [--skip-generalisation] [--epochs 100] [--no-doc] [--resume]
                                      [--only SECTION ...]

1. Neural `reference` and `fast` side by side on bunny-500, bunny-1000 and sphere (grid 128):
   each run is a whole `python -m blender_sdf_recon reconstruct` process; the table gives its
   phases (sampling, training, grid evaluation, meshing), the in-process total, the process wall
   time, the ratio reference/fast of each, and Chamfer-L1, normal consistency and F-score at 1%
   and 0.5% of the diagonal against the ground truth.
2. The reference decoders' dense grid evaluation (every lattice point, as the source code does),
   by re-meshing the saved decoders.
3. The same two presets on generated clouds neither was tuned on (torus, rounded box, stick
   figure; 500 points each).
4. Speed targets: tangent plane at 256^3 end to end, re-mesh at 256^3 from a saved fast decoder,
   inserting a 1M-triangle mesh into Blender, and Poisson at 128 (Open3D's screened Poisson
   beside it when open3d is importable; it is not a dependency).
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
from common import (
    ROOT,
    SHARED,
    Timer,
    code_hash,
    file_hash,
    isolate_blender_profile,
    machine,
    open3d_available,
    open3d_poisson,
    table,
    update_doc,
)
from neural_reference import reference_surface, score

from blender_sdf_recon import core
from blender_sdf_recon.core.data import shapes

CLOUDS = ["bunny-500", "bunny-1000", "sphere"]
GENERATED = ["torus", "rounded_box", "thin_figure"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*args) -> tuple[dict, float]:
    """Run the CLI as a user would; returns (its --json summary, process wall seconds)."""
    cmd = [sys.executable, "-m", "blender_sdf_recon", *map(str, args), "--json", "-q"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1]), wall


#: the doc sections run_all writes, in order (``--only`` picks some)
SECTIONS = ["fast_vs_reference", "neural_reference", "generalisation", "speed", "poisson"]
RESUME = False  # --resume: reuse runs finished by an interrupted invocation (same machine)


def neural_run(cloud_path: Path, preset: str, out_dir: Path, epochs: int | None = None) -> dict:
    stem = f"{cloud_path.stem}_{preset}"
    mesh_path, model_path = out_dir / f"{stem}.ply", out_dir / f"{stem}.pt"
    record = out_dir / f"{stem}.json"
    # a finished run is reused only when it is this run: the same code (every source of the
    # package and the benches), the same command line (every setting) and the same input
    key = {"code": code_hash(), "args": [str(a) for a in _neural_args(
        cloud_path, preset, mesh_path, model_path, epochs)], "input": file_hash(cloud_path)}
    if RESUME and record.exists() and mesh_path.exists() and model_path.exists():
        row = json.loads(record.read_text())
        if row.get("key") == key:
            print(f"(resumed {stem} from {record.name})", flush=True)
            when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(record.stat().st_mtime))
            row["resumed"] = when
            return row
        print(f"({stem}: the earlier run was made by other code or settings; rerunning)",
              flush=True)
    row = _neural_run(cloud_path, preset, mesh_path, model_path, epochs)
    row["epochs"], row["key"] = epochs, key
    record.write_text(json.dumps(row))
    return row


def _neural_args(cloud_path: Path, preset: str, mesh_path: Path, model_path: Path,
                 epochs: int | None) -> list:
    args = ["reconstruct", cloud_path, "--method", "neural", "--preset", preset, "--resolution",
            128, "--out", mesh_path, "--save-model", model_path]
    if epochs is not None and preset == "reference":
        args += ["--epochs", epochs]
    return args


def _neural_run(cloud_path: Path, preset: str, mesh_path: Path, model_path: Path,
                epochs: int | None) -> dict:
    summary, wall = cli(*_neural_args(cloud_path, preset, mesh_path, model_path, epochs))
    t = summary["timings"]
    return {"cloud": cloud_path.stem, "preset": preset, "sampling": t.get("sampling", 0.0),
            "training": t.get("training", 0.0), "grid": t.get("extract", 0.0),
            "meshing": t.get("marching_cubes", 0.0), "total": t["total"], "wall": wall,
            "mesh": str(mesh_path), "model": str(model_path), "faces": summary["faces"]}


def fmt_ratio(a, b):
    if not b > 0:
        return "–"
    r = a / b
    return f"{r:.0f}×" if r >= 10 else f"{r:.2g}×"


def section_presets(out_dir: Path, epochs: int, results: dict) -> str:
    rows, quality = [], []
    for name in CLOUDS:
        path = SHARED / f"{name}.pts"
        ref = neural_run(path, "reference", out_dir, epochs)
        fast = neural_run(path, "fast", out_dir)
        for run in (ref, fast):
            run.update(score(core.read_mesh(run["mesh"]), reference_surface(name)))
            print(json.dumps({k: v for k, v in run.items() if k not in ("mesh", "model")}),
                  flush=True)
        results[name] = {"reference": ref, "fast": fast}
        for key, label in (("sampling", "sampling s"), ("training", "training s"),
                           ("grid", "grid evaluation s"), ("meshing", "meshing s"),
                           ("total", "total (in process) s"), ("wall", "whole process s")):
            rows.append([name, label, ref[key], fast[key], fmt_ratio(ref[key], fast[key])])
        for run in (ref, fast):
            quality.append([name, run["preset"], 100 * run["chamfer_l1_rel"],
                            run["normal_consistency"], run["f1"], run["f05"],
                            100 * run["hausdorff_rel"]])
    md = "#### Time, phase by phase (reference / fast)\n\n" + table(
        ["cloud", "phase", "reference", "fast", "reference / fast"], rows)
    resumed = [f"{name} {preset} ({runs[preset]['resumed']})" for name, runs in results.items()
               for preset in ("reference", "fast") if runs[preset].get("resumed")]
    if resumed:
        md += ("\n\nReused from an earlier invocation on this machine (`--resume`, finished at "
               "the time given): " + ", ".join(resumed) + ".")
    md += "\n\n#### Quality against the ground truth (100k samples per surface)\n\n" + table(
        ["cloud", "preset", "Chamfer-L1 %", "normal consistency", "F@1%", "F@0.5%",
         "Hausdorff %"], quality)
    if "sphere" in results:  # the sphere's own target: every vertex within 1% of the radius
        parts = []
        for preset in ("reference", "fast"):
            run = results["sphere"][preset]
            err = np.abs(np.linalg.norm(core.read_mesh(run["mesh"]).vertices, axis=1) - 1.0)
            parts.append(f"{preset} worst {100 * err.max():.2f} % / mean "
                         f"{100 * err.mean():.2f} %, normal consistency "
                         f"{run['normal_consistency']:.5f}")
        md += "\n\nSphere, radius error of the mesh vertices: " + "; ".join(parts) + "."
    return md


def section_dense(results: dict) -> str:
    rows = []
    for name in CLOUDS:
        ref = results[name]["reference"]
        with tempfile.TemporaryDirectory() as tmp:
            summary, wall = cli("remesh", ref["model"], "--resolution", 128, "--no-adaptive",
                                "--out", Path(tmp) / "dense.ply")
        t = summary["timings"]
        rows.append([name, ref["sampling"], ref["training"], ref["grid"], t["extract"],
                     ref["meshing"], ref["total"], 100 * ref["chamfer_l1_rel"],
                     ref["normal_consistency"], ref["f1"], ref["f05"]])
    return table(["cloud", "sampling s", "training s", "grid s (adaptive)", "grid s (dense)",
                  "meshing s", "total s", "Chamfer-L1 %", "normal cons.", "F@1%", "F@0.5%"],
                 rows)


def section_generalisation(out_dir: Path, epochs: int) -> str:
    rows, resumed = [], []
    for name in GENERATED:
        pts, normals = shapes.sample(name, 500, seed=31)
        path = out_dir / f"{name}-500.pts"
        core.write_points_text(path, pts, normals)
        truth = shapes.reference_mesh(name, resolution=256)
        for preset in ("reference", "fast"):
            run = neural_run(path, preset, out_dir, epochs)
            if run.get("resumed"):
                resumed.append(f"{name} {preset} ({run['resumed']})")
            m = score(core.read_mesh(run["mesh"]), truth)
            print(name, preset, run["wall"], m, flush=True)
            rows.append([f"{name} (500 points)", preset, run["wall"], 100 * m["chamfer_l1_rel"],
                         m["normal_consistency"], m["f1"], m["f05"], 100 * m["hausdorff_rel"]])
    md = table(["cloud", "preset", "whole process s", "Chamfer-L1 %", "normal cons.", "F@1%",
                "F@0.5%", "Hausdorff %"], rows)
    if resumed:
        md += ("\n\nReused from an earlier invocation on this machine (`--resume`): "
               + ", ".join(resumed) + ".")
    return md


def best_of(n, fn):
    best = None
    for _ in range(n):
        with Timer() as t:
            out = fn()
        if best is None or t.seconds < best[0]:
            best = (t.seconds, out)
    return best


def section_speed(results: dict) -> str:
    isolate_blender_profile()
    import bpy

    from blender_sdf_recon.blender import objects

    rows = []
    bunny = core.read_points(SHARED / "bunny-1000.pts")
    # tangent plane at 256^3, end to end in process (field, adaptive grid, marching cubes)
    settings = core.ReconstructionSettings(method="tangent", resolution=256)
    sec, r = best_of(3, lambda: core.reconstruct(bunny.points, bunny.normals, settings))
    sec_ins, obj = best_of(3, lambda: objects.insert_mesh("bench", r.mesh))
    rows.append(["tangent plane, bunny-1000, 256³", f"{sec:.2f} s (+ {sec_ins:.2f} s insertion)",
                 "< 2 s", f"{r.mesh.num_faces:,} faces, {r.stats['evaluations']:,} of "
                 f"{r.stats['dense_points']:,} lattice points evaluated"])
    # re-mesh at 256^3 from the saved fast decoder (a whole process, loading torch)
    model = results["bunny-1000"]["fast"]["model"]
    with tempfile.TemporaryDirectory() as tmp:
        summary, wall = cli("remesh", model, "--resolution", 256, "--out", Path(tmp) / "r.ply")
    rows.append(["re-mesh fast decoder, bunny-1000, 256³", f"{summary['timings']['total']:.2f} s "
                 f"in process, {wall:.2f} s whole process", "< 5 s",
                 f"{summary['faces']:,} faces"])
    # 1M triangles into Blender
    big = shapes.reference_mesh("torus", resolution=544)
    sec_big, obj = best_of(3, lambda: objects.insert_mesh("bench_big", big))
    rows.append(["insert a mesh into Blender", f"{sec_big:.2f} s", "< 1 s",
                 f"{big.num_faces:,} triangles (bulk foreach_set + validate)"])
    for o in list(bpy.data.objects):
        if o.name.startswith("bench"):
            bpy.data.objects.remove(o)
    return table(["what", "measured", "target", "detail"], rows)


def section_poisson() -> str:
    rows = []
    for name in CLOUDS:
        cloud = core.read_points(SHARED / f"{name}.pts")
        settings = core.ReconstructionSettings(method="poisson", resolution=128)
        sec, r = best_of(3, lambda cloud=cloud, settings=settings:
                         core.reconstruct(cloud.points, cloud.normals, settings))
        m = score(r.mesh, reference_surface(name))
        rows.append([name, "Poisson (ours, spectral, 128)", sec, 100 * m["chamfer_l1_rel"],
                     m["normal_consistency"], m["f1"], m["f05"]])
        t_sec, tr = best_of(1, lambda cloud=cloud: core.reconstruct(
            cloud.points, cloud.normals, core.ReconstructionSettings(method="tangent")))
        mt = score(tr.mesh, reference_surface(name))
        rows.append([name, "tangent plane (128)", t_sec, 100 * mt["chamfer_l1_rel"],
                     mt["normal_consistency"], mt["f1"], mt["f05"]])
        if open3d_available():  # bench/setup_open3d.sh; never a dependency of the add-on
            runs = [open3d_poisson(cloud.points, cloud.normals) for _ in range(3)]
            mo = score(runs[0]["mesh"], reference_surface(name))
            rows.append([name, f"Open3D {runs[0]['version']} screened Poisson (depth 8)",
                         min(run["seconds"] for run in runs), 100 * mo["chamfer_l1_rel"],
                         mo["normal_consistency"], mo["f1"], mo["f05"]])
    note = "" if open3d_available() else (
        "\nOpen3D's rows need its side environment (`bench/setup_open3d.sh`), which was not "
        "built for this run.\n")
    return table(["cloud", "method", "seconds (best of 3)", "Chamfer-L1 %", "normal cons.",
                  "F@1%", "F@0.5%"], rows) + "\n" + note


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--epochs", type=int, default=100, help="reference epochs (100)")
    parser.add_argument("--skip-generalisation", action="store_true")
    parser.add_argument("--no-doc", action="store_true")
    parser.add_argument("--resume", action="store_true",
                        help="reuse the neural runs an interrupted invocation finished")
    parser.add_argument("--only", nargs="+", choices=SECTIONS,
                        help="rerun just these sections; the others keep their tables (speed "
                             "alone re-meshes the bunny-1000 fast decoder of the last run)")
    args = parser.parse_args()
    want = set(args.only or SECTIONS)
    global RESUME
    RESUME = args.resume
    print(machine(), flush=True)
    # the meshes and decoders of the runs (large, not committed); the records of the sections
    # go to bench/results/ (update_doc)
    out_dir = ROOT / "out" / "bench" / "run_all"
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    sections = {}
    if not want & {"fast_vs_reference", "neural_reference"}:
        saved = out_dir / "run_all.json"
        if saved.exists():
            results = json.loads(saved.read_text())
        elif "speed" in want:  # its re-mesh needs the last run's fast decoder
            sys.exit(f"--only speed re-meshes the fast decoder of the last whole run, and "
                     f"{saved} is missing: run bench/run_all.py without --only first (or "
                     "--only fast_vs_reference speed).")
    else:
        sections["fast_vs_reference"] = (
        "### Neural: `reference` vs `fast` (grid 128, seed 0)\n\nEach run is a whole `python "
        "-m blender_sdf_recon reconstruct` process; 'total' is the reconstruction inside it "
            "(sampling + training + grid + meshing), 'whole process' adds interpreter start, "
            "imports (torch) and file I/O.\n\n" + section_presets(out_dir, args.epochs, results))
        (out_dir / "run_all.json").write_text(json.dumps(results, indent=1, default=str))
    if "neural_reference" in want:
        sections["neural_reference"] = (
            f"### Neural decoder, Reference recipe ({args.epochs} epochs, grid 128)\n\nThe "
            "dense column evaluates every lattice point of the same grid with the same decoder "
            "(as the source code does), by re-meshing the saved decoder; the default "
            "extraction is adaptive.\n\n" + section_dense(results))
    if "fast_vs_reference" not in want:
        sections.pop("fast_vs_reference", None)
    if "generalisation" in want and not args.skip_generalisation:
        sections["generalisation"] = (
            "### Clouds the fast preset was not developed on\n\nGenerated with "
            "`blender_sdf_recon.core.data.shapes` (seed 31), scored against a 256³ mesh of the "
            "exact SDF.\n\n" + section_generalisation(out_dir, args.epochs))
    if "speed" in want:
        sections["speed"] = "### Speed targets\n\n" + section_speed(results)
    if "poisson" in want:
        sections["poisson"] = "### Poisson and tangent plane (grid 128)\n\n" + section_poisson()
    for name, md in sections.items():
        print(md, flush=True)
        if not args.no_doc:
            update_doc(name, md)


if __name__ == "__main__":
    main()
