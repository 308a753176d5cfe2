"""Shape As Points (``--method sap``, positions only) against Poisson with estimated normals.

    .venv/bin/python bench/sap_bench.py [--points 4000] [--resolution 128] [--shapes a,b]
                                        [--sap '{"sigma": 4.0}'] [--tag NAME] [--fresh] [--doc]

The clouds come from the project's own shapes: the analytic ones of ``core/data/shapes.py``
(sphere, torus, rounded box, thin figure; points on the exact surface) and generated ones of
``core/data/families.py`` (sofas, chairs, a table, an airplane; points drawn by area on the family's
mesh, which is the ground truth). Every cloud keeps its positions only, with Gaussian noise of
0.5 % of its bounding-box diagonal (seeded). Both methods get the same cloud and grid:
``poisson`` with ``--estimate-normals`` (the project's whole estimate: PCA, orientation, Poisson
and, up to 2,000 points, Hermite refinement), ``sap`` from PCA normals it starts itself.

Scores against the ground truth (50,000 samples each way): Chamfer-L1 over the reference's
diagonal, F-score at 1 % of the diagonal, normal consistency; seconds of the whole
reconstruction (normals included). Results are cached under out/bench/sap/, keyed by shape,
method, point count, resolution and settings; ``--fresh`` recomputes. ``--doc`` writes the table
into docs/benchmarks.md (section ``sap``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import asdict

import numpy as np
from common import CODE_AT_START, ROOT, machine, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core.data import families, shapes
from blender_sdf_recon.core.eval import metrics as M
from blender_sdf_recon.core.meshing.mesh import sample_surface

CACHE = ROOT / "out" / "bench" / "sap"
ANALYTIC = ("sphere", "torus", "rounded_box", "thin_figure")
GENERATED = (("sofa", 0), ("sofa", 1), ("chair", 0), ("chair", 1), ("table", 0),
             ("airplane", 0))
NOISE = 0.005  #: of the bounding-box diagonal


def shape_names() -> list[str]:
    return list(ANALYTIC) + [f"{family}-{seed}" for family, seed in GENERATED]


def ground_truth(name: str):
    """The reference mesh of a bench shape."""
    if name in ANALYTIC:
        return shapes.reference_mesh(name, resolution=256)
    family, seed = name.rsplit("-", 1)
    return families.make(family, int(seed))[0]


def cloud(name: str, count: int, seed: int = 0):
    """(noisy positions, reference mesh)."""
    gt = ground_truth(name)
    if name in ANALYTIC:
        p, _ = shapes.sample(name, count, seed=seed)
    else:
        p, _ = sample_surface(gt, count, seed)
    lo, hi = gt.bounds()
    diag = float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(1000 + seed)
    return p + rng.normal(scale=NOISE * diag, size=p.shape), gt


def settings_for(method: str, resolution: int, sap_overrides: dict):
    s = core.ReconstructionSettings(method=method, resolution=resolution)
    if method == "poisson":
        s.normals = "estimate"
    else:
        for key, value in sap_overrides.items():
            setattr(s.sap, key, value)
    return s


def run_one(name: str, method: str, points: np.ndarray, gt, resolution: int, sap: dict,
            fresh: bool) -> dict:
    s = settings_for(method, resolution, sap)
    # the key holds every setting of the method in effect, so a changed default is a new run,
    # and the code's hash (the package and this script), so is a change to the code
    config = {"code": CODE_AT_START, "shape": name, "method": method, "points": len(points),
              "resolution": resolution,
              "noise": NOISE, "normals": s.normals,
              "settings": {k: v for k, v in asdict(s.group(method)).items()
                           if k not in ("threads", "device")}}
    key = hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    path = CACHE / f"{name}-{method}-{key}.json"
    if path.exists() and not fresh:
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    result = core.reconstruct(points, None, s)
    seconds = time.perf_counter() - t0
    m = M.evaluate(result.mesh, gt, samples=50_000, emd_samples=0)
    row = {**config, "seconds": seconds, "chamfer_l1_rel": m["chamfer_l1_rel"],
           "fscore": m["fscore"], "normal_consistency": m["normal_consistency"],
           "faces": result.mesh.num_faces, "stats": {k: result.stats.get(k) for k in
                                                     ("sap", "normals")},
           "timings": result.timings}
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=1, default=float))
    return row


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=4000)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--shapes", default=",".join(shape_names()))
    parser.add_argument("--sap", default="{}", help="SapSettings overrides, as JSON")
    parser.add_argument("--methods", default="poisson,sap")
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--doc", action="store_true")
    args = parser.parse_args()
    sap = json.loads(args.sap)
    methods = args.methods.split(",")
    rows, wins, compared = [], 0, 0
    for name in args.shapes.split(","):
        points, gt = cloud(name, args.points)
        got = {}
        for method in methods:
            got[method] = run_one(name, method, points, gt, args.resolution, sap, args.fresh)
            r = got[method]
            print(f"{name:12s} {method:8s} CD {r['chamfer_l1_rel'] * 100:.3f}% "
                  f"F {r['fscore']:.3f} NC {r['normal_consistency']:.3f} "
                  f"{r['seconds']:.1f} s", flush=True)
        if {"poisson", "sap"} <= set(got):
            p, q = got["poisson"], got["sap"]
            better = q["chamfer_l1_rel"] < p["chamfer_l1_rel"]
            wins += better
            compared += 1
            rows.append([name, 100 * p["chamfer_l1_rel"], 100 * q["chamfer_l1_rel"],
                         p["fscore"], q["fscore"], p["normal_consistency"],
                         q["normal_consistency"], p["seconds"], q["seconds"],
                         "yes" if better else "no"])
    if not rows:
        return
    headers = ["shape", "Poisson+est. CD %", "SAP CD %", "Poisson+est. F", "SAP F",
               "Poisson+est. NC", "SAP NC", "Poisson+est. s", "SAP s", "SAP lower CD"]
    text = (f"{args.points:,} points per shape, positions only, noise {NOISE * 100:.1f} % of "
            f"the diagonal; grid {args.resolution}; SAP settings "
            f"{json.dumps(sap) if sap else 'default'}. CD: Chamfer-L1 over the reference's "
            "diagonal; F: F-score at 1 %; NC: normal consistency.\n\n"
            + table(headers, rows)
            + f"\n\nSAP has the lower Chamfer distance on {wins} of {compared} shapes.")
    print()
    print(text)
    tag = hashlib.sha1(json.dumps([args.points, args.resolution, sap, args.shapes]).encode()
                       ).hexdigest()[:8]
    CACHE.mkdir(parents=True, exist_ok=True)
    (CACHE / f"table-{tag}.md").write_text(f"_{machine()}_\n\n{text}\n")
    if args.doc:
        update_doc("sap", text)


if __name__ == "__main__":
    main()
