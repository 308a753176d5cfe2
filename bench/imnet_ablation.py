"""IM-AE recipe ablation at equal wall time: how fast each recipe reaches a low test loss, and
progressive (16^3 -> 32^3 -> 64^3) against straight-to-64^3 training.

    .venv/bin/python bench/imnet_ablation.py               # ~6 runs x budget; resumable
    .venv/bin/python bench/imnet_ablation.py --budget 60   # a quicker look

Protocol: the ``sofa`` collection of the shape-space benches (80 shapes, seed 0; 56 train, 16
test, 8 validation: ``common.bench_collection``), IM-NET's voxel samples. Every recipe trains on
the train split for ``--budget`` seconds of training time (evaluation time excluded) on one
thread; progressive runs give the stages 1/4, 1/4 and 1/2 of the budget. The recipe is chosen
here, so it is judged on the validation shapes, never on the test shapes the IM-AE results are
reported on (bench/imnet_bench.py). After every third epoch the validation shapes are encoded
from their
64^3 voxels and the occupancy is compared at 32,768 voxel centres drawn uniformly from each
64^3 volume (MSE and IoU), and over their 64^3 training-style points (the band loss). A first
version measured the band loss only, which cannot see the empty space (at 64^3 every sampled
point of a sofa lies within 3 voxels of the surface). Results are cached in
out/bench/imnet/ablation.json; the table goes to docs/benchmarks.md (section
``imnet-ablation``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
from common import ROOT, SOFAS, bench_collection, load_resumable, save_resumable, table, update_doc  # noqa: E402

from blender_sdf_recon.core.spaces.imnet import model as imnet  # noqa: E402

#: (name, settings overrides, progressive)
_FAST = {"shapes_per_batch": 4, "points_per_shape": 1024, "width": 256, "encoder_lr": 1e-4}
RECIPES = [
    ("progressive 16-32-64, 4 shapes x 1024 points", _FAST | {"stages": "16,32,64"}, True),
    ("straight to 64^3, 4 shapes x 1024 points (fast)", _FAST | {"stages": "64"}, False),
    ("progressive, 8 shapes x 2048 points",
     _FAST | {"stages": "16,32,64", "shapes_per_batch": 8, "points_per_shape": 2048}, True),
    ("progressive, void weight 1 (unweighted)",
     _FAST | {"stages": "16,32,64", "void_weight": 1.0}, True),
    ("straight to 64^3, inside weight 10", _FAST | {"stages": "64", "inside_weight": 10.0},
     False),
]
TARGET_LOSS = 0.05
#: test points per shape: uniform over the 64^3 volume (what a reconstruction is judged on)
VOLUME_POINTS = 32768


def volume_points(data, seed: int = 0):
    """(coords, occupancy) of VOLUME_POINTS voxel centres drawn uniformly from each shape's
    64^3 volume (fixed per seed)."""
    rng = np.random.default_rng(seed)
    centres = imnet.centres(64).astype(np.float32)
    out = []
    for sv in data:
        idx = rng.choice(64 ** 3, VOLUME_POINTS, replace=False)
        out.append((centres[idx], sv.volume.reshape(-1)[idx].astype(np.float32)))
    return out


def volume_metrics(encoder, decoder, data, points) -> tuple[float, float]:
    """(MSE, IoU) of the occupancy at uniform voxel centres of the 64^3 volumes."""
    from blender_sdf_recon.core.runtime import load_torch

    torch = load_torch()
    se = n = inter = union = 0.0
    encoder.eval()
    decoder.eval()
    with torch.inference_mode():
        for i, (x, y) in enumerate(points):
            z = encoder(imnet._volumes(torch, data, [i], "cpu"))
            xt = torch.from_numpy(x)
            pred = decoder(torch.cat([z.expand(len(xt), -1), xt], dim=1)).squeeze(-1).numpy()
            se += float(((pred - y) ** 2).sum())
            n += len(y)
            inter += float(((pred > 0.5) & (y > 0.5)).sum())
            union += float(((pred > 0.5) | (y > 0.5)).sum())
    return se / n, inter / max(union, 1.0)


def run(name, overrides, progressive, train, test, budget, points):
    s = imnet.imnet_preset("fast", threads=1, epochs=100000, stage_epochs="", **overrides)
    names = [f"s{i}" for i in range(len(train))]
    curve = []

    def on_epoch(r, epoch, seconds, encoder, decoder):
        if epoch % 3 != 2:
            return
        mse, iou = volume_metrics(encoder, decoder, test, points)
        curve.append((seconds, r, mse, iou, imnet.data_loss(encoder, decoder, test, 64, s)))
        encoder.train()
        decoder.train()

    shares = [0.25, 0.25, 0.5] if progressive else [1.0]
    imnet.train_space(train, names, s, on_epoch=on_epoch,
                      stage_seconds=[budget * x for x in shares])
    return {"name": name, "overrides": overrides, "progressive": progressive,
            "curve": curve, "budget": budget, "volume": True}


def loss_at(curve, t):
    before = [c[2] for c in curve if c[0] <= t * 1.02]  # the volume MSE
    return before[-1] if before else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--collection", default=str(SOFAS))
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "imnet" / "ablation.json"))
    ap.add_argument("--budget", type=float, default=180.0)
    ap.add_argument("--only", nargs="*", default=None, help="recipe numbers to run")
    ap.add_argument("--section", default="imnet-ablation", help="docs/benchmarks.md section "
                    "the table goes to (another collection: another section)")
    ns = ap.parse_args()
    out = Path(ns.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results = load_resumable(out)  # {} when other code made it: all afresh
    # runs of the first version measured the band points only (no "volume" flag); they are
    # made again
    coll_dir = Path(ns.collection)
    coll = bench_collection(coll_dir, family=coll_dir.name)  # the folder is named after it
    by = imnet.voxel_samples(coll, list(coll.train) + list(coll.val), (16, 32, 64))
    train = [by[n] for n in coll.train]
    test = [by[n] for n in coll.val]  # the recipe is chosen here: on validation shapes
    points = volume_points(test)
    for i, (name, overrides, progressive) in enumerate(RECIPES):
        if ns.only is not None and str(i) not in ns.only:
            continue
        key = f"{name}|{ns.budget}"
        if key in results and results[key].get("volume"):
            continue
        t0 = time.perf_counter()
        results[key] = run(name, overrides, progressive, train, test, ns.budget, points)
        print(f"{name}: {time.perf_counter() - t0:.0f} s, final test loss "
              f"{results[key]['curve'][-1][2]:.4f}", flush=True)
        save_resumable(out, results)
    rows = []
    done = [results[f"{n}|{ns.budget}"] for n, _, _ in RECIPES
            if results.get(f"{n}|{ns.budget}", {}).get("volume")]
    # equal work as well as equal time: the IoU after as many epochs as the slowest run did
    common = min((len(r["curve"]) for r in done), default=0)
    for name, _, _ in RECIPES:
        r = results.get(f"{name}|{ns.budget}")
        if r is None or not r.get("volume"):
            continue
        c, b = r["curve"], r["budget"]
        reach = next((round(x[0]) for x in c if x[2] <= TARGET_LOSS), None)
        last = [x for x in c if x[0] <= b * 1.02][-1]
        rows.append([r["name"], f"{loss_at(c, b / 4):.4f}", f"{loss_at(c, b / 2):.4f}",
                     f"{loss_at(c, b):.4f}", f"{last[3]:.3f}", f"{c[common - 1][3]:.3f}",
                     f"{last[4]:.4f}", "-" if reach is None else f"{reach} s", str(len(c))])
    kind = f"{coll.family or coll_dir.name}s"
    md = (f"### IM-AE recipes at equal training time ({kind})\n\n"
          f"IM-AE recipes on {len(train)} {kind} at equal training time ({ns.budget:.0f} s, "
          f"one thread; evaluation excluded). Judged on the {len(test)} validation {kind} "
          "(neither trained on nor in the test split the IM-AE results are reported on), each "
          "encoded from its 64^3 "
          f"voxels; volume MSE and IoU of the occupancy at {VOLUME_POINTS:,} voxel centres "
          "drawn uniformly from its 64^3 volume (what a reconstruction is judged on), and the "
          "training loss over its 64^3 sample points, which all lie within 3 voxels of the "
          "surface (bench/imnet_ablation.py). Other jobs shared the 2 cores, so the epochs "
          "done in the budget vary (last column: validation evaluations, one every third epoch); "
          f"'IoU at {3 * common} epochs' compares the recipes at equal work too.\n\n"
          + table(["recipe", "volume MSE at 1/4", "at 1/2", "at end", "IoU at end",
                   f"IoU at {3 * common} epochs", "band loss at end",
                   f"time to MSE {TARGET_LOSS}", "evaluations"], rows))
    print(md)
    update_doc(ns.section, md)


if __name__ == "__main__":
    main()
