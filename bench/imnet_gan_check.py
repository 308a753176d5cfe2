"""IM-GAN settings against a validation set: mesh-level COV / MMD / 1-NNA of generated shapes
against fresh shapes of the family (a collection of another seed, never the bench's test split),
over several generation seeds, beside the Gaussian baseline and the training features decoded.

    .venv/bin/python bench/imnet_gan_check.py sofa out/bench/imnet/sofa_imgan.safetensors \\
        /tmp/sofa_gan30k.safetensors --seeds 5

Each SPACE is an IM-AE space file with a generator (``space train-gan``); the first one's
training features also give the Gaussian (fitted to them, as imnet_bench.py does) and the
"training features, decoded" row. 48 shapes per seed, meshed at 64^3, 2,048 surface points per
shape, Chamfer-L2 (x 1e-3). The validation collection (16 shapes of seed 1 by default) is made
once in out/bench/imnet/val_<family>_<seed>_<count>; the latest run's table and every seed's
scores are written beside it as gan_check.json. Used to choose the fast GAN preset's iterations
(imnet.GAN_PRESETS; seed 1, 16 shapes) and, with a collection no choice was made on, to compare
the generators on more reference shapes than the bench's 16 test shapes:

    .venv/bin/python bench/imnet_gan_check.py chair out/bench/imnet/chair_imgan.safetensors \
        --seeds 3 --count 192 --val-seed 2 --val-count 64

About 50 s per set of 48 sofas on one core. Run two at once with
OMP_NUM_THREADS=1 each: torch's default threads on 2 shared cores made meshing about 3.5x
slower (173 s against 49 s per set of 48 sofas).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, table  # noqa: E402
from imnet_bench import score_codes  # noqa: E402

from blender_sdf_recon.core import spaces  # noqa: E402
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.spaces.imnet import model as imnet


def set_scores(model, space, codes, reference, resolution: int) -> dict:
    r = score_codes(model, space, codes, reference, resolution)
    return {"cov": 100 * r["cov_l2"], "mmd": 1e3 * r["mmd_l2"], "nna": 100 * r["one_nna_l2"],
            "single": r["single_closed"], "shapes": r["shapes"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("family", choices=("chair", "sofa"))
    ap.add_argument("spaces", nargs="+", type=Path)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--count", type=int, default=48)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--val-seed", type=int, default=1)
    ap.add_argument("--val-count", type=int, default=16)
    ns = ap.parse_args()
    folder = ROOT / "out" / "bench" / "imnet" / f"val_{ns.family}_{ns.val_seed}_{ns.val_count}"
    if (folder / "collection.json").is_file():
        val = collection.load(folder)
    else:
        val = collection.generate(ns.family, ns.val_count, ns.val_seed, folder,
                                  test_fraction=0.0)
    reference = [val.mesh(n) for n in list(val.train) + list(val.test)]
    model = spaces.get("imnet")
    loaded = [(p.name, spaces.load(p)[1]) for p in ns.spaces]
    first = loaded[0][1]
    runs = {"Gaussian": [set_scores(model, first, imnet.gaussian_features(
        first.codes, ns.count, seed=s), reference, ns.resolution) for s in range(ns.seeds)],
        "training features, decoded": [set_scores(model, first, first.codes, reference,
                                                  ns.resolution)]}
    for name, space in loaded:
        runs[name] = [set_scores(model, space, space.generate(ns.count, seed=s), reference,
                                 ns.resolution) for s in range(ns.seeds)]
        print(name, runs[name], flush=True)
    rows = []
    for label, rs in runs.items():
        iters = "-"
        for name, space in loaded:
            if name == label:
                iters = str(space.gan_settings.iterations)
        rows.append([label, iters, str(len(rs))]
                    + [f"{np.mean([r[k] for r in rs]):.{d}f}" for k, d in
                       (("cov", 1), ("mmd", 3), ("nna", 1))]
                    + [f"{sum(r['single'] for r in rs)}/{sum(r['shapes'] for r in rs)}"])
    print(f"\n{ns.family}: {len(reference)} validation shapes (seed {ns.val_seed}); "
          f"{ns.count} generated per seed, means over seeds\n")
    text = table(["set", "iterations", "seeds", "COV %", "MMD-CD x1e-3", "1-NNA %",
                  "single closed"], rows)
    print(text)
    (folder / "gan_check.json").write_text(json.dumps(
        {"spaces": [str(p) for p in ns.spaces], "seeds": ns.seeds, "count": ns.count,
         "resolution": ns.resolution, "runs": runs, "table": text}, indent=1))


if __name__ == "__main__":
    main()
