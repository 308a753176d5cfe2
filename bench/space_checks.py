"""Two measurements behind choices of the ONet and SAP spaces, on the compare-spaces models
(bench/compare_bench.py trains them into out/bench/compare/sofa/models/):

    .venv/bin/python bench/space_checks.py

1. ONet's mesh threshold: volume IoU of the 8 validation sofas (3,000 points, noise 0.005, one
   encoder pass each) against their 100,000 labelled box points, at probability 0.2 (ONet's
   own), 0.3 and 0.5 (``ONetSettings.threshold``).
2. The SAP space's meshing smoothing (``SapNetSettings.field_sigma``): Chamfer-L2 of the
   reconstruction meshed at 128^3 with 2 (the training width), 1, 0.5 and 0 voxels of
   smoothing, on the 8 validation and 8 training sofas, at both noise levels.
Both choices are made on the collection's validation split (``bench_collection``), which neither
the training nor the compare-spaces table (reported on the 16 test sofas) ever sees. Prints
the tables; nothing is cached.
"""

from __future__ import annotations

import numpy as np
from common import ROOT, SOFAS, bench_collection, table

from blender_sdf_recon.core import spaces
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.eval import compare, metrics
from blender_sdf_recon.core.meshing.extract import extract_surface
from blender_sdf_recon.core.methods.sap import indicator_field
from blender_sdf_recon.core.spaces.onet import model as onet

MODELS = ROOT / "out" / "bench" / "compare" / "sofa" / "models"


def onet_thresholds(coll) -> str:
    model, space = spaces.load(MODELS / "onet-fast-0.005.safetensors")
    labelled = onet.occupancy_samples(coll, coll.val, space.settings.box_points)
    ious = {t: [] for t in (0.2, 0.3, 0.5)}
    for i, name in enumerate(coll.val):
        pts, _ = collection.input_cloud(coll.mesh(name), 3000, 0.005,
                                        compare.cloud_seed(i, 0.005))
        code, _ = model.fit(space, pts, None, iterations=0, seed=0)
        p, inside = labelled[name]
        occ = space.occupancy(code, p.astype(np.float32))
        for t in ious:
            pred = occ >= t
            ious[t].append(float((pred & inside).sum() / max(1, (pred | inside).sum())))
    return table(["threshold", "mean IoU", "min", "max"],
                 [[t, np.mean(v), np.min(v), np.max(v)] for t, v in ious.items()])


def sap_smoothing(coll) -> str:
    model = spaces.get("sap")
    grid = spaces.unit_grid(128)
    rows = []
    for noise in (0.005, 0.025):
        space = model.load(MODELS / f"sap-fast-{noise:g}.safetensors")
        for split, names in (("validation", coll.val[:8]), ("training", coll.train[:8])):
            codes = []
            for i, name in enumerate(names):
                pts, _ = collection.input_cloud(coll.mesh(name), 3000, noise,
                                                compare.cloud_seed(i, noise))
                codes.append(model.fit(space, pts, None)[0])
            for sigma in (2.0, 1.0, 0.5, 0.0):
                cds = []
                for name, code in zip(names, codes, strict=True):
                    c = code.astype(np.float64)
                    f, _ = indicator_field(c[:, :3], c[:, 3:] / len(c), grid,
                                           sigma * grid.spacing)
                    mesh = extract_surface(f, grid, adaptive=True)[0].drop_small_pieces(0.005)[0]
                    cds.append(metrics.evaluate(mesh, coll.mesh(name), samples=30000,
                                                emd_samples=0)["chamfer_l2"])
                rows.append([noise, split, sigma, 1e3 * np.mean(cds), 1e3 * np.median(cds)])
                print(*rows[-1], flush=True)
    return table(["noise", "sofas", "smoothing (voxels of 128)", "Chamfer-L2 x1e-3 mean",
                  "median"], rows)


def main() -> None:
    coll = bench_collection(SOFAS)
    print(onet_thresholds(coll), flush=True)
    print(sap_smoothing(coll))


if __name__ == "__main__":
    main()
