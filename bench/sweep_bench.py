"""Sparse clouds lose nothing: Poisson at several densities, one settings row against another.

    .venv/bin/python bench/sweep_bench.py [--rows NAME=KEY=VALUE,... ...]
        [--points 500 1000 5000 20000] [--shapes sphere torus rounded_box thin_figure bunny]
        [--score-samples 100000] [--seed 0] [--tolerance 0.05] [--nc-tolerance 0.002]
        [--json PATH] [--doc SECTION]

Each shape is sampled (seeded, area-uniform, with normals) at each ``--points`` count and
reconstructed in-process by core.reconstruct with the Poisson method under every settings row;
the first row is the baseline the others are compared with. A row is a name and settings:
``"r128=resolution=128"``, ``"auto=resolution=auto"``, ``"fine=resolution=256,sigma=1.5"``. A key
is a field of core.ReconstructionSettings (``resolution``, ``padding``, ...) or of a method's
settings (``sigma``, ``poisson.trim``: bare names are looked up in the common fields, then in
the method's); the value is converted by the field's declared type and kept as text when that
fails (``auto`` for an int field), so a checkout whose field accepts it gets it; one that does
not says so before anything runs. ``method=`` may be set too (default poisson). The default
rows, ``r128=resolution=128`` and ``defaults=``, compare the settings of today (a grid of 128)
with whatever this checkout's defaults are.

Shapes: core.data.shapes' analytic shapes (points projected onto the exact surface, normals the
SDF's gradient) and ``bunny``, drawn on ../shared/data/bunny_gt.ply with its face normals. Scores:
core.eval.metrics.evaluate (``--score-samples`` samples on each surface, exact point-to-surface
distances, the same seed for every row) against the exact shape: the analytic unit sphere; for
the other analytic shapes their marching-cubes mesh on a 256 grid with the vertices projected
onto the zero set; the bunny's ground-truth mesh. Chamfer-L1 as % of the reference's diagonal,
normal consistency, F-score at 1 % of the diagonal.

"worse" counts, per density, the shapes on which a row's Chamfer exceeds the baseline's by more
than ``--tolerance`` (relative), or its normal consistency is below the baseline's by more than
``--nc-tolerance``, or it failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from common import SHARED, machine, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core import settings as settings_mod
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.io import meshio

DEFAULT_ROWS = ["r128=resolution=128", "defaults="]
BUNNY = "bunny"

_CONVERTERS = {
    "bool": lambda v: {"true": True, "1": True, "yes": True, "on": True, "false": False,
                       "0": False, "no": False, "off": False}[v.lower()],
    "int": int,
    "float": float,
    "str": str,
}


def _type_names(f) -> list[str]:
    """The plain types a field declares, in order (``int | str`` -> int, str), else its
    default's type."""
    declared = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    names = [t.strip() for t in declared.replace("Optional[", "").replace("]", "").split("|")]
    names = [n for n in names if n in _CONVERTERS]
    if not names and f.default is not dataclasses.MISSING:
        names = [type(f.default).__name__]
    return names


def convert(f, text: str):
    """``text`` as the field's declared type; the text itself when no declared type takes it."""
    for name in _type_names(f):
        try:
            return _CONVERTERS[name](text)
        except (KeyError, ValueError):
            continue
    return text


def parse_row(spec: str) -> tuple[str, core.ReconstructionSettings, dict]:
    """``NAME=key=value,key=value`` -> (name, settings, the pairs as given)."""
    name, _, body = spec.partition("=")
    name = name.strip()
    if not name:
        raise SystemExit(f"row {spec!r}: give it a name, NAME=key=value,...")
    pairs = {}
    for item in body.replace(",", " ").split():
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"row {name!r}: {item!r} is not key=value")
        pairs[key.strip()] = value.strip()
    method = pairs.get("method", "poisson")
    settings = core.ReconstructionSettings(method=method)
    common = {f.name: f for f in dataclasses.fields(settings_mod._Common)}
    groups = settings_mod.GROUPS
    for key, value in pairs.items():
        if key == "method":
            continue
        group_name, dot, field_name = key.rpartition(".")
        if dot:
            if group_name not in groups:
                raise SystemExit(f"row {name!r}: no settings group {group_name!r} (groups: "
                                 f"{', '.join(groups)})")
            target, fields = settings.group(group_name), dataclasses.fields(groups[group_name])
        elif key in common:
            target, fields, field_name = settings, list(common.values()), key
        else:
            owners = [method] if method in groups else []
            owners += [g for g in groups if g != method]
            owner = next((g for g in owners
                          if key in {f.name for f in dataclasses.fields(groups[g])}), None)
            if owner is None:
                raise SystemExit(f"row {name!r}: no setting {key!r}")
            target, fields, field_name = (settings.group(owner),
                                          dataclasses.fields(groups[owner]), key)
        f = next(f for f in fields if f.name == field_name)
        setattr(target, field_name, convert(f, value))
    try:
        core.validate(settings)
    except core.SDFReconError as exc:
        raise SystemExit(f"row {name!r} cannot run on this checkout: {exc}") from None
    return name, settings, pairs


def projected_reference(name: str, resolution: int = 256) -> core.Mesh:
    """The shape's marching-cubes mesh with its vertices moved onto the exact zero set."""
    mesh = shapes.reference_mesh(name, resolution=resolution)
    f = shapes.SHAPES[name]()
    v = mesh.vertices.copy()
    for _ in range(3):
        g = shapes.gradient(f, v)
        v -= (f(v) / np.maximum((g**2).sum(axis=1), 1e-12))[:, None] * g
    return core.Mesh(v, mesh.faces)


def cases(names, gt_bunny):
    for name in names:
        if name == BUNNY:
            yield name, gt_bunny, (lambda count, seed: core.sample_surface(gt_bunny, count, seed))
        elif name == "sphere":
            yield name, metrics.Sphere(), (lambda count, seed: shapes.sample("sphere", count,
                                                                               seed))
        else:
            yield (name, projected_reference(name),
                   lambda count, seed, name=name: shapes.sample(name, count, seed))


def mean(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", nargs="+", default=DEFAULT_ROWS, metavar="NAME=KEY=VALUE,...",
                        help="settings rows; the first is the baseline (default: %(default)s)")
    parser.add_argument("--points", type=int, nargs="+", default=[500, 1000, 5000, 20000])
    parser.add_argument("--shapes", nargs="+", default=[*shapes.SHAPES, BUNNY],
                        choices=[*shapes.SHAPES, BUNNY])
    parser.add_argument("--score-samples", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0, help="seed of the points and the scores")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="relative Chamfer increase counted as worse (default 0.05)")
    parser.add_argument("--nc-tolerance", type=float, default=0.002,
                        help="normal-consistency decrease counted as worse (default 0.002)")
    parser.add_argument("--json", help="write every case's numbers here")
    parser.add_argument("--doc", metavar="SECTION",
                        help="write the tables into docs/benchmarks.md between "
                             "<!-- bench:SECTION --> markers")
    ns = parser.parse_args()
    rows = [parse_row(spec) for spec in ns.rows]
    if len({name for name, _, _ in rows}) != len(rows):
        parser.error("row names must differ")
    print(machine(), flush=True)
    for name, s, pairs in rows:
        print(f"row {name}: {pairs or '(defaults)'} -> resolution {s.resolution!r}, method "
              f"{s.method}", flush=True)
    gt_bunny = meshio.read_any_mesh(SHARED / "bunny_gt.ply") if BUNNY in ns.shapes else None

    warm_p, warm_n = shapes.sample("sphere", 300, seed=1)
    for _, settings, _ in rows:  # first-call costs (lazy imports) out of the first case's time
        try:
            core.reconstruct(warm_p, warm_n, settings)
        except core.SDFReconError:
            pass  # the row's own cases will say what is wrong
    results = []  # dicts: shape, points, row, metrics or error
    for shape, reference, sampler in cases(ns.shapes, gt_bunny):
        for count in ns.points:
            pts, nrm = sampler(count, ns.seed)
            for name, settings, _ in rows:
                entry = {"shape": shape, "points": count, "row": name}
                t0 = time.perf_counter()
                try:
                    result = core.reconstruct(pts, nrm, settings)
                except core.SDFReconError as exc:
                    entry["error"] = str(exc)
                    print(f"{shape:12s} {count:6d} {name:10s} FAILED: {exc}", flush=True)
                    results.append(entry)
                    continue
                entry["seconds"] = time.perf_counter() - t0
                m = metrics.evaluate(result.mesh, reference, samples=ns.score_samples,
                                     emd_samples=0, seed=ns.seed)
                entry.update(chamfer=100 * m["chamfer_l1_rel"], nc=m["normal_consistency"],
                             fscore=m["fscore"], faces=result.mesh.num_faces,
                             grid=result.stats.get("grid_shape"))
                print(f"{shape:12s} {count:6d} {name:10s} Chamfer {entry['chamfer']:.4f} % NC "
                      f"{entry['nc']:.4f} F {entry['fscore']:.4f} grid {entry['grid']} "
                      f"{entry['seconds']:.1f} s", flush=True)
                results.append(entry)

    def find(shape, count, row):
        return next(r for r in results
                    if r["shape"] == shape and r["points"] == count and r["row"] == row)

    def worse(new, base) -> bool:
        if "error" in new:
            return "error" not in base
        if "error" in base:
            return False
        return (new["chamfer"] > base["chamfer"] * (1 + ns.tolerance)
                or new["nc"] < base["nc"] - ns.nc_tolerance)

    base_name = rows[0][0]
    summary, totals = [], {name: 0 for name, _, _ in rows[1:]}
    for count in ns.points:
        for name, _, _ in rows:
            mine = [find(s, count, name) for s in ns.shapes]
            ok = [r for r in mine if "error" not in r]
            if name == base_name:
                verdict = "baseline"
            else:
                bad = [s for s in ns.shapes if worse(find(s, count, name), find(s, count,
                                                                                 base_name))]
                totals[name] += len(bad)
                verdict = f"{len(bad)}/{len(ns.shapes)}" + (f" ({', '.join(bad)})" if bad else "")
            summary.append([f"{count:,}", name, mean([r["chamfer"] for r in ok]),
                            mean([r["nc"] for r in ok]), mean([r["fscore"] for r in ok]),
                            mean([r["seconds"] for r in ok]),
                            f"{len(mine) - len(ok)}" if len(ok) < len(mine) else "0", verdict])
    for r in summary:
        r[2:6] = [("" if v is None else f"{v:.4f}" if i < 3 else f"{v:.2f}")
                  for i, v in enumerate(r[2:6])]
    headers = ["points", "row", "Chamfer %diag (mean)", "NC (mean)", "F@1% (mean)", "s (mean)",
               "failed", f"worse than {base_name}"]
    text = table(headers, summary)
    per_case = table(["shape", "points"] + [f"{name} Chamfer % / NC" for name, _, _ in rows],
                     [[s, f"{c:,}"] + [("failed" if "error" in (e := find(s, c, name))
                                        else f"{e['chamfer']:.4f} / {e['nc']:.4f}")
                                       for name, _, _ in rows]
                      for s in ns.shapes for c in ns.points])
    cases_total = len(ns.shapes) * len(ns.points)

    def any_change(name) -> str:
        """Every case where the row is below the baseline at all, whatever the tolerances say:
        a tolerance must not hide a pattern (the NC of 8 of 20 cases was lower, all within
        0.002)."""
        pairs = [(find(s, c, name), find(s, c, base_name)) for s in ns.shapes for c in ns.points]
        pairs = [(a, b) for a, b in pairs if "error" not in a and "error" not in b]
        nc = [b["nc"] - a["nc"] for a, b in pairs if a["nc"] < b["nc"]]
        ch = [a["chamfer"] / b["chamfer"] - 1 for a, b in pairs if a["chamfer"] > b["chamfer"]]
        return (f"`{name}` has a lower NC than `{base_name}` in {len(nc)} of {len(pairs)} "
                f"cases" + (f" (by at most {max(nc):.4f})" if nc else "")
                + f" and a higher Chamfer in {len(ch)}"
                + (f" (by at most {100 * max(ch):.1f} %)" if ch else ""))

    rows_note = "; ".join(
        f"`{name}` = `{', '.join(f'{k}={v}' for k, v in pairs.items()) or '(defaults)'}`"
        for name, _, pairs in rows)
    caption = (
        f"Poisson through core.reconstruct on {', '.join(ns.shapes)} at "
        f"{', '.join(f'{c:,}' for c in ns.points)} points (seed {ns.seed}); rows {rows_note}. "
        f"Means over the {len(ns.shapes)} shapes; core.eval.metrics.evaluate with "
        f"{ns.score_samples:,} samples per surface against the exact shape (analytic sphere, "
        "zero-set-projected 256 meshes of the other analytic shapes, the bunny's ground-truth "
        f"mesh). Worse: Chamfer above the baseline's by more than {100 * ns.tolerance:g} %, NC "
        f"below it by more than {ns.nc_tolerance:g}, or failed. "
        + "; ".join(f"`{name}` worse in {n} of {cases_total} cases" for name, n in totals.items())
        + ". Without tolerances: " + "; ".join(any_change(name) for name in totals) + ".")
    print()
    print(per_case)
    print()
    print(text)
    print()
    print(caption)
    if ns.json:
        Path(ns.json).write_text(json.dumps({"rows": {n: p for n, _, p in rows},
                                             "cases": results, "machine": machine()},
                                            indent=1, default=float))
    if ns.doc:
        update_doc(ns.doc, text + "\n\n" + caption + "\n\n" + per_case,
                   data={"rows": {n: p for n, _, p in rows}, "cases": results})
        print(f"\nwrote section {ns.doc!r} of docs/benchmarks.md")


if __name__ == "__main__":
    sys.exit(main())
