"""Normals estimated from the points alone, then Poisson: how close to the true normals' result.

    .venv/bin/python bench/normals_bench.py [--no-doc]

For bunny-1000 and bunny-500 (their normals dropped): Chamfer-L1 of Poisson (grid 128) with the
estimated normals against the same with the files' true normals, for several numbers of Poisson
refinement rounds, and where the gap comes from: points oriented the wrong way, the mean angle
to the true normal, and two oracles (the estimated lines oriented by the truth; the true lines
oriented like the estimate), which split the gap into direction error and orientation error.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import SHARED, table, update_doc

from blender_sdf_recon import core
from blender_sdf_recon.core import metrics as M
from blender_sdf_recon.core import normals as N


def chamfer(points, normals, gt) -> float:
    s = core.ReconstructionSettings(method="poisson", resolution=128)
    mesh = core.reconstruct(points, normals, s).mesh
    return M.evaluate(mesh, gt, samples=30_000, emd_samples=0)["chamfer_l1_rel"]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()
    gt = core.read_mesh(SHARED / "bunny_gt.ply")
    rows = []
    for name in ("bunny-1000", "bunny-500"):
        cloud = core.read_points(SHARED / f"{name}.pts")
        p, truth = cloud.points, cloud.normals
        base = chamfer(p, truth, gt)
        for refine in (0, 4, 12):
            t0 = time.perf_counter()
            est, report = N.estimate_oriented(p, 8, refine=refine)
            sec = time.perf_counter() - t0
            d = np.einsum("ij,ij->i", est, truth)
            angle = np.degrees(np.arccos(np.clip(np.abs(d), 0.0, 1.0))).mean()
            ratio = chamfer(p, est, gt) / base
            lines_right = chamfer(p, est * np.sign(d)[:, None], gt) / base
            sides_only = chamfer(p, truth * np.sign(d)[:, None], gt) / base
            rows.append([name, f"up to {refine}" if refine else "none",
                         report["refine_iterations"], sec, int((d < 0).sum()), angle, ratio,
                         lines_right, sides_only])
            print(rows[-1], flush=True)
        # the refinement's own floor: started from the true normals themselves
        t0 = time.perf_counter()
        floor, rounds = N.refine_with_poisson(p, truth)
        sec = time.perf_counter() - t0
        d = np.einsum("ij,ij->i", floor, truth)
        angle = np.degrees(np.arccos(np.clip(np.abs(d), 0.0, 1.0))).mean()
        rows.append([name, "up to 12, from the true normals", rounds, sec, int((d < 0).sum()),
                     angle, chamfer(p, floor, gt) / base, "", ""])
        print(rows[-1], flush=True)
    md = ("### Estimated normals → Poisson (grid 128), against the files' true normals\n\n"
          "'Chamfer ratio' is Chamfer-L1 with the estimated normals over Chamfer-L1 with the "
          "true ones (1.00 = as good). The two oracle columns isolate the causes: *estimated "
          "lines, true sides* keeps the estimated directions but orients every one correctly "
          "(what is left is direction error); *true lines, estimated sides* keeps the true "
          "directions with the estimate's orientation (what is left is orientation error). "
          "The row *from the true normals* runs the refinement on the files' own normals: "
          "what it loses even from a perfect start (its smoothing), a floor for any estimate "
          "it finishes.\n\n"
          + table(["cloud", "refinement", "rounds run", "estimate s", "wrong side",
                   "mean angle °", "Chamfer ratio", "estimated lines, true sides",
                   "true lines, estimated sides"], rows))
    print(md)
    if not args.no_doc:
        update_doc("normals", md)


if __name__ == "__main__":
    main()
