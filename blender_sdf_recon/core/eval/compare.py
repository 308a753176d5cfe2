"""The shape-space comparison of the Shape As Points document's Table 1 (``compare-spaces``):
learned spaces (DeepSDF, ONet, SAP, IM-NET) trained on a collection's train split and the
per-shape methods (``poisson``, ``neural``, ``sap``) reconstructing the same noisy test clouds,
scored against the exact test shapes. No bpy (the figure is drawn by ``blender/figure.py``).

Inputs
    For each test shape and each noise level: ``points`` positions drawn by area on the exact
    mesh with Gaussian noise (:func:`.collection.input_cloud`; the noise in the documents'
    convention, a fraction of the unit box their shapes fill). Every row gets the same clouds
    and no normals: the spaces fit positions only, ``poisson`` and ``neural`` estimate normals
    first (today's path for such clouds), ``sap`` needs none.

Models
    A space model with a ``noise`` setting (ONet, SAP) is trained once per noise level, on
    clouds with that noise, as the document trains SAP at σ = 0.005 and 0.025; one without
    (DeepSDF, IM-NET) is trained once and fitted at every level. Trained files are kept in
    ``REPORT/models/`` and reused when their settings and training shapes match (``given``:
    a model id -> file to use instead, e.g. a space trained earlier).

Scores (the collection's unit-sphere frame, as the other shape-space tables)
    Chamfer-L2 ``(mean d(a, B)^2 + mean d(b, A)^2) / 2`` and normal consistency over
    ``samples`` points each way, EMD (mean matched distance) over ``emd_samples``; a row's mean
    and median over the test shapes. A reconstruction with no surface counts as failed (its
    scores are left out of the means, and the table says how many).

Results are written after every reconstruction to ``REPORT/results.json`` (keyed by the row,
the shape and everything that decides the result), so an interrupted run continues where it
stopped; ``table.md`` / ``table.csv`` (Table-1 style) and ``per_shape.csv`` at the end.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import NoSurfaceError, SDFReconError
from ..io.safeio import atomic_write, write_json, write_text
from ..io.spacefile import learned_settings
from ..progress import ensure

METHODS = ("poisson", "neural", "sap")
#: per-shape methods' settings: positions only, so Poisson and the neural decoder estimate
#: the normals (the project's whole estimate); SAP starts from its own PCA normals
METHOD_SETTINGS = {"poisson": {"normals": "estimate"}, "neural": {"normals": "estimate"},
                   "sap": {}}
#: the test shapes the figure shows
FIGURE_SHAPES = 4


@dataclass
class Row:
    """One row of the table: a learned space or a per-shape method at one noise level."""

    key: str  #: unique: "onet-space@0.005" (a learned space), "sap@0.005" (a method)
    label: str  #: what the table shows
    kind: str  #: "space" or "method"
    id: str  #: the model or method id
    noise: float
    space_file: str | None = None


@dataclass
class Report:
    rows: list[Row]
    results: dict  #: "row/shape" -> scores
    table: list[dict]  #: one summary per row
    out: Path
    models: dict = field(default_factory=dict)  #: model key -> {"file", "seconds", ...}

    def result(self, row: Row, shape: str) -> dict | None:
        return self.results.get(f"{row.key}/{shape}")


def _noise_text(noise: float) -> str:
    return f"{noise:g}"


def trains_per_noise(model) -> bool:
    return "noise" in model.settings.__dataclass_fields__


def plan(models, noises, methods) -> list[Row]:
    """The table's rows, grouped by noise level: spaces first, then per-shape methods."""
    from .. import methods as method_registry
    from .. import spaces

    rows = []
    for noise in noises:
        for model_id in models:
            model = spaces.get(model_id)
            # "-space": a model and a method may share an id (sap)
            rows.append(Row(f"{model_id}-space@{_noise_text(noise)}", model.label, "space",
                            model_id, float(noise)))
        for method_id in methods:
            if method_id not in METHOD_SETTINGS:
                raise SDFReconError(f"compare-spaces runs the per-shape methods "
                                    f"{', '.join(METHOD_SETTINGS)}; got '{method_id}'.")
            rows.append(Row(f"{method_id}@{_noise_text(noise)}",
                            method_registry.get(method_id).label, "method", method_id,
                            float(noise)))
    return rows


def _check_noises(noises) -> list[float]:
    out = []
    for v in noises:
        v = float(v)
        if not (math.isfinite(v) and 0 <= v <= 0.2):
            raise SDFReconError(f"noise {v} is outside 0 to 0.2 (the documents use 0.005 and "
                                "0.025: a fraction of the shapes' unit box).")
        out.append(v)
    if not out:
        raise SDFReconError("give at least one noise level (--noise 0.005).")
    return out


def _whole(flag: str, value, least: int, most: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or \
            not least <= int(value) <= most:
        raise SDFReconError(f"{flag} is {value}; give a whole number from {least:,} to "
                            f"{most:,}.")
    return int(value)


#: points per input cloud: enough for every row to reconstruct a surface
MIN_POINTS, MAX_POINTS = 16, 1_000_000


def check_options(collection, models, noises, methods, preset: str = "fast", points=3000,
                  resolution=128, iterations=400, samples=30_000, emd_samples=2000,
                  shapes=None, epochs=None, given=None, model_overrides=None,
                  max_memory_gb: float = 8.0) -> None:
    """Every option of :func:`run`, checked before any work (a training may take hours): the
    counts and their ranges, the grid's and the scores' memory, every model's preset and
    overrides, the noise levels and the rows, and that the collection has the shapes needed."""
    from .. import spaces
    from ..meshing.budget import check_memory
    from .metrics import check_evaluate_memory

    _whole("--points", points, MIN_POINTS, MAX_POINTS)
    _whole("--resolution", resolution, 8, 2048)
    check_memory(spaces.unit_grid(int(resolution)), True, max_memory_gb)
    _whole("--iterations", iterations, 1, 1_000_000)
    check_evaluate_memory(samples, emd_samples, max_memory_gb)
    if shapes is not None:
        _whole("--shapes", shapes, 1, 1_000_000)
    if epochs is not None:
        _whole("--epochs", epochs, 1, 1_000_000)
    noises = _check_noises(noises)
    plan(models, noises, methods)
    from ..io.safeio import check_regular

    for model_id, path in (given or {}).items():
        check_regular(path, f"space file for {model_id} (--space)")
    for model_id in models:
        model = spaces.get(model_id)
        if (given or {}).get(model_id):
            continue
        values = dict((model_overrides or {}).get(model_id) or {})
        if trains_per_noise(model):
            values["noise"] = noises[0]
        model.preset(preset, **values)
    if not list(collection.test):
        raise SDFReconError(f"the collection {collection.root} has no test shapes; make one "
                            "with a test fraction above 0.")
    if not collection.train and any(not (given or {}).get(m) for m in models):
        raise SDFReconError(f"the collection {collection.root} has no training shapes.")


# ----------------------------------------------------------------------------------------------
# models


def _model_file(out: Path, model, preset: str, noise: float | None) -> Path:
    tail = f"-{_noise_text(noise)}" if noise is not None else ""
    return out / "models" / f"{model.id}-{preset}{tail}.safetensors"


def _matches(space, settings, names) -> bool:
    """Whether a saved space was trained with ``settings`` on ``names``."""
    try:
        saved = learned_settings(space.settings)
    except TypeError:
        return False
    return list(space.names) == list(names) and saved == learned_settings(settings)


def ensure_space(collection, model, preset: str, noise: float | None, out: Path,
                 given: str | None = None, device: str = "cpu", progress=None, echo=None,
                 overrides: dict | None = None):
    """(space, info): the file ``given``, or REPORT/models' file when it matches the settings
    and training shapes, or a new training (saved there)."""
    if given:
        space = model.load(given, device)
        return space, {"file": str(given), "trained": False,
                       "seconds": (getattr(space, "history", {}) or {}).get("seconds")}
    values = dict(overrides or {})
    if noise is not None:
        values["noise"] = noise
    settings = model.preset(preset, **values)
    path = _model_file(out, model, preset, noise)
    if path.is_file():
        try:
            space = model.load(path, device)
        except SDFReconError:
            space = None
        if space is not None and _matches(space, settings, collection.train):
            return space, {"file": str(path), "trained": False,
                           "seconds": (space.history or {}).get("seconds")}
    if echo:
        echo(f"training {model.label}" + (f" at noise {noise:g}" if noise is not None else "")
             + f" on {len(collection.train)} shapes ...")
    settings.device = device
    t0 = time.perf_counter()
    space = model.train(collection, settings, progress=progress)
    seconds = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    space.save(path)
    return space, {"file": str(path), "trained": True, "seconds": seconds}


# ----------------------------------------------------------------------------------------------
# reconstruction and scores


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()
                          ).hexdigest()[:16]


def score(mesh, reference, samples: int, emd_samples: int) -> dict:
    from . import metrics

    m = metrics.evaluate(mesh, reference, samples=samples, emd_samples=emd_samples, seed=0)
    return {"chamfer_l2": m["chamfer_l2"], "emd": m["emd"],
            "normal_consistency": m["normal_consistency"], "faces": int(mesh.num_faces)}


def reconstruct_space(model, space, points, resolution: int, iterations: int, seed: int,
                      progress=None):
    """The mesh of ``space``'s fit to ``points`` (unit-sphere frame, positions only)."""
    from .. import spaces

    code, info = model.fit(space, points, None, iterations=iterations, progress=progress,
                           seed=seed)
    mesh = spaces.mesh_of(model, space, code, resolution, progress=progress)
    return mesh, {"residual": info.get("residual")}


def reconstruct_method(method_id: str, points, resolution: int, seed: int, progress=None):
    from ..reconstruct import reconstruct
    from ..settings import ReconstructionSettings

    settings = ReconstructionSettings(method=method_id, resolution=resolution, seed=seed,
                                      **METHOD_SETTINGS[method_id])
    result = reconstruct(points, None, settings, progress=progress)
    return result.mesh, {}


def cloud_seed(index: int, noise: float) -> int:
    """The seed of test shape ``index``'s input cloud at ``noise`` (the same for every row)."""
    return 1000 * int(index) + int(round(float(noise) * 1e5))


def mesh_path(out: Path, row: Row, shape: str) -> Path:
    """Where a run keeps the mesh of ``row`` for one of the figure's shapes."""
    return Path(out) / "meshes" / _noise_text(row.noise) / f"{shape}_{row.key.split('@')[0]}.ply"


def caption(value: dict | None, seconds: float | None = None, faces: int | None = None) -> str:
    """A figure cell's caption from :func:`score`'s values."""
    if not value or value.get("failed"):
        return "no surface"
    text = f"CD-L2 {1e3 * value['chamfer_l2']:.3f}e-3  EMD {1e2 * value['emd']:.2f}e-2"
    return text + (f"\n{seconds:.1f} s" if seconds is not None else "")


def _summary(row: Row, values: list[dict], count: int) -> dict:
    ok = [v for v in values if not v.get("failed")]

    def stat(name, f):
        xs = [v[name] for v in ok if v.get(name) is not None]
        return float(f(xs)) if xs else float("nan")

    return {"key": row.key, "label": row.label, "kind": row.kind, "id": row.id,
            "noise": row.noise, "shapes": count, "failed": count - len(ok),
            "chamfer_l2_mean": stat("chamfer_l2", np.mean),
            "chamfer_l2_median": stat("chamfer_l2", np.median),
            "emd_mean": stat("emd", np.mean), "emd_median": stat("emd", np.median),
            "normal_consistency": stat("normal_consistency", np.mean),
            "seconds_per_shape": stat("seconds", np.mean)}


def run(collection, models=("deepsdf", "onet", "sap"), noises=(0.005, 0.025),
        methods=METHODS, out="report", preset: str = "fast", points: int = 3000,
        resolution: int = 128, iterations: int = 400, samples: int = 30_000,
        emd_samples: int = 2000, shapes: int | None = None, given: dict | None = None,
        device: str = "cpu", fresh: bool = False, progress=None, echo=None,
        model_overrides: dict | None = None) -> Report:
    """Train (or reuse) every model, reconstruct every test shape's noisy cloud with every row,
    score, and write the tables (see the module docstring). ``shapes``: only the first so many
    test shapes; ``given``: model id -> space file to use as is; ``model_overrides``: model id
    -> settings to change from the preset (e.g. fewer epochs)."""
    from .. import spaces
    from ..data.collection import input_cloud
    from ..io.pointio import write_mesh

    progress = ensure(progress)
    check_options(collection, models, noises, methods, preset=preset, points=points,
                  resolution=resolution, iterations=iterations, samples=samples,
                  emd_samples=emd_samples, shapes=shapes, given=given,
                  model_overrides=model_overrides)
    noises = _check_noises(noises)
    rows = plan(models, noises, methods)
    for model_id in models:
        missing = spaces.get(model_id).missing()
        if missing:
            raise SDFReconError(f"{spaces.get(model_id).label} needs {', '.join(missing)}, "
                                "which is not installed in this Python.")
    test = list(collection.test)[: shapes or None]
    if not test:
        raise SDFReconError(f"the collection {collection.root} has no test shapes; make one "
                            "with a test fraction above 0.")
    if not collection.train and any(not (given or {}).get(m) for m in models):
        raise SDFReconError(f"the collection {collection.root} has no training shapes.")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = out / "results.json"
    results = {}
    if store.is_file() and not fresh:
        try:
            results = json.loads(store.read_text())
        except (OSError, ValueError):
            results = {}
    keys = results.setdefault("_keys", {})

    def save():
        write_json(store, results, default=float)

    models_info = {}
    loaded = {}
    for row in rows:
        if row.kind != "space":
            continue
        model = spaces.get(row.id)
        noise = row.noise if trains_per_noise(model) else None
        mkey = f"{row.id}@{_noise_text(noise)}" if noise is not None else row.id
        if mkey not in loaded:
            loaded[mkey] = ensure_space(collection, model, preset, noise, out,
                                        (given or {}).get(row.id), device, progress, echo,
                                        (model_overrides or {}).get(row.id))
            models_info[mkey] = loaded[mkey][1]
        row.space_file = models_info[mkey]["file"]

    refs = {name: collection.mesh(name) for name in test}
    total = len(rows) * len(test)
    done = 0
    for row in rows:
        model = spaces.get(row.id) if row.kind == "space" else None
        space = None
        for i, name in enumerate(test):
            progress.update("comparing", done / total, detail=f"{row.key} {name}")
            done += 1
            seed = cloud_seed(i, row.noise)
            decided = _key(row.key, name, points, seed, resolution, iterations, samples,
                           emd_samples, row.space_file and Path(row.space_file).stat().st_mtime
                           if row.space_file else None)
            rkey = f"{row.key}/{name}"
            if rkey in results and keys.get(rkey) == decided:
                continue
            pts, _ = input_cloud(refs[name], points, row.noise, seed)
            t0 = time.perf_counter()
            try:
                if row.kind == "space":
                    if space is None:
                        space = loaded[f"{row.id}@{_noise_text(row.noise)}"
                                       if trains_per_noise(model) else row.id][0]
                    mesh, extra = reconstruct_space(model, space, pts, resolution, iterations,
                                                    seed=i, progress=progress)
                else:
                    mesh, extra = reconstruct_method(row.id, pts, resolution, seed=i,
                                                     progress=progress)
                seconds = time.perf_counter() - t0
                if mesh.num_faces == 0:
                    raise NoSurfaceError("the reconstruction has no faces")
                value = score(mesh, refs[name], samples, emd_samples) | extra
                value["seconds"] = seconds
                if i < FIGURE_SHAPES:
                    path = mesh_path(out, row, name)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_mesh(path, mesh)
            except NoSurfaceError as exc:
                value = {"failed": True, "error": str(exc),
                         "seconds": time.perf_counter() - t0}
            results[rkey] = value
            keys[rkey] = decided
            save()
            if echo:
                echo(f"{row.key:18s} {name:12s} "
                     + ("failed" if value.get("failed") else
                        f"CD-L2 {1e3 * value['chamfer_l2']:.3f}e-3 EMD {value['emd']:.4f}")
                     + f" {value['seconds']:.1f} s")
    progress.update("comparing", 1.0)
    table = [_summary(row, [results[f"{row.key}/{n}"] for n in test], len(test))
             for row in rows]
    report = Report(rows, results, table, out, models_info)
    write_tables(report, test, collection, points=points, resolution=resolution)
    return report


# ----------------------------------------------------------------------------------------------
# tables


def _fmt(v, scale=1.0, digits=3) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{scale * v:.{digits}f}"


def markdown(report: Report, collection=None, points: int = 3000, resolution: int = 128) -> str:
    lines = []
    noises = sorted({r["noise"] for r in report.table})
    what = f"{collection.root.name} " if collection is not None else ""
    n = report.table[0]["shapes"] if report.table else 0
    lines.append(f"{n} unseen {what}test shapes; {points:,} input points with Gaussian noise σ "
                 "(a fraction of the unit box, the documents' convention), positions only; "
                 f"meshes at {resolution}³. Chamfer-L2 and EMD in the collection's unit-sphere "
                 "frame (the documents' unit box would give a quarter of the Chamfer-L2 and "
                 "half the EMD).")
    lines.append("")
    lines.append("| method | σ | Chamfer-L2 ×10⁻³ mean | median | EMD ×10⁻² mean | median | "
                 "normal consistency | s / shape | training s | failed |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for noise in noises:
        for r in (t for t in report.table if t["noise"] == noise):
            train = ""
            if r["kind"] == "space":
                info = report.models.get(f"{r['id']}@{_noise_text(noise)}") or \
                    report.models.get(r["id"]) or {}
                train = _fmt(info.get("seconds"), digits=0)
            label = r["label"] + (" (space)" if r["kind"] == "space" else "")
            lines.append(f"| {label} | {noise:g} | {_fmt(r['chamfer_l2_mean'], 1e3)} | "
                         f"{_fmt(r['chamfer_l2_median'], 1e3)} | {_fmt(r['emd_mean'], 1e2)} | "
                         f"{_fmt(r['emd_median'], 1e2)} | {_fmt(r['normal_consistency'])} | "
                         f"{_fmt(r['seconds_per_shape'], digits=1)} | {train} | "
                         f"{r['failed']} / {r['shapes']} |")
    return "\n".join(lines) + "\n"


def write_tables(report: Report, test, collection=None, points: int = 3000,
                 resolution: int = 128) -> tuple[Path, Path, Path]:
    out = report.out
    md = out / "table.md"
    write_text(md, markdown(report, collection, points, resolution))
    table_csv = out / "table.csv"
    with atomic_write(table_csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(report.table[0]))
        w.writeheader()
        w.writerows(report.table)
    per_shape = out / "per_shape.csv"
    with atomic_write(per_shape, "w", newline="") as fh:
        names = ["row", "shape", "chamfer_l2", "emd", "normal_consistency", "faces", "seconds",
                 "residual", "failed", "error"]
        w = csv.DictWriter(fh, fieldnames=names, extrasaction="ignore")
        w.writeheader()
        for row in report.rows:
            for name in test:
                value = report.result(row, name) or {}
                w.writerow({"row": row.key, "shape": name, **value})
    write_json(out / "models.json", report.models, default=float)
    return md, table_csv, per_shape
