"""The full Reference recipe of the neural decoder on the source documents' clouds.

    .venv/bin/python bench/neural_reference.py [--clouds bunny-500 bunny-1000 sphere]
                                               [--resolution 128] [--epochs 100] [--no-doc]

Wall time of each phase (sampling, training, grid evaluation, meshing) and the quality against
the ground truth (../shared/data/bunny_gt.ply, or the exact unit sphere): Chamfer-L1, normal
consistency, F-score at 1% and 0.5% of the diagonal. The grid is evaluated both ways: adaptive
(the default extraction) and dense (every lattice point, as the source code does). This is the
baseline the fast preset has to beat.
"""

from __future__ import annotations

import argparse
import json
import time

from common import SHARED, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core import settings as S
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.meshing import extract
from blender_sdf_recon.core.meshing import grid as gridmod

CLOUDS = ["bunny-500", "bunny-1000", "sphere"]


def reference_surface(cloud_name: str):
    if cloud_name.startswith("bunny"):
        return core.read_mesh(SHARED / "bunny_gt.ply")
    return metrics.Sphere((0.0, 0.0, 0.0), 1.0)


def score(mesh, ref, samples=100_000) -> dict:
    m1 = metrics.evaluate(mesh, ref, samples=samples, tau_rel=0.01, emd_samples=0)
    m05 = metrics.evaluate(mesh, ref, samples=samples, tau_rel=0.005, emd_samples=0)
    return {"chamfer_l1_rel": m1["chamfer_l1_rel"], "normal_consistency":
            m1["normal_consistency"], "f1": m1["fscore"], "f05": m05["fscore"],
            "hausdorff_rel": m1["hausdorff_rel"]}


def run_neural(cloud_name: str, neural: S.NeuralSettings, resolution: int, seed: int = 0,
               dense_too: bool = False) -> dict:
    """One neural reconstruction, phase by phase; optionally also a dense grid evaluation."""
    cloud = core.read_points(SHARED / f"{cloud_name}.pts")
    s = S.ReconstructionSettings(method="neural", resolution=resolution, seed=seed)
    s.neural = neural
    t0 = time.perf_counter()
    r = core.reconstruct(cloud.points, cloud.normals, s)
    wall = time.perf_counter() - t0
    row = {"cloud": cloud_name, "preset": neural.preset, "sampling": r.timings.get("sampling", 0),
           "training": r.timings.get("training", 0), "grid": r.timings["extract"],
           "meshing": r.timings["marching_cubes"], "total": wall,
           "epochs": r.stats["training"]["epochs"], "steps": r.stats["training"]["steps"],
           "evaluations": r.stats["evaluations"], "faces": r.mesh.num_faces,
           "precision": r.stats["training"]["precision"]}
    row.update(score(r.mesh, reference_surface(cloud_name)))
    if dense_too:
        grid = gridmod.make_grid(cloud.points, resolution, s.padding)
        t1 = time.perf_counter()
        mesh, xs = extract.extract_dense(r.decoder.field(), grid)
        row["grid_dense"] = time.perf_counter() - t1 - xs.seconds_mc
        row["meshing_dense"] = xs.seconds_mc
        dense_scores = score(mesh, reference_surface(cloud_name))
        row["chamfer_l1_rel_dense"] = dense_scores["chamfer_l1_rel"]
        row["f05_dense"] = dense_scores["f05"]
    return row


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--clouds", nargs="+", default=CLOUDS)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    rows = []
    for name in args.clouds:
        neural = S.neural_preset("reference", epochs=args.epochs)
        row = run_neural(name, neural, args.resolution, dense_too=True)
        print(json.dumps(row), flush=True)
        rows.append(row)
    md = table(["cloud", "sampling s", "training s", "grid s (adaptive)", "grid s (dense)",
                "meshing s", "total s", "Chamfer-L1 %", "normal cons.", "F@1%", "F@0.5%"],
               [[r["cloud"], r["sampling"], r["training"], r["grid"], r["grid_dense"],
                 r["meshing"], r["total"], 100 * r["chamfer_l1_rel"], r["normal_consistency"],
                 r["f1"], r["f05"]] for r in rows])
    print(md)
    if not args.no_doc:
        update_doc("neural_reference", f"### Neural decoder, Reference recipe ({args.epochs} "
                   f"epochs, grid {args.resolution})\n\nTotal = sampling + training + adaptive "
                   "grid evaluation + meshing (the default path); the dense column evaluates "
                   "every lattice point of the same grid with the same decoder, as the source "
                   "code does.\n\n" + md, data=rows)


if __name__ == "__main__":
    main()
