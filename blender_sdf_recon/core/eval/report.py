"""Tables of reconstruction results and their metrics (CSV and Markdown). No bpy."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.safeio import atomic_write, write_text
from ..settings import METHODS
from .metrics import EVALUATION

METHOD_TITLES = {m[0]: m[1] for m in METHODS}
TABLE_KEYS = ["chamfer_l1", "chamfer_l1_rel", "chamfer_l2", "chamfer_l2_rel",
              "normal_consistency", "fscore", "precision", "recall", "tau_rel", "hausdorff",
              "hausdorff_rel", "emd", "emd_rel", "input_mean", "input_max"]


@dataclass
class FigureRow:
    """What one row shows and scores."""

    label: str
    points: np.ndarray
    normals: np.ndarray
    up: str = "z"
    results: list = field(default_factory=list)  # (method, Mesh, seconds, metrics or None)
    reference: object = None  # Mesh, Sphere or None
    reference_label: str = ""
    #: method -> (V, 4) vertex colours a result is drawn with instead of its material (its
    #: error colours after Evaluate)
    colors: dict = field(default_factory=dict)


def run_methods(row: FigureRow, methods, settings_for, samples: int = EVALUATION.samples,
                emd_samples: int = EVALUATION.emd_samples, tau_rel: float = EVALUATION.tau_rel,
                mesh_dir=None,
                echo=None) -> FigureRow:
    """Reconstruct ``row``'s cloud with each method (settings from ``settings_for(method)``),
    score every result against ``row.reference`` when there is one, and append (method, mesh,
    seconds, metrics or None) to ``row.results``. ``mesh_dir``: also write each result there
    as ``<label>_<method>.ply``. Shared by the figure command and the demo."""
    import time

    from ..io.pointio import write_mesh
    from ..reconstruct import reconstruct
    from .metrics import evaluate

    for method in methods:
        t0 = time.perf_counter()
        result = reconstruct(row.points, row.normals, settings_for(method))
        seconds = time.perf_counter() - t0
        m = None
        if row.reference is not None:
            m = evaluate(result.mesh, row.reference, samples=samples, emd_samples=emd_samples,
                         tau_rel=tau_rel, input_points=row.points)
        row.results.append((method, result.mesh, seconds, m))
        if mesh_dir is not None:
            Path(mesh_dir).mkdir(parents=True, exist_ok=True)
            write_mesh(Path(mesh_dir) / f"{row.label}_{method}.ply", result.mesh)
        if echo:
            echo(f"{row.label:16s} {method:8s} {result.mesh.num_faces:9,d} faces "
                 f"{seconds:7.2f} s" + (f"  Chamfer {100 * m['chamfer_l1_rel']:.3f}%"
                                        if m else ""))
    return row


def write_tables(rows: list[FigureRow], out: Path) -> tuple[Path, Path]:
    """``out`` with .csv (every metric) and .md (the main ones) suffixes; returns both paths."""
    csv_path, md_path = out.with_suffix(".csv"), out.with_suffix(".md")
    records = []
    for row in rows:
        for method, mesh, seconds, m in row.results:
            rec = {"input": row.label, "method": method, "points": len(row.points),
                   "faces": mesh.num_faces, "seconds": round(seconds, 4),
                   "reference": row.reference_label}
            for key in TABLE_KEYS:
                rec[key] = "" if not m or m.get(key) is None else m[key]
            records.append(rec)
    with atomic_write(csv_path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(records[0]) if records else ["input"])
        writer.writeheader()
        writer.writerows(records)
    lines = ["| input | method | faces | time s | Chamfer-L1 % | Chamfer-L2 (rel) | normal "
             "consistency | F-score | Hausdorff % | EMD % | input→surface mean % |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for rec in records:
        def pct(key, digits=3, rec=rec):
            v = rec[key]
            return "–" if v == "" else f"{100 * v:.{digits}f}"

        def num(key, fmt, rec=rec):
            v = rec[key]
            return "–" if v == "" else format(v, fmt)
        diag = None
        if rec["chamfer_l1"] != "" and rec["chamfer_l1_rel"]:
            diag = rec["chamfer_l1"] / rec["chamfer_l1_rel"]
        inp = "–"
        if rec["input_mean"] != "" and diag:
            inp = f"{100 * rec['input_mean'] / diag:.3f}"
        lines.append(f"| {rec['input']} | {METHOD_TITLES.get(rec['method'], rec['method'])} | "
                     f"{rec['faces']:,} | {rec['seconds']:.2f} | {pct('chamfer_l1_rel')} | "
                     f"{num('chamfer_l2_rel', '.2e')} | {num('normal_consistency', '.4f')} | "
                     f"{num('fscore', '.4f')} | {pct('hausdorff_rel', 2)} | {pct('emd_rel')} | "
                     f"{inp} |")
    tau = next((r["tau_rel"] for r in records if r["tau_rel"] != ""), None)
    note = f"\nF-score at τ = {100 * tau:.2g}% of the reference's bounding-box diagonal; " \
        "percentages are of that diagonal.\n" if tau else "\n"
    write_text(md_path, "\n".join(lines) + "\n" + note)
    return csv_path, md_path
