"""Completing scans in any pose: the Prior's pose fit (--frame pose) against the same clouds
given aligned (--frame space), on shapes no choice saw.

    .venv/bin/python bench/pose_bench.py [--doc pose]      # ~35 min on 2 cores; resumable

Protocol (issue 35's targets): for each family (sofa, chair) a collection of 48 shapes (seed
5): 32 to train a DeepSDF space with the fast preset, 8 for validation, 8 for the test. Each
shape gives two clouds, seeded by its index: **partial** (2,000 surface points with normals,
the 40 % on one side of a random plane removed) and **sparse** (200 points). Each cloud is
reconstructed twice at resolution 96: aligned (in the space's own frame, ``frame = space``,
today's behaviour for aligned input) and posed (turned by a random yaw about +Z, scaled by
0.4-3x, moved by a few units, ``frame = pose``). Both are scored against the exact shape in
their own frame: Chamfer-L1 as a percentage of the shape's bounding-box diagonal (20,000
samples), so the two are comparable.

- **Validation**: the pose prior weight (``prior.pose_prior``: how much the code's mean square
  counts in the pose fit's objective, beside the residual) is chosen on the validation shapes' posed
  partial clouds, both families: the weight with the lowest mean Chamfer-L1. The bench says
  whether the package's default is the one chosen; the test rows use the chosen weight.
- **Test**: mean and worst (per shape: posed / aligned) of the Chamfer-L1 ratio, the yaw and
  scale errors of the pose, and the seconds per cloud of both.

Results are cached in out/bench/pose/results.json (rerun the same command to resume; results
of other code are not reused, and the spaces are then trained again).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, load_resumable, machine, save_resumable, table, update_doc, write_record  # noqa: E402

from blender_sdf_recon import core  # noqa: E402
from blender_sdf_recon.core import spaces  # noqa: E402
from blender_sdf_recon.core.data import collection  # noqa: E402
from blender_sdf_recon.core.eval import metrics  # noqa: E402
from blender_sdf_recon.core.meshing.mesh import Mesh, sample_surface  # noqa: E402
from blender_sdf_recon.core.methods.prior import PriorSettings  # noqa: E402
from blender_sdf_recon.core.spaces import pose as P  # noqa: E402
from blender_sdf_recon.core.spaces.deepsdf import model as autodecoder  # noqa: E402

FAMILIES = ("sofa", "chair")
INPUTS = ("partial", "sparse")
WEIGHTS = (0.0, 0.1, 0.3, 1.0)
RESOLUTION = 96
CUT = 0.4


def clouds(mesh: Mesh, index: int) -> dict:
    """The partial and sparse clouds of shape ``index`` (in the space's frame)."""
    p, n = sample_surface(mesh, 2000, seed=1000 + index)
    rng = np.random.default_rng(2000 + index)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    s = p @ d
    keep = s < np.quantile(s, 1.0 - CUT)
    sp, sn = sample_surface(mesh, 200, seed=3000 + index)
    return {"partial": (p[keep], n[keep]), "sparse": (sp, sn)}


def random_pose(index: int) -> tuple[float, float, np.ndarray]:
    """(yaw, scale, shift) of shape ``index``'s posed clouds."""
    rng = np.random.default_rng(4000 + index)
    return (float(rng.uniform(0.0, 2.0 * math.pi)),
            float(math.exp(rng.uniform(math.log(0.4), math.log(3.0)))),
            rng.normal(size=3) * 5.0)


def posed(x: np.ndarray, yaw: float, scale: float, shift: np.ndarray) -> np.ndarray:
    return (x @ P.yaw_rotation(yaw).T) * scale + shift


def run(points, normals, space_path: Path, frame: str, weight: float | None = None):
    settings = core.ReconstructionSettings(method="prior", resolution=RESOLUTION)
    settings.prior.space, settings.prior.frame = str(space_path), frame
    if weight is not None:
        settings.prior.pose_prior = weight
    t0 = time.perf_counter()
    result = core.reconstruct(points, normals, settings)
    return result, time.perf_counter() - t0


def chamfer(mesh: Mesh, truth: Mesh) -> float:
    m = metrics.evaluate(mesh, truth, samples=20_000, emd_samples=0, seed=0)
    return 100.0 * m["chamfer_l1_rel"]


def one(coll, space_path, name, index, kind, frame, weight=None) -> dict:
    gt = coll.mesh(name)
    p, n = clouds(gt, index)[kind]
    yaw, scale, shift = random_pose(index)
    if frame == "pose":
        p, n = posed(p, yaw, scale, shift), n @ P.yaw_rotation(yaw).T
        gt = Mesh(posed(gt.vertices, yaw, scale, shift), gt.faces)
    try:
        result, seconds = run(p, n, space_path, frame, weight)
    except core.SDFReconError as exc:
        return {"error": str(exc)}
    row = {"chamfer_l1_pct": chamfer(result.mesh, gt), "seconds": seconds,
           "fit_seconds": result.timings.get("fit")}
    if frame == "pose":
        got = result.stats["prior"]["pose"]
        want_yaw = (-math.degrees(yaw)) % 360.0  # the space's frame from the input's
        err = (got["yaw_degrees"] - want_yaw + 180.0) % 360.0 - 180.0
        row.update(yaw_error_degrees=abs(err), scale_error=got["scale"] * scale - 1.0)
    return row


def train(fam: str, out: Path, results: dict, save) -> tuple:
    coll_dir = out / fam
    if (coll_dir / "collection.json").is_file():
        coll = collection.load(coll_dir)
    else:
        coll = collection.generate(fam, 48, 5, coll_dir, test_fraction=1 / 6,
                                   val_fraction=1 / 6)
    space_path = out / f"{fam}.safetensors"
    settings = spaces.get("deepsdf").preset("fast")
    key = f"train/{fam}"
    if key not in results or not space_path.exists():
        by_name = collection.samples(coll, list(coll.train))
        t0 = time.perf_counter()
        space = autodecoder.train_space([by_name[n] for n in coll.train], list(coll.train),
                                        settings)
        space.save(space_path)
        results[key] = {"shapes": len(coll.train), "seconds": time.perf_counter() - t0}
        save()
    return coll, space_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "pose"))
    ap.add_argument("--doc", default=None, help="docs/benchmarks.md section to write")
    ns = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, (os.cpu_count() or 2) - 1))
    print(machine(), flush=True)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    results = load_resumable(path)

    def save():
        save_resumable(path, results)

    trained = {fam: train(fam, out, results, save) for fam in FAMILIES}

    def cached(key, make):
        if key not in results:
            results[key] = make()
            save()
            print(key, results[key], flush=True)
        return results[key]

    # validation: the pose prior's weight, on posed partial clouds of both families
    val_rows, by_weight = [], {}
    for w in WEIGHTS:
        values = []
        for fam, (coll, space_path) in trained.items():
            for i, name in enumerate(coll.val):
                r = cached(f"val/{fam}/{name}/{w}", lambda c=coll, s=space_path, n=name, i=i,
                           w=w: one(c, s, n, i, "partial", "pose", w))
                values.append(r.get("chamfer_l1_pct", math.inf))
        by_weight[w] = float(np.mean(values))
        val_rows.append([f"{w:g}", f"{by_weight[w]:.3f}", f"{max(values):.3f}"])
    chosen = min(WEIGHTS, key=lambda w: by_weight[w])
    default = PriorSettings().pose_prior
    print(f"chosen pose prior {chosen:g}; the package's {default:g}", flush=True)

    rows, data = [], {"chosen_weight": chosen, "default_weight": default, "families": {}}
    for fam, (coll, space_path) in trained.items():
        for kind in INPUTS:
            aligned, pose_rows = [], []
            for i, name in enumerate(coll.test):
                aligned.append(cached(f"test/{fam}/{name}/{kind}/space",
                                      lambda c=coll, s=space_path, n=name, i=i, k=kind:
                                      one(c, s, n, i, k, "space")))
                pose_rows.append(cached(f"test/{fam}/{name}/{kind}/pose/{chosen}",
                                        lambda c=coll, s=space_path, n=name, i=i, k=kind:
                                        one(c, s, n, i, k, "pose", chosen)))
            a = np.array([r.get("chamfer_l1_pct", np.nan) for r in aligned])
            b = np.array([r.get("chamfer_l1_pct", np.nan) for r in pose_rows])
            ratio = b / a
            yaw_err = [r.get("yaw_error_degrees", np.nan) for r in pose_rows]
            scale_err = [abs(r.get("scale_error", np.nan)) for r in pose_rows]
            ta = np.mean([r.get("seconds", np.nan) for r in aligned])
            tb = np.mean([r.get("seconds", np.nan) for r in pose_rows])
            mean_ratio, worst = float(np.nanmean(b) / np.nanmean(a)), float(np.nanmax(ratio))
            rows.append([fam, kind, f"{np.nanmean(a):.3f}", f"{np.nanmean(b):.3f}",
                         f"{mean_ratio:.2f}x", f"{worst:.2f}x",
                         f"{int(np.sum(np.array(yaw_err) < 10))} of {len(yaw_err)}",
                         f"{100 * np.nanmedian(scale_err):.1f} %", f"{ta:.1f}", f"{tb:.1f}",
                         "met" if mean_ratio <= 1.5 and worst <= 3.0 else "not met"])
            data["families"][f"{fam}/{kind}"] = {
                "aligned": a.tolist(), "posed": b.tolist(), "yaw_error": yaw_err,
                "scale_error": scale_err, "seconds_aligned": ta, "seconds_posed": tb}
            print(rows[-1], flush=True)

    val_md = table(["pose prior weight", "mean Chamfer-L1 %", "worst %"], val_rows)
    md_rows = table(["family", "cloud", "aligned Chamfer-L1 %", "posed Chamfer-L1 %",
                     "mean ratio", "worst ratio", "yaw within 10°", "median scale error",
                     "s aligned", "s posed", "target (1.5x mean, 3x worst)"], rows)
    md = (f"DeepSDF spaces (fast preset) on 32 shapes per family; each test shape's partial "
          f"({int(100 * CUT)} % cut away by a random plane) and sparse (200 points) clouds, "
          f"reconstructed at resolution {RESOLUTION} in the space's frame (aligned) and turned "
          f"by a random yaw, scaled 0.4-3x and moved (posed, the pose fitted). Chamfer-L1 in "
          f"% of the shape's diagonal, each in its own frame. Pose prior weight chosen on "
          f"the validation shapes' posed partial clouds: **{chosen:g}** (the package's "
          f"default: {default:g}).\n\n{val_md}\n\nTest shapes (8 per family, never used for "
          f"a choice):\n\n{md_rows}\n")
    print(md, flush=True)
    if ns.doc:
        update_doc(ns.doc, md, data)
    else:
        write_record("pose-scratch", md, data)


if __name__ == "__main__":
    main()
