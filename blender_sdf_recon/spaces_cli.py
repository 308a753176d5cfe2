"""The shape-space commands of ``python -m blender_sdf_recon``::

    collection generate --family sofa --count 96 --seed 0 --out DIR
    collection import SRC --out DIR
    space train DIR --model deepsdf --preset fast --out space.safetensors
    space train DIR --model imnet --preset fast --out im.safetensors
    space train-gan im.safetensors --out gan.safetensors
    space generate gan.safetensors --count 16 --seed 0 --out DIR
    space interpolate space.safetensors --from A --to B --steps 8 --out DIR
    space info space.safetensors
    evaluate-set GEN_DIR --reference REF_DIR --json
    compare-spaces DIR --models deepsdf onet sap --noise 0.005 0.025 --out REPORT

``space train`` also runs under ``torchrun --nproc-per-node N -m blender_sdf_recon space train
...``: the shapes are sharded by rank, rank 0 writes the file and prints the summary.
Errors surface as one ``error:`` line through ``cli.main``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from . import core
from .core import spec
from .core.io import safeio
from .core.progress import CheckOnly


def _echo(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _progress(ns):
    rank = int(os.environ.get("RANK", "0") or 0)
    return core.Progress(echo=None if ns.quiet or rank != 0 else _echo)


# -- collection --------------------------------------------------------------------------------


def cmd_collection_generate(ns) -> int:
    from .core.data import collection
    split = spec.from_arguments(collection.SplitSettings, ns, "split.")
    t0 = time.perf_counter()
    coll = collection.generate(ns.family, ns.count, split.seed, ns.out,
                               test_fraction=split.test_fraction, progress=_progress(ns),
                               overwrite=ns.overwrite, val_fraction=split.val_fraction,
                               **({"resolution": ns.resolution} if ns.resolution else {}))
    return _print_collection(ns, coll, time.perf_counter() - t0)


def cmd_collection_import(ns) -> int:
    from .core.data import collection
    split = spec.from_arguments(collection.SplitSettings, ns, "split.")
    t0 = time.perf_counter()
    coll = collection.import_folder(ns.source, ns.out, test_fraction=split.test_fraction,
                                    seed=split.seed, progress=_progress(ns),
                                    overwrite=ns.overwrite, val_fraction=split.val_fraction)
    return _print_collection(ns, coll, time.perf_counter() - t0)


def _print_collection(ns, coll, seconds: float) -> int:
    summary = {"out": str(ns.out), "shapes": len(coll), "train": len(coll.train),
               "test": len(coll.test), "val": len(coll.val), "source": coll.source,
               "family": coll.family, "seconds": round(seconds, 3)}
    if ns.json:
        print(json.dumps(summary))
    else:
        val = f", {len(coll.val)} validation" if coll.val else ""
        print(f"{ns.out}: {len(coll)} shapes ({len(coll.train)} train, {len(coll.test)} "
              f"test{val}) in {seconds:.1f} s")
    return 0


# -- space -------------------------------------------------------------------------------------


def _model_options(parser: argparse.ArgumentParser) -> None:
    """One option per settings field of every registered space model (defaults None: only
    what is given overrides the preset)."""
    from .core import settings as S
    from .core import spaces
    seen: set[str] = {"--out", "--model", "--json", "--quiet", "--epochs", "--seed",
                      "--device", "--preset", "--threads"}
    for model in spaces.REGISTRY.values():
        group = parser.add_argument_group(f"{model.id} options")
        for f, meta in S.iter_fields(model.settings):
            flag = spec.option(f.name, meta)
            if flag in seen:
                continue
            seen.add(flag)
            spec.add_argument(group, f, f"model.{f.name}")


def space_settings(ns):
    """The chosen model's settings: its preset, then every option given."""
    from .core import spaces
    model = spaces.get(ns.model)
    given = {k[len("model."):]: v for k, v in vars(ns).items()
             if k.startswith("model.") and v is not None}
    for name in ("epochs", "seed", "device", "threads"):
        if getattr(ns, name, None) is not None:
            given[name] = getattr(ns, name)
    known = {f for f in model.settings.__dataclass_fields__}
    unknown = sorted(set(given) - known)
    if unknown:
        raise core.SDFReconError(f"{', '.join('--' + u.replace('_', '-') for u in unknown)} "
                                 f"do not apply to --model {model.id}.")
    return model, model.preset(ns.preset, **given)


def cmd_space_train(ns) -> int:
    from .core.data import collection
    from .core.io import pointio
    model, settings = space_settings(ns)
    missing = model.missing()
    if missing:
        raise core.SDFReconError(f"{model.label} needs {', '.join(missing)}, which is not "
                                 "installed in this Python.")
    out = pointio.check_output(ns.out, (".safetensors", ".pt"))
    coll = collection.load(ns.collection)
    safeio.refuse_same([("--out", out)], [("the collection's manifest",
                                           coll.root / collection.MANIFEST)]
                       + [(f"the collection's mesh {n}", coll.path(n)) for n in coll.names])
    if not coll.train:
        raise core.SDFReconError(f"the collection {ns.collection} has no training shapes.")
    t0 = time.perf_counter()
    space = model.train(coll, settings, progress=_progress(ns))
    seconds = time.perf_counter() - t0
    if int(os.environ.get("RANK", "0") or 0) != 0:
        return 0  # one checkpoint, written by rank 0
    space.save(out)
    history = getattr(space, "history", {}) or {}
    summary = {"out": str(out), "model": model.id, "shapes": len(coll.train),
               "seconds": round(seconds, 2), "preset": settings.preset,
               "final_loss": (history.get("epoch_loss") or [None])[-1],
               "world_size": history.get("world_size", 1)}
    if ns.json:
        print(json.dumps(summary, default=float))
    else:
        loss = summary["final_loss"]
        print(f"{out}: {model.label} space of {len(coll.train)} shapes in {seconds:.1f} s"
              + (f", final loss {loss:.5f}" if loss is not None else ""))
    return 0


def _code_for(model, space, what: str, st, progress):
    """A latent code: a training shape's by name, or one fitted to a point-cloud file."""
    if what in getattr(space, "names", []):
        return space.code(what), {"source": "training shape", "name": what}
    path = Path(what)
    if not path.is_file():
        names = ", ".join(list(space.names)[:5])
        raise core.SDFReconError(f"'{what}' is neither a training shape of this space (e.g. "
                                 f"{names}) nor a point-cloud file.")
    import numpy as np

    from .core.methods import prior
    cloud = core.read_points(path, require_normals=False)
    for line in cloud.warnings:
        print(f"warning: {line}", file=sys.stderr)
    points = cloud.points
    centre, scale = (np.zeros(3), 1.0) if st.frame == "space" else prior.fit_frame(points)
    code, info = model.fit(space, (points - centre) / scale, cloud.normals,
                           iterations=st.iterations, progress=progress)
    return code, {"source": str(path), "residual": info.get("residual")}


def cmd_space_interpolate(ns) -> int:
    from .core import spaces
    from .core.meshing import budget
    from .core.spaces.deepsdf import model as autodecoder
    st = spec.from_arguments(spaces.InterpolationSettings, ns, "interp.")
    budget.check_memory(spaces.unit_grid(st.resolution), True, 4.0)
    names = [f"step_{i:03d}.ply" for i in range(st.steps)] + ["interpolation.json"]
    folder = _results_folder(ns, "space interpolate", r"^step_\d{3,}\.ply$",
                             "interpolation.json", names,
                             [("the space file", ns.space), ("--from", ns.source),
                              ("--to", ns.target)])
    out = folder.root
    progress = _progress(ns)
    model, space = spaces.load(ns.space, st.device)
    model.check_latent("interpolation")
    code_a, info_a = _code_for(model, space, ns.source, st, progress)
    code_b, info_b = _code_for(model, space, ns.target, st, progress)
    codes = autodecoder.interpolate(code_a, code_b, st.steps)
    rows = []
    for i, code in enumerate(codes):
        progress.update("meshing", i / len(codes), detail=f"step {i + 1}/{len(codes)}")
        mesh = spaces.mesh_of(model, space, code, st.resolution,
                              progress=CheckOnly(progress),
                              min_piece=st.min_piece)
        path = folder.path(f"step_{i:03d}.ply")
        core.write_mesh(path, mesh)
        rows.append({"step": i, "t": i / (len(codes) - 1), "file": str(path),
                     "faces": mesh.num_faces, "components": mesh.component_count(),
                     "closed": mesh.is_closed()})
    summary = {"out": str(out), "from": info_a, "to": info_b, "steps": rows,
               "single_closed_component": sum(r["components"] == 1 and r["closed"]
                                              for r in rows)}
    safeio.write_json(folder.path("interpolation.json"), summary, default=float)
    folder.finish()
    if ns.json:
        print(json.dumps(summary, default=float))
    else:
        for r in rows:
            print(f"{r['file']}: t={r['t']:.3f}, {r['faces']:,} faces, {r['components']} "
                  f"component(s){'' if r['closed'] else ', open'}")
        print(f"{summary['single_closed_component']} of {len(rows)} steps are one closed "
              "component")
    return 0


def _results_folder(ns, command: str, pattern: str, summary: str, names, inputs):
    """The --out folder of a command that writes a folder of results, checked before any
    work: every name can be created there, none of them is an input, and a result file no
    earlier run recorded is refused (see :class:`.safeio.OutputFolder`)."""
    folder = safeio.OutputFolder(ns.out, command, pattern, legacy=summary)
    folder.check(names)
    safeio.refuse_same([("--out", folder.root / n) for n in names + [safeio.OUTPUTS_MANIFEST]],
                       [(label, path) for label, path in inputs if Path(path).exists()])
    return folder


def cmd_space_train_gan(ns) -> int:
    from .core import spaces
    from .core.io import pointio
    from .core.spaces.imnet import model as imnet
    given = {k[len("gan."):]: v for k, v in vars(ns).items()
             if k.startswith("gan.") and v is not None}
    settings = imnet.gan_preset(ns.preset, **given)
    out = pointio.check_output(ns.out, (".safetensors", ".pt"))
    safeio.refuse_same([("--out", out)], [("the IM-NET space", ns.space)])
    model, space = spaces.load(ns.space, settings.device)
    if model.id != "imnet":
        raise core.SDFReconError(f"{ns.space} is a {model.label} space; IM-GAN trains on the "
                                 "features of an IM-NET space ('space train DIR --model imnet').")
    t0 = time.perf_counter()
    imnet.train_gan(space, settings, progress=_progress(ns))
    seconds = time.perf_counter() - t0
    space.save(out)
    summary = {"out": str(out), "model": "imgan", "features": len(space.codes),
               "seconds": round(seconds, 2), "preset": settings.preset,
               "iterations": settings.iterations,
               "wasserstein": (space.gan_history.get("wasserstein") or [None])[-1]}
    if ns.json:
        print(json.dumps(summary, default=float))
    else:
        print(f"{out}: IM-GAN on {len(space.codes)} features in {seconds:.1f} s "
              f"({settings.iterations} iterations)")
    return 0


def cmd_space_generate(ns) -> int:
    from .core import spaces
    from .core.meshing import budget
    st = spec.from_arguments(spaces.GenerationSettings, ns, "gen.")
    budget.check_memory(spaces.unit_grid(st.resolution), True, 4.0)
    names = [f"shape_{i:03d}.ply" for i in range(st.count)] + ["generation.json"]
    folder = _results_folder(ns, "space generate", r"^shape_\d{3,}\.ply$", "generation.json",
                             names, [("the space file", ns.space)])
    progress = _progress(ns)
    model, space = spaces.load(ns.space, st.device)
    if not getattr(space, "can_generate", False):
        how = ("train one with 'python -m blender_sdf_recon space train-gan SPACE --out GAN'"
               if model.id == "imnet" else
               f"only IM-NET spaces get one (IM-GAN), not {model.label} spaces")
        raise core.SDFReconError(f"{ns.space} has no generator; {how}.")
    out = folder.root
    codes = space.generate(st.count, st.seed)
    check = CheckOnly(progress)
    rows = []
    for i, code in enumerate(codes):
        progress.update("meshing", i / len(codes), detail=f"shape {i + 1}/{len(codes)}")
        name, distance = space.nearest(code)
        try:
            mesh = spaces.mesh_of(model, space, code, st.resolution, progress=check,
                                  min_piece=st.min_piece)
        except core.NoSurfaceError:
            rows.append({"index": i, "file": None, "faces": 0, "components": 0,
                         "closed": False, "empty": True, "nearest_training_shape": name,
                         "nearest_distance": distance})
            continue
        path = folder.path(f"shape_{i:03d}.ply")
        core.write_mesh(path, mesh)
        rows.append({"index": i, "file": str(path), "faces": mesh.num_faces,
                     "components": mesh.component_count(), "closed": mesh.is_closed(),
                     "nearest_training_shape": name, "nearest_distance": distance})
    single = sum(r["components"] == 1 and r["closed"] for r in rows)
    summary = {"out": str(out), "space": str(ns.space), "count": len(rows), "seed": st.seed,
               "resolution": st.resolution, "shapes": rows,
               "single_closed_component": single,
               "empty": sum(bool(r.get("empty")) for r in rows)}
    safeio.write_json(folder.path("generation.json"), summary, default=float)
    folder.finish()  # a shape that came out empty this time leaves no older file behind
    if ns.json:
        print(json.dumps(summary, default=float))
    else:
        for r in rows:
            if r.get("empty"):
                print(f"shape {r['index']}: no surface (the decoder is outside everywhere)")
                continue
            print(f"{r['file']}: {r['faces']:,} faces, {r['components']} component(s)"
                  f"{'' if r['closed'] else ', open'}")
        print(f"{single} of {len(rows)} shapes are one closed component")
    return 0


def cmd_space_info(ns) -> int:
    from dataclasses import asdict

    from .core import spaces

    model, space = spaces.load(ns.space, "cpu")
    info = {"kind": model.id, "shapes": len(space.names), "names": list(space.names),
            "settings": asdict(space.settings),
            "history": {k: v for k, v in (space.history or {}).items() if k != "epoch_loss"}}
    generator = getattr(space, "gan_settings", None) if getattr(space, "can_generate",
                                                                  False) else None
    if generator is not None:
        info["generator"] = asdict(generator)
    if ns.json:
        print(json.dumps(info, default=float))
    else:
        print(f"{ns.space}: {model.label} space of {len(space.names)} shapes "
              + (f"(latent {space.settings.latent_dim}, " if hasattr(space.settings,
                                                                   "latent_dim") else "(")
              + f"preset {space.settings.preset}"
              f"{', with an IM-GAN generator' if generator is not None else ''})")
    return 0


# -- evaluate-set ------------------------------------------------------------------------------


def cmd_evaluate_set(ns) -> int:
    from .core.eval import setmetrics
    st = spec.from_arguments(setmetrics.SetEvaluationSettings, ns, "set.")
    result = setmetrics.evaluate_dirs(ns.generated, ns.reference, samples=st.samples,
                                      seed=st.seed, progress=_progress(ns),
                                      max_memory_gb=st.max_memory_gb)
    if ns.json:
        print(json.dumps(result, default=lambda v: v if not isinstance(v, Path) else str(v)))
    else:
        print(setmetrics.format_table(result))
    return 0


# -- compare-spaces ----------------------------------------------------------------------------


def _given_spaces(items) -> dict:
    out = {}
    for item in items or []:
        model_id, sep, path = item.partition("=")
        if not sep or not model_id or not path:
            raise core.SDFReconError(f"--space takes MODEL=FILE (e.g. deepsdf=sofa.safetensors);"
                                     f" got '{item}'.")
        out[model_id] = path
    return out


def cmd_compare_spaces(ns) -> int:
    from .core import spaces
    from .core.data import collection
    from .core.eval import compare
    for model_id in ns.models:
        spaces.get(model_id)
    given = _given_spaces(ns.space)
    unknown = sorted(set(given) - set(ns.models))
    if unknown:
        raise core.SDFReconError(f"--space names {', '.join(unknown)}, which is not in "
                                 "--models.")
    overrides = {m: {"epochs": ns.epochs} for m in ns.models} if ns.epochs else None
    coll = collection.load(ns.collection)
    # every option is checked before hours of training
    compare.check_options(coll, ns.models, ns.noise, ns.methods, preset=ns.preset,
                          points=ns.points, resolution=ns.resolution, iterations=ns.iterations,
                          samples=ns.samples, emd_samples=ns.emd_samples, shapes=ns.shapes,
                          epochs=ns.epochs, given=given, model_overrides=overrides)
    out = Path(ns.out)
    if out.exists() and os.path.samefile(out, coll.root):
        raise core.SDFReconError(f"--out {out} is the collection's own folder; give the report "
                                 "a folder of its own.")
    safeio.refuse_same([("--out", out / "models")], [("the collection", coll.root)])
    if ns.figure:
        try:
            import bpy  # noqa: F401  (the figure is rendered by Blender)
        except ImportError:
            raise core.SDFReconError("the comparison figure is rendered with Blender's bpy, "
                                     "which this Python lacks; add --no-figure, or run it "
                                     "with the bpy module installed.") from None
    echo = None if ns.quiet else _echo
    t0 = time.perf_counter()
    report = compare.run(coll, ns.models, ns.noise, ns.methods, ns.out, preset=ns.preset,
                         points=ns.points, resolution=ns.resolution, iterations=ns.iterations,
                         samples=ns.samples, emd_samples=ns.emd_samples, shapes=ns.shapes,
                         given=given, device=ns.device, fresh=ns.fresh,
                         progress=_progress(ns), echo=echo, model_overrides=overrides)
    pngs = []
    if ns.figure:
        import bpy

        from .blender import figure
        bpy.ops.wm.read_homefile(use_empty=True)
        pngs = figure.compare_figures(report, coll, ns.points, shapes=ns.shapes)
    out = Path(ns.out)
    if ns.json:
        print(json.dumps({"table": report.table, "models": report.models,
                          "files": [str(out / n) for n in ("table.md", "table.csv",
                                                             "per_shape.csv")]
                          + [str(p) for p in pngs],
                          "seconds": round(time.perf_counter() - t0, 1)}, default=float))
    else:
        print((out / "table.md").read_text())
        for p in [out / "table.md", out / "table.csv", out / "per_shape.csv", *pngs]:
            print(p)
    return 0


def _output_flags(parser, what: str = "a JSON summary") -> None:
    """--json and --quiet, as every subcommand has them."""
    parser.add_argument("--json", action="store_true", help=f"print {what}")
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")


def add_parsers(sub) -> None:
    from .core import spaces
    from .core.data import collection, families
    from .core.eval import setmetrics
    col = sub.add_parser("collection", help="make a shape collection (for shape spaces)",
                         description="A collection: closed meshes normalised to the unit "
                                     "sphere with a fixed train/test split and a manifest, "
                                     "collection.json.")
    csub = col.add_subparsers(dest="collection_command", required=True, metavar="ACTION")
    gen = csub.add_parser("generate", help="procedural shapes of a built-in family")
    gen.add_argument("--family", required=True, choices=list(families.FAMILIES))
    gen.add_argument("--count", type=int, required=True, help="number of shapes")
    gen.add_argument("--resolution", type=int, default=None, help="marching-cubes grid of each "
                     "shape (default: the family's)")
    imp = csub.add_parser("import", help="a folder of your meshes (.ply .obj .stl .off)")
    imp.add_argument("source", help="folder of meshes")
    for p, func in ((gen, cmd_collection_generate), (imp, cmd_collection_import)):
        p.add_argument("--out", "-o", required=True, help="the collection folder to write")
        spec.add_arguments(p, collection.SplitSettings, "split.")
        p.add_argument("--overwrite", action="store_true", help="replace a collection there")
        _output_flags(p)
        p.set_defaults(func=func)

    sp = sub.add_parser("space", help="train and use learned shape spaces",
                        description="Shape spaces learned from a collection: train one, "
                                    "interpolate between shapes; reconstruct with one through "
                                    "'reconstruct --method prior --space FILE'.")
    ssub = sp.add_subparsers(dest="space_command", required=True, metavar="ACTION")
    tr = ssub.add_parser("train", help="train a space on a collection's training split")
    tr.add_argument("collection", help="the collection folder")
    tr.add_argument("--model", default="deepsdf", choices=list(spaces.REGISTRY),
                    help="the kind of space (default: deepsdf)")
    tr.add_argument("--preset", default="fast", help="the model's recipe: fast, reference or "
                    "custom (default: fast)")
    tr.add_argument("--out", "-o", required=True, help="the space file (.safetensors)")
    tr.add_argument("--epochs", type=int, default=None, help="passes over the collection")
    tr.add_argument("--seed", type=int, default=None, help="random seed")
    tr.add_argument("--device", default=None, choices=["cpu", "cuda", "mps", "auto"],
                    help="where to train (default: cpu)")
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    _output_flags(tr)
    _model_options(tr)
    tr.set_defaults(func=cmd_space_train)

    it = ssub.add_parser("interpolate", help="meshes along the line between two shapes' codes")
    it.add_argument("space", help="the space file")
    it.add_argument("--from", dest="source", required=True, help="a training shape's name, or "
                    "a point cloud (fitted first)")
    it.add_argument("--to", dest="target", required=True, help="likewise")
    it.add_argument("--out", "-o", required=True, help="folder for step_000.ply ...")
    spec.add_arguments(it, spaces.InterpolationSettings, "interp.")
    _output_flags(it)
    it.set_defaults(func=cmd_space_interpolate)

    from .core import settings as S
    from .core.spaces.imnet import model as imnet
    tg = ssub.add_parser("train-gan", help="train IM-GAN (a latent WGAN-GP) on an IM-NET "
                         "space's features", description="Writes a copy of the IM-NET space "
                         "with the generator in it; 'space generate' draws new shapes from it.")
    tg.add_argument("space", help="an IM-NET space file ('space train DIR --model imnet')")
    tg.add_argument("--out", "-o", required=True, help="the space file with the generator")
    tg.add_argument("--preset", default="fast", choices=["fast", "reference", "custom"],
                    help="the recipe (default: fast)")
    for f, _meta in S.iter_fields(imnet.GANSettings):
        if f.name != "preset":
            spec.add_argument(tg, f, f"gan.{f.name}")
    _output_flags(tg)
    tg.set_defaults(func=cmd_space_train_gan)

    ge = ssub.add_parser("generate", help="new shapes from a space's IM-GAN generator")
    ge.add_argument("space", help="a space file with a generator ('space train-gan')")
    ge.add_argument("--out", "-o", required=True, help="folder for shape_000.ply ... and "
                    "generation.json")
    spec.add_arguments(ge, spaces.GenerationSettings, "gen.")
    _output_flags(ge)
    ge.set_defaults(func=cmd_space_generate)

    info = ssub.add_parser("info", help="what a space file holds")
    info.add_argument("space")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_space_info)

    es = sub.add_parser("evaluate-set", help="COV, MMD and 1-NNA of a set of meshes against a "
                        "reference set",
                        description="Coverage, minimum matching distance and 1-nearest-"
                                    "neighbour accuracy over Chamfer-L1 and -L2 (the IM-NET / "
                                    "latent-GAN protocol without light-field descriptors). A "
                                    "folder with a collection.json contributes its test split.")
    es.add_argument("generated", help="folder of generated or reconstructed meshes")
    es.add_argument("--reference", required=True, help="folder of reference meshes")
    spec.add_arguments(es, setmetrics.SetEvaluationSettings, "set.")
    _output_flags(es, "one JSON object")
    es.set_defaults(func=cmd_evaluate_set)

    cs = sub.add_parser("compare-spaces", help="the Shape As Points document's Table 1: "
                        "learned spaces and per-shape methods on a collection's test shapes",
                        description="Trains (or reuses, from OUT/models/) each model on the "
                                    "collection's train split — ONet and SAP once per noise "
                                    "level — reconstructs every test shape from a noisy cloud "
                                    "of positions with every model and per-shape method, and "
                                    "writes table.md, table.csv, per_shape.csv and a figure "
                                    "per noise level. An interrupted run continues.")
    cs.add_argument("collection", help="the collection folder (its test split is scored)")
    cs.add_argument("--models", nargs="+", default=["deepsdf", "onet", "sap"],
                    choices=list(spaces.REGISTRY), help="shape-space models (default: deepsdf "
                    "onet sap)")
    cs.add_argument("--noise", nargs="+", type=float, default=[0.005, 0.025],
                    help="input noise levels, a fraction of the unit box (default: 0.005 "
                    "0.025)")
    cs.add_argument("--methods", nargs="*", default=["poisson", "neural", "sap"],
                    choices=["poisson", "neural", "sap"], help="per-shape methods on the same "
                    "inputs (default: poisson neural sap; none: give the flag alone)")
    cs.add_argument("--out", "-o", required=True, help="the report folder")
    cs.add_argument("--preset", default="fast", help="the models' recipe (default: fast)")
    cs.add_argument("--epochs", type=int, default=None, help="training epochs of every model "
                    "(default: the preset's)")
    cs.add_argument("--space", action="append", metavar="MODEL=FILE", help="use this space "
                    "file for MODEL instead of training (repeatable)")
    cs.add_argument("--points", type=int, default=3000, help="points per input cloud "
                    "(default: 3000)")
    cs.add_argument("--shapes", type=int, default=None, help="only the first N test shapes")
    cs.add_argument("--resolution", type=int, default=128, help="extraction grid (default: "
                    "128)")
    cs.add_argument("--iterations", type=int, default=400, help="code fitting steps of a "
                    "DeepSDF space (default: 400)")
    cs.add_argument("--samples", type=int, default=30000, help="points per surface for "
                    "Chamfer and normals (default: 30000)")
    cs.add_argument("--emd-samples", type=int, default=2000, help="points per surface for EMD "
                    "(default: 2000; fewer raise its floor: two 200-point samples of one "
                    "sofa are 0.16 apart)")
    cs.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
    cs.add_argument("--fresh", action="store_true", help="recompute every result (trained "
                    "models are still reused)")
    cs.add_argument("--figure", action=argparse.BooleanOptionalAction, default=True,
                    help="render the comparison figures (needs bpy; default: on)")
    _output_flags(cs, "one JSON summary")
    cs.set_defaults(func=cmd_compare_spaces)
