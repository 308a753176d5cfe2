"""Normals estimated from the points alone, then Poisson: how close to the true normals' result.

    .venv/bin/python bench/normals_bench.py [--no-doc]
    (bench/setup_open3d.sh first adds Open3D's own estimate-and-orient rows)

For bunny-1000 and bunny-500 (their normals dropped): Chamfer-L1 of Poisson (grid 128) with the
estimated normals against the same with the files' true normals, after each stage of the
estimation, and where the gap comes from: points oriented the wrong way, the mean angle to the
true normal, and two oracles (the estimated lines oriented by the truth; the true lines
oriented like the estimate), which split the gap into direction error and orientation error.
Floors: each refinement started from the true normals. What the target asks of the normals:
the ground truth's own normals averaged over one and two point spacings. Denser clouds:
random subsets of the ground truth's vertices with its vertex normals (how the files were
made), refined on a fixed grid of 128 and on the density-following grid.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import SHARED, open3d_available, open3d_poisson, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import normals as N
from blender_sdf_recon.core.eval import metrics as M
from blender_sdf_recon.core.fields.tangent import mean_spacing


def chamfer_of(mesh, gt) -> float:
    return M.evaluate(mesh, gt, samples=30_000, emd_samples=0)["chamfer_l1_rel"]


def chamfer(points, normals, gt) -> float:
    s = core.ReconstructionSettings(method="poisson", resolution=128)
    return chamfer_of(core.reconstruct(points, normals, s).mesh, gt)


def angles(est, truth):
    d = np.einsum("ij,ij->i", est, truth)
    return int((d < 0).sum()), float(np.degrees(np.arccos(np.clip(np.abs(d), 0, 1))).mean())


def smoothed_truth(gt, points, radius):
    """The ground truth's area-weighted face normals averaged within ``radius`` of each point."""
    from scipy.spatial import cKDTree

    tri = gt.triangles()
    area_normals = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    near = cKDTree(tri.mean(axis=1)).query_ball_point(points, radius)
    out = np.array([area_normals[i].sum(axis=0) for i in near])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    gt = core.read_mesh(SHARED / "bunny_gt.ply")
    rows, context = [], []
    for name in ("bunny-1000", "bunny-500"):
        cloud = core.read_points(SHARED / f"{name}.pts")
        p, truth = cloud.points, cloud.normals
        base = chamfer(p, truth, gt)
        stages = (("PCA + orientation", dict(refine=0)),
                  ("+ Poisson refinement", dict(hermite_refine=False)),
                  ("+ Hermite refinement (default)", {}))
        for label, kw in stages:
            t0 = time.perf_counter()
            est, report = N.estimate_oriented(p, 8, **kw)
            sec = time.perf_counter() - t0
            sides = np.sign(np.einsum("ij,ij->i", est, truth))[:, None]
            rows.append([name, label, sec, *angles(est, truth), chamfer(p, est, gt) / base,
                         chamfer(p, est * sides, gt) / base,
                         chamfer(p, truth * sides, gt) / base])
            print(rows[-1], flush=True)
        floors = (("Poisson refinement from the true normals",
                   lambda p, n: N.refine_with_poisson(p, n)[0]),
                  ("Hermite refinement from the true normals", N.refine_with_hermite))
        for label, run in floors:
            t0 = time.perf_counter()
            est = run(p, truth)
            rows.append([name, label, time.perf_counter() - t0, *angles(est, truth),
                         chamfer(p, est, gt) / base, "", ""])
            print(rows[-1], flush=True)
        for spacings in (1, 2):
            est = smoothed_truth(gt, p, spacings * mean_spacing(p))
            rows.append([name, f"oracle: true surface averaged over {spacings} spacing"
                         f"{'s' if spacings > 1 else ''}", "", *angles(est, truth),
                         chamfer(p, est, gt) / base, "", ""])
            print(rows[-1], flush=True)
        if open3d_available():
            own = chamfer_of(open3d_poisson(p, truth)["mesh"], gt)
            run = open3d_poisson(p)  # Open3D estimates and orients (k = 8)
            rows.append([name, f"Open3D {run['version']} estimate + orient (k = 8), its "
                         "screened Poisson vs its own with true normals",
                         run["estimate_seconds"], *angles(run["normals"], truth),
                         chamfer_of(run["mesh"], gt) / own, "", ""])
            rows.append([name, "Open3D's estimated normals, our Poisson", "",
                         *angles(run["normals"], truth), chamfer(p, run["normals"], gt) / base,
                         "", ""])
            context.append(f"{name}: Open3D screened Poisson (depth 8) with the true normals "
                           f"{100 * own:.3f} %, ours {100 * base:.3f} %")
            print(rows[-2:], flush=True)
    dense = []
    vertex_normals = gt.vertex_normals()
    rng = np.random.default_rng(0)
    for count in (2000, 4000, 8000):
        pick = rng.choice(len(gt.vertices), count, replace=False)
        p, truth = gt.vertices[pick], vertex_normals[pick]
        base = chamfer(p, truth, gt)
        start, _ = N.estimate_oriented(p, 8, refine=0)
        for res in (128, N.refine_resolution(count)):
            t0 = time.perf_counter()
            est, rounds = N.refine_with_poisson(p, start, resolution=res)
            dense.append([count, f"Poisson refinement, grid {res}", rounds,
                          time.perf_counter() - t0, *angles(est, truth),
                          chamfer(p, est, gt) / base])
            print(dense[-1], flush=True)
        t0 = time.perf_counter()
        est, report = N.estimate_oriented(p, 8)
        dense.append([count, "whole default estimate" + (" (with Hermite)" if report["hermite"]
                                                          else ""),
                      report["refine_iterations"], time.perf_counter() - t0,
                      *angles(est, truth), chamfer(p, est, gt) / base])
        print(dense[-1], flush=True)
    md = ("### Estimated normals → Poisson (grid 128), against the files' true normals\n\n"
          "'Chamfer ratio' is Chamfer-L1 with the estimated normals over Chamfer-L1 with the "
          "true ones (1.00 = as good; the issue's target is 1.10). The two oracle columns "
          "isolate the causes: *estimated lines, true sides* keeps the estimated directions "
          "but orients every one correctly (what is left is direction error); *true lines, "
          "estimated sides* keeps the true directions with the estimate's orientation (what "
          "is left is orientation error). The *from the true normals* rows run a refinement "
          "on the files' own normals: where it settles even from a perfect start. The "
          "*averaged* oracles show how exact the normals must be: the true surface's normal "
          "averaged over one point spacing meets the target, over two it does not. The "
          "files' normals are the ground-truth mesh's vertex normals (the points are its "
          "vertices): detail at the scan's resolution, four to five times finer than the "
          "points' spacing (median edge 0.54 % of the diagonal, spacing 2.1-2.9 %).\n\n"
          + table(["cloud", "normals", "estimate s", "wrong side", "mean angle °",
                   "Chamfer ratio", "estimated lines, true sides",
                   "true lines, estimated sides"], rows)
          + ("\n\n" + "; ".join(context) + "." if context else
             "\n\nOpen3D's rows need `bench/setup_open3d.sh` (not built for this run).")
          + "\n\n#### Denser clouds: the Poisson refinement's grid\n\n"
          "Random subsets of the ground truth's vertices with its vertex normals; the "
          "refinement (from PCA + orientation) on a fixed grid of 128 and on the grid "
          "`refine_resolution` picks (128 at 1,000 points, scaled with the spacing, at most "
          "256), then the whole default estimate (its seconds include PCA and orientation; "
          "the Hermite refinement runs up to 2,000 points).\n\n"
          + table(["points", "normals", "rounds", "seconds", "wrong side",
                   "mean angle °", "Chamfer ratio"], dense))
    print(md)
    if not args.no_doc:
        update_doc("normals", md)


if __name__ == "__main__":
    main()
