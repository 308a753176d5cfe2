"""Reconstruction after repairing flipped normals, against the same cloud's clean normals.

    .venv/bin/python bench/repair_bench.py [--no-doc]

10% of the normals of each cloud are flipped (seeded), Repair Normals turns them back, and
Poisson and Neural (fast preset) reconstruct from the clean and from the repaired normals at the
defaults, so at the automatic resolution (the table gives each cloud's). 'left wrong' counts the
normals repair did not turn back. Clouds: the shared bunnies, and 1,000 points of the project's
exact shapes (the stick figure's limbs are thinner than the point spacing, where votes leave
some flips). Writes the table into docs/benchmarks.md and bench/results/repair.json.
"""

from __future__ import annotations

import argparse

import numpy as np
from common import SHARED, table, update_doc


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--no-doc", action="store_true")
    args = parser.parse_args()

    from blender_sdf_recon import core
    from blender_sdf_recon.core.cloud import normals as N
    from blender_sdf_recon.core.data import shapes
    from blender_sdf_recon.core.eval import metrics

    gt = core.read_mesh(SHARED / "bunny_gt.ply")
    cases = []
    for name in ("bunny-500", "bunny-1000"):
        cloud = core.read_points(SHARED / f"{name}.pts")
        cases.append((name, cloud.points, cloud.normals, gt))
    for name in ("thin_figure", "torus", "rounded_box"):
        p, n = shapes.sample(name, 1000, seed=5)
        cases.append((f"{name} (1,000)", p, n, shapes.reference_mesh(name, resolution=160)))
    rows = []
    for name, p, n, ref in cases:
        flip = np.random.default_rng(1).random(len(p)) < 0.1
        flipped = n.copy()
        flipped[flip] *= -1
        repaired, _ = N.prepare_normals(p, flipped, "repair", 8)
        wrong = int((np.einsum("ij,ij->i", repaired, n) < 0).sum())
        row, grids = [name, int(flip.sum()), wrong], {}
        for method in ("poisson", "neural"):
            for normals, mode in ((n, "given"), (flipped, "repair")):
                result = core.reconstruct(p, normals, core.ReconstructionSettings(
                    method=method, normals=mode))
                grids.setdefault(method, set()).add(result.stats.get("resolution_auto"))
                m = metrics.evaluate(result.mesh, ref, samples=100_000, emd_samples=0)
                row.append(100 * m["chamfer_l1_rel"])
        row.insert(3, " / ".join(",".join(str(g) for g in sorted(grids[method]))
                                 for method in ("poisson", "neural")))
        rows.append(row)
        print(rows[-1], flush=True)
    md = table(["cloud", "flipped", "left wrong", "grid Poisson / Neural", "Poisson clean %",
                "Poisson repaired %", "Neural clean %", "Neural repaired %"], rows)
    note = ("Chamfer-L1 in % of the reference's diagonal (100,000 samples a surface); grid: "
            "the automatic resolution each method chose. Neural signs its free-space samples "
            "with a coarse Poisson indicator (`neural.SpaceSampler`).")
    print(md)
    if not args.no_doc:
        update_doc("repair", f"### Reconstruction after Repair Normals (10% flipped)\n\n{note}"
                             f"\n\n{md}")


if __name__ == "__main__":
    main()
