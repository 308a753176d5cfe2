"""Headless entry point.

    python -m blender_sdf_recon reconstruct IN.pts --method tangent --resolution 128 --out OUT.ply
    blender --background --python-exit-code 1 --python <addon>/cli.py -- reconstruct IN.pts ...

Every reconstruction option is generated from the settings dataclasses in ``core.settings``, so
the CLI offers exactly what the panel and the Python API do. Exit code 0 on success; on failure a
one-line ``error: ...`` on stderr and exit code 1 (2 for a bad command line).
"""

from __future__ import annotations

import argparse
import errno
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    # run as a script (blender --python cli.py): make the package importable by its folder name
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    __package__ = Path(__file__).resolve().parent.name  # noqa: A001

from importlib import import_module  # noqa: E402

# the package first: as a script, relative imports need it imported under __package__
_pkg = import_module(__package__)
from . import core  # noqa: E402
from .core import methods  # noqa: E402
from .core import settings as S  # noqa: E402
from .core.cloud import clean  # noqa: E402
from .core.eval.metrics import EVALUATION  # noqa: E402
from .core.io import pointio, safeio  # noqa: E402


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per settings field; defaults are None so we know what was given."""
    normals = parser.add_argument_group("normals")
    normals.add_argument("--estimate-normals", action="store_true", default=None,
                         help="estimate and orient normals from the positions (needed for a "
                              "cloud with only x y z; same as --normals estimate)")
    normals.add_argument("--repair-normals", action="store_true", default=None,
                         help="detect and flip normals that point to the wrong side (same as "
                              "--normals repair)")
    groups = [(None, S.ReconstructionSettings, "reconstruction")]
    groups += [(name, cls, f"{name} method") for name, cls in S.GROUPS.items()]
    for group, cls, title in groups:
        arg_group = parser.add_argument_group(f"{title} options")
        for f, _meta in S.iter_fields(cls):
            S.add_argument(arg_group, f, f"{group}.{f.name}" if group else f.name)


def settings_from_args(ns: argparse.Namespace) -> S.ReconstructionSettings:
    given = {k: v for k, v in vars(ns).items() if v is not None}
    if given.get("neural.load_model"):
        # a saved decoder brings its own settings: an option that would change the training
        # would be silently ignored, so it is refused by name
        meta = S.GROUPS["neural"].__dataclass_fields__
        ignored = [S.option(key.partition(".")[2], meta[key.partition(".")[2]].metadata)
                   for key in given if key.startswith("neural.")
                   and key.partition(".")[2] not in LOAD_MODEL_KEEPS]
        if ignored:
            raise core.SDFReconError(f"{', '.join(ignored)} would change the training, but "
                                     "--load-model uses a decoder already trained (with its "
                                     "own settings); drop "
                                     f"{'it' if len(ignored) == 1 else 'them'}, or train a new "
                                     "decoder without --load-model.")
    if given.pop("estimate_normals", False):
        given["normals"] = "estimate"
    if given.pop("repair_normals", False):
        if given.get("normals") == "estimate":
            raise core.SDFReconError("choose one of --estimate-normals and --repair-normals.")
        given["normals"] = "repair"
    settings = S.ReconstructionSettings()
    for method in methods.REGISTRY.values():
        # a method's preset sets its values first; options given beside it override them
        if method.presets:
            group = settings.group(method.id)
            preset = given.get(f"{method.id}.preset", group.preset)
            if preset in method.presets:
                setattr(settings, method.id, type(group)(preset=preset, **method.presets[preset]))
    for f, _ in S.iter_fields(S.ReconstructionSettings):
        if f.name in given:
            setattr(settings, f.name, given[f.name])
    for group, cls in S.GROUPS.items():
        sub = getattr(settings, group)
        for f, _ in S.iter_fields(cls):
            key = f"{group}.{f.name}"
            if key in given:
                setattr(sub, f.name, given[key])
    return S.validate(settings)


#: neural options that still mean something beside --load-model (where it runs)
LOAD_MODEL_KEEPS = ("load_model", "device", "threads")


def _echo(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def cmd_reconstruct(ns) -> int:
    settings = settings_from_args(ns)
    out = _check_out(ns.out)
    # everything that can be refused is refused before minutes of work; an option of
    # another method would be silently ignored (--device is Neural's, --prior-device the
    # Prior's), so it is refused by name
    others: dict[str, list[str]] = {}
    for dest, value in vars(ns).items():
        group, _, name = dest.partition(".")
        if value is None or not name or group == settings.method or group not in S.GROUPS:
            continue
        meta = S.GROUPS[group].__dataclass_fields__[name].metadata
        others.setdefault(group, []).append(S.option(name, meta))
    for group, given in others.items():
        raise core.SDFReconError(f"{' and '.join(given)} apply to --method {group} only "
                                 f"(this run uses --method {settings.method}).")
    own = settings.group(settings.method) if settings.method in S.GROUPS else None
    if getattr(own, "save_model", ""):
        pointio.check_output(own.save_model, (".pt", ".safetensors"))
    if ns.blend:
        pointio.check_output(ns.blend, (".blend",))
    # no output may be one of the inputs (the same path, ./x, a link to it)
    inputs = [("the input", ns.input)]
    for group in ([own] if own is not None else []):
        for f, meta in S.iter_fields(type(group)):
            if meta.get("subtype") == "FILE_PATH" and f.name != "save_model":
                inputs.append((S.option(f.name, meta), getattr(group, f.name)))
    safeio.refuse_same([("--out", out), ("--blend", ns.blend),
                        ("--save-model", getattr(own, "save_model", ""))], inputs)
    t0 = time.perf_counter()
    cloud = core.read_points(ns.input, require_normals=settings.normals != "estimate"
                             and methods.get(settings.method).needs_normals,
                             attributes=settings.colour, classes=ns.classes)
    _print_warnings(cloud)
    if cloud.info.get("note") and not ns.json:
        print(f"read: {cloud.info['note']}")
    progress = core.Progress(echo=None if ns.quiet else _echo)
    result = core.reconstruct(cloud.points, cloud.normals, settings, progress,
                              attributes=cloud.attributes)
    core.write_mesh(out, result.mesh)
    carried = result.stats.get("attributes", {}).get("carried", [])
    if carried and not ns.json:
        where = "vertex colours" if Path(out).suffix.lower() == ".obj" else "vertex properties"
        lost = " (intensity is not written to OBJ)" if (
            "intensity" in carried and Path(out).suffix.lower() == ".obj") else ""
        print(f"attributes: {', '.join(carried)} carried onto the mesh as {where}{lost}")
    if result.stats.get("model_save_error"):
        print(f"warning: {result.stats['model_save_error']}; the mesh was written.",
              file=sys.stderr)
    if result.stats.get("method_warning"):
        print(f"warning: {result.stats['method_warning']}", file=sys.stderr)
    cleaning = result.stats.get("cleaning", {})
    if cleaning.get("warning"):
        print(f"warning: {cleaning['warning']}", file=sys.stderr)
    if result.stats.get("normals", {}).get("warning"):
        print(f"warning: {result.stats['normals']['warning']}", file=sys.stderr)
    cleaned = clean.summary(cleaning)
    if cleaned and not ns.json:
        print(f"points: {cleaned} ({cleaning['points']:,} of {len(cloud):,} used)")
    report = result.stats.get("normals", {})
    if report.get("mode") == "repair" and not ns.json:
        print(f"normals: {100 * report['inconsistent_before']:.1f}% of neighbours disagreed; "
              f"flipped {report['flipped']:,} of {len(cloud):,}")
    elif report.get("mode") == "estimate" and not ns.json:
        print(f"normals: estimated for {len(cloud):,} points")
    if ns.blend:
        # bpy only when asked for
        from .blender import pipeline

        pipeline.save_blend(
            ns.blend, Path(ns.input).stem, cloud, result)
    total = time.perf_counter() - t0
    if ns.json:
        print(json.dumps({"out": str(out), "vertices": result.mesh.num_vertices,
                          "faces": result.mesh.num_faces, "timings": result.timings,
                          "model_path": result.model_path, "seconds": total,
                          "normals": report, "cleaning": cleaning,
                          "warnings": result.warnings,
                          "attributes": result.stats.get("attributes", {}),
                          "input": cloud.info,
                          # the method's own report (a prior's fit residual...), if it has one
                          settings.method: {k: v for k, v in
                                            result.stats.get(settings.method, {}).items()
                                            if k != "code"}}, default=float))
    else:
        print(f"{out}: {result.summary()} ({total:.2f} s with file I/O)")
    return 0


def _check_out(out) -> Path:
    return pointio.check_output(out, (".ply", ".obj"))


def _print_warnings(cloud) -> None:
    for line in getattr(cloud, "warnings", None) or []:
        print(f"warning: {line}", file=sys.stderr)


def cmd_remesh(ns) -> int:
    out = _check_out(ns.out)  # resolution and padding are validated like every setting
    if not 8 <= ns.resolution <= 2048:
        raise core.SDFReconError(f"--resolution is {ns.resolution}; remesh needs 8 to 2048 "
                                 "('auto' needs points to measure, and a saved decoder has "
                                 "none).")
    safeio.refuse_same([("--out", out)], [("the model file", ns.model)])
    progress = core.Progress(echo=None if ns.quiet else _echo)
    result = core.remesh(ns.model, resolution=ns.resolution, padding=ns.padding,
                         adaptive=ns.adaptive, device=ns.device, progress=progress)
    core.write_mesh(out, result.mesh)
    if ns.json:
        print(json.dumps({"out": str(out), "vertices": result.mesh.num_vertices,
                          "faces": result.mesh.num_faces, "timings": result.timings},
                         default=float))
    else:
        print(f"{out}: {result.summary()}")
    return 0


def parse_classes(text: str) -> list[int]:
    """``--classes 2,6``: LAS classification codes (0 to 255)."""
    try:
        codes = [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        codes = []
    if not codes or not all(0 <= c <= 255 for c in codes):
        raise argparse.ArgumentTypeError(f"{text!r}: give LAS classification codes 0 to 255 "
                                         "separated by commas, e.g. 2,6")
    return codes


def parse_tau(text: str | None) -> tuple[float | None, float]:
    """``--tau``: an absolute distance, or a percentage of the reference's diagonal ("0.5%")."""
    if text is None:
        return None, 0.01
    text = text.strip()
    import math

    try:
        value = float(text[:-1]) if text.endswith("%") else float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise core.SDFReconError(f"--tau '{text}': give a distance above zero (e.g. 0.002) or a "
                                 "percentage of the reference's diagonal (e.g. 0.5%).")
    return (None, value / 100.0) if text.endswith("%") else (value, 0.01)


def cmd_evaluate(ns) -> int:
    from .core.eval import metrics
    metrics.check_evaluate_memory(ns.samples, ns.emd_samples, ns.max_memory_gb)
    mesh = core.read_mesh(ns.mesh)
    if mesh.num_faces == 0:
        raise core.SDFReconError(f"'{ns.mesh}' has no faces.")
    reference = metrics.parse_reference(ns.gt)
    tau, tau_rel = parse_tau(ns.tau)
    inputs = None
    if ns.input:
        cloud = core.read_points(ns.input, require_normals=False)
        _print_warnings(cloud)
        inputs = cloud.points
    m = metrics.evaluate(mesh, reference, samples=ns.samples, tau=tau, tau_rel=tau_rel,
                         emd_samples=ns.emd_samples, seed=ns.seed, input_points=inputs)
    if ns.json:
        print(json.dumps(m, sort_keys=True))
    else:
        print(metrics.format_metrics(m))
    return 0


SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
#: the source report's figure: each cloud by each method, against its ground truth
DEFAULT_FIGURE = [("bunny-500.pts", "bunny_gt.ply"), ("bunny-1000.pts", "bunny_gt.ply"),
                  ("sphere.pts", "sphere")]


def cmd_figure(ns) -> int:
    if ns.inputs:
        inputs = ns.inputs
        refs = ns.gt if ns.gt else [None] * len(inputs)
    else:
        missing = [n for n, _ in DEFAULT_FIGURE if not (SHARED / n).exists()]
        if missing:
            raise core.SDFReconError(f"the default figure needs {', '.join(missing)} in {SHARED}"
                                     "; give --inputs (and --gt) instead.")
        inputs = [str(SHARED / n) for n, _ in DEFAULT_FIGURE]
        refs = [str(SHARED / g) if g.endswith(".ply") else g for _, g in DEFAULT_FIGURE]
        if ns.gt:
            refs = ns.gt
    out = Path(ns.out)
    if out.suffix.lower() != ".png":
        raise core.SDFReconError(f"output '{out}' must end in .png.")
    out.parent.mkdir(parents=True, exist_ok=True)
    pointio.check_output(out, (".png",))
    # the figure's PNG and its tables beside it never replace an input
    safeio.refuse_same([("--out", out), ("--out's table", out.with_suffix(".csv")),
                        ("--out's table", out.with_suffix(".md"))],
                       [("an input", p) for p in inputs]
                       + [("a reference", r) for r in refs if r and Path(r).exists()])
    settings = settings_from_args(ns)
    tau, tau_rel = parse_tau(ns.tau)
    if tau is not None:
        raise core.SDFReconError("figure --tau takes a percentage of the diagonal, e.g. 1%.")
    import bpy  # noqa: F401  (rendering needs Blender)

    from .blender import figure
    bpy.ops.wm.read_homefile(use_empty=True)
    result = figure.figure_from_files(inputs, ns.methods, refs, out=out,
                                      resolution=settings.resolution, settings=settings,
                                      engine=ns.engine, cell_size=ns.cell_size,
                                      samples=ns.samples, emd_samples=ns.emd_samples,
                                      tau_rel=tau_rel, up=ns.up,
                                      echo=None if ns.quiet else _echo)
    print(f"{result.png}\n{result.markdown}\n{result.csv}")
    return 0


def default_inputs() -> list[Path]:
    """The clouds the project ships (data/*.pts beside the package, in a source checkout)."""
    data = Path(__file__).resolve().parent.parent / "data"
    return sorted(data.glob("*.pts"))


def demo_references(inputs: list[Path]):
    """Exact references for the project's generated clouds (data/generate.py), by name."""
    from .core.data import shapes
    refs, labels = [], []
    for path in inputs:
        stem = Path(path).stem
        if stem in shapes.SHAPES:
            refs.append(shapes.reference_mesh(stem, resolution=256))
            labels.append("exact shape")
        elif stem in shapes.OPEN:
            refs.append(shapes.open_reference_mesh(stem, resolution=256))
            labels.append("exact shape (open)")
        else:
            refs.append(None)
            labels.append("")
    return refs, labels


def cmd_demo(ns) -> int:
    inputs = [Path(p) for p in ns.inputs] if ns.inputs else default_inputs()
    if not inputs:
        raise core.SDFReconError("no input clouds: give --inputs, or run data/generate.py in a "
                                 "source checkout.")
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    refs, labels = demo_references(inputs)
    echo = None if ns.quiet else print
    if ns.figure:
        import bpy

        from .blender import figure
        bpy.ops.wm.read_homefile(use_empty=True)
        result = figure.figure_from_files(inputs, ns.methods, refs, out=out / "comparison.png",
                                          resolution=ns.resolution, cell_size=ns.cell_size,
                                          echo=echo, mesh_dir=out, reference_labels=labels,
                                          samples=50_000, emd_samples=1000)
        print(f"{result.png}\n{result.markdown}")
        return 0
    from .core.eval import report
    rows = []
    for path, ref, label in zip(inputs, refs, labels, strict=True):
        cloud = core.read_points(path)
        row = report.FigureRow(Path(path).stem, cloud.points, cloud.normals, reference=ref,
                               reference_label=label)
        rows.append(report.run_methods(
            row, ns.methods,
            lambda method: S.ReconstructionSettings(method=method, resolution=ns.resolution),
            samples=50_000, emd_samples=1000, mesh_dir=out, echo=echo))
    _, md = report.write_tables(rows, out / "summary.png")
    print(md)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m blender_sdf_recon",
        description="Reconstruct surface meshes from oriented point clouds through signed "
                    "distance fields.")
    parser.add_argument("--version", action="version", version=_pkg.__version__)
    parser.add_argument("--debug", action="store_true",
                        help="print the full traceback of an unexpected error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    rec = sub.add_parser("reconstruct", help="point cloud file -> mesh file",
                         description="Reconstruct a mesh from a point cloud (.pts/.xyz/.ply, "
                                     "LAS/LAZ, E57).")
    rec.add_argument("input", help="point cloud: .pts/.xyz (x y z nx ny nz per line), .ply, "
                                   ".las/.laz or .e57")
    rec.add_argument("--classes", type=parse_classes, metavar="CODES",
                     help="LAS/LAZ only: keep the points of these classification codes, e.g. "
                          "2,6 (ground and buildings); default: every point")
    rec.add_argument("--out", "-o", required=True, help="output mesh, .ply or .obj")
    rec.add_argument("--blend", help="also save a .blend with the points and the result "
                                     "(needs bpy)")
    rec.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    rec.add_argument("--quiet", "-q", action="store_true", help="no progress lines on stderr")
    add_settings_arguments(rec)
    rec.set_defaults(func=cmd_reconstruct)

    rem = sub.add_parser("remesh", help="saved neural decoder -> mesh at another resolution",
                         description="Extract the surface of a decoder saved with --save-model "
                                     "(no training).")
    rem.add_argument("model", help="a decoder file written by --save-model")
    rem.add_argument("--out", "-o", required=True, help="output mesh, .ply or .obj")
    rem.add_argument("--resolution", type=int, default=256, help="grid cells along the longest "
                     "side (default: 256)")
    rem.add_argument("--padding", type=float, default=None, help="margin as a fraction of the "
                     "longest side (default: " + str(S.ReconstructionSettings().padding) + ")")
    rem.add_argument("--adaptive", action=argparse.BooleanOptionalAction, default=True,
                     help="coarse-to-fine extraction (default: on)")
    rem.add_argument("--device", default="cpu", choices=[d[0] for d in S.DEVICES])
    rem.add_argument("--quiet", "-q", action="store_true", help="no progress lines on stderr")
    rem.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    rem.set_defaults(func=cmd_remesh)

    ev = sub.add_parser("evaluate", help="score a mesh against a reference surface",
                        description="Chamfer-L1/L2, normal consistency, F-score, Hausdorff and "
                                    "Earth Mover's distance of MESH against REF; _rel values are "
                                    "divided by the reference's bounding-box diagonal (Chamfer-L2 "
                                    "by its square).")
    ev.add_argument("mesh", help="the reconstruction, .ply or .obj")
    ev.add_argument("--gt", required=True, help="reference: a .ply/.obj mesh, 'sphere' (unit, at "
                    "the origin) or 'sphere:cx,cy,cz,r'")
    ev.add_argument("--tau", help="F-score threshold: a distance, or a percentage of the "
                    "reference's diagonal like 0.5%% (default: "
                    f"{100 * EVALUATION.tau_rel:g}%%)")
    ev.add_argument("--samples", type=int, default=EVALUATION.samples, help="surface samples "
                    f"per mesh (default: {EVALUATION.samples})")
    ev.add_argument("--emd-samples", type=int, default=EVALUATION.emd_samples, help="points per "
                    f"mesh for the Earth Mover's distance (default: {EVALUATION.emd_samples}; 0 "
                    "skips it)")
    ev.add_argument("--input", help="the input point cloud, to add the distances from the input "
                    "points to the reconstruction")
    ev.add_argument("--seed", type=int, default=EVALUATION.seed, help="sampling seed (default: "
                    f"{EVALUATION.seed})")
    ev.add_argument("--max-memory-gb", type=float, default=S.ReconstructionSettings().max_memory_gb,
                    help="refuse sample counts whose estimated memory exceeds this (default: "
                    f"{S.ReconstructionSettings().max_memory_gb:g})")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=cmd_evaluate)

    fig = sub.add_parser("figure", help="render a comparison figure of methods (needs bpy)",
                         description="Reconstruct each input with each method and render a grid: "
                                     "one row per input; columns: the points, each method, the "
                                     "reference. Captions carry the metrics and times; a CSV and "
                                     "a Markdown table are written next to the PNG. Without "
                                     "--inputs: the source report's bunny-500, bunny-1000 and "
                                     "sphere against their ground truth.")
    fig.add_argument("--inputs", nargs="+", help="point clouds (default: the source report's)")
    fig.add_argument("--methods", nargs="+", default=["tangent", "neural"],
                     choices=[m[0] for m in S.METHODS], help="columns (default: tangent neural)")
    fig.add_argument("--gt", nargs="+", help="one reference per input: mesh file, 'sphere', "
                     "'sphere:cx,cy,cz,r' or 'none'")
    fig.add_argument("--out", "-o", required=True, help="the PNG to write")
    fig.add_argument("--engine", default="workbench", choices=["workbench", "cycles"],
                     help="render engine (default: workbench)")
    fig.add_argument("--cell-size", type=int, default=400, help="pixels per cell (default: 400)")
    fig.add_argument("--samples", type=int, default=EVALUATION.samples,
                     help="metric samples per surface")
    fig.add_argument("--emd-samples", type=int, default=EVALUATION.emd_samples,
                     help="EMD points per surface")
    fig.add_argument("--tau", help="F-score threshold as a percentage of the diagonal "
                     f"(default: {100 * EVALUATION.tau_rel:g}%%)")
    fig.add_argument("--up", default="auto", choices=["auto", "x", "y", "z"],
                     help="the data's up axis for the camera (auto: y for the bunny scans, else "
                          "z)")
    fig.add_argument("--quiet", "-q", action="store_true", help="no progress lines on stderr")
    add_settings_arguments(fig)
    fig.set_defaults(func=cmd_figure)

    demo = sub.add_parser("demo", help="reconstruct the clouds the project ships",
                          description="Reconstruct every cloud in data/ (or --inputs) with each "
                                      "method, score each result against the exact shape, and "
                                      "write the meshes, a comparison figure and its tables to "
                                      "--out.")
    demo.add_argument("--inputs", nargs="+", help="point clouds (default: data/*.pts)")
    demo.add_argument("--methods", nargs="+", default=["tangent", "poisson", "neural"],
                      choices=[m[0] for m in S.METHODS],
                      help="methods to run (default: tangent poisson neural)")
    demo.add_argument("--resolution", type=int, default=128, help="grid resolution")
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--figure", action=argparse.BooleanOptionalAction, default=True,
                      help="render comparison.png with bpy (default: on)")
    demo.add_argument("--cell-size", type=int, default=320, help="figure pixels per cell")
    demo.add_argument("--quiet", "-q", action="store_true", help="no progress lines")
    demo.set_defaults(func=cmd_demo)
    from . import batch, spaces_cli

    batch.add_parser(sub, add_settings_arguments, parse_classes, settings_from_args, _echo)
    spaces_cli.add_parsers(sub)
    return parser


def blender_argv(argv: list[str]) -> list[str]:
    """Blender passes its own arguments too; ours come after ``--``."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    restore = safeio.install_signal_handlers()
    try:
        return ns.func(ns)
    except KeyboardInterrupt as exc:
        if not isinstance(exc, safeio.Terminated) and safeio.stop_signal():
            exc = safeio.Terminated(safeio.stop_signal())  # interrupted after the grace time
        if not isinstance(exc, safeio.Terminated) or exc.name == "SIGINT":
            safeio.remove_live_temporaries()
            print("error: interrupted; no output was left half-written", file=sys.stderr)
            return 130
        # SIGTERM (kill, systemd, containers) or SIGHUP (a closed terminal): like Ctrl-C
        safeio.remove_live_temporaries()
        try:
            print(f"error: terminated by {exc.name}; no output was left half-written",
                  file=sys.stderr, flush=True)
        except OSError:  # SIGHUP: the terminal may be gone
            pass
        return exc.exit_code
    except core.SDFReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # e.g. an output folder that is read-only
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        if exc.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
            print(f"error: the disk is full (no space left on the device){where}; free some "
                  "space or write to another disk.", file=sys.stderr)
            return 1
        print(f"error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except MemoryError:
        print("error: ran out of memory; lower --resolution (or the samples per point).",
              file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        print(f"error: this command needs the '{exc.name}' package, which is not installed "
              "here (run ./scripts/setup.sh, or use Blender's Python).", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: still one line (the traceback with --debug)
        if getattr(ns, "debug", False):
            import traceback

            traceback.print_exc()
        print(f"error: internal error: {type(exc).__name__}: {exc} (run again with --debug "
              "for the traceback, and please report it)", file=sys.stderr)
        return 1
    finally:
        restore()


if __name__ == "__main__":
    in_blender = "bpy" in sys.modules or Path(sys.argv[0]).name.lower().startswith("blender")
    code = main(blender_argv(sys.argv) if in_blender else sys.argv[1:])
    if code:
        sys.exit(code)
