"""Why the fast preset is what it is: each of its choices undone (or varied) one at a time.

    .venv/bin/python bench/fast_ablation.py [--clouds bunny-1000 bunny-500 sphere] [--no-doc]

For every variant: training and total seconds, and Chamfer-L1 / normal consistency / F-score
at 1% and 0.5% against the ground truth, averaged over the clouds; for the sphere also the
worst vertex's radius error. One process, same machine, same seed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import SHARED, table, update_doc
from neural_reference import reference_surface, score

from blender_sdf_recon import core
from blender_sdf_recon.core import settings as S

VARIANTS = [
    ("fast (the preset)", {}),
    ("ReLU instead of x·sigmoid(30x)", {"activation": "relu"}),
    ("Softplus(β=100)", {"activation": "softplus"}),
    ("x·sigmoid(50x) (sharper)", {"activation": "ssilu50"}),
    ("x·sigmoid(10x) (smoother)", {"activation": "ssilu10"}),
    ("no geometric init", {"geometric_init": False}),
    ("targets along the normal (DeepSDF)", {"target": "normal"}),
    ("nearest-plane targets everywhere", {"target": "nearest"}),
    ("no near samples (σ 0.05 only)", {"near_fraction": 0.0}),
    ("no space samples", {"space_samples": 0.0}),
    ("hold out 10% of points for validation", {"val_fraction": 0.1}),
    ("bfloat16 autocast instead of float32", {"precision": "bf16"}),
    ("constant learning rate", {"lr_schedule": "constant", "lr": 1e-3}),
    ("1200 steps", {"max_steps": 1200}),
    ("4800 steps", {"max_steps": 4800}),
    ("batch 1024 × 1200 steps (same samples seen)", {"batch_size": 1024, "max_steps": 1200}),
    ("batch 2048 × 800 steps (the earlier preset)", {"batch_size": 2048, "max_steps": 800}),
    ("batch 2048 (4× the samples seen)", {"batch_size": 2048}),
    ("width 64", {"hidden_dim": 64}),
    ("width 256", {"hidden_dim": 256}),
    ("torch.compile", {"compile": True}),
]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--clouds", nargs="+", default=["bunny-1000", "bunny-500", "sphere"])
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--no-doc", action="store_true")
    parser.add_argument("--only", nargs="*", help="variant name prefixes to run")
    args = parser.parse_args()
    clouds = {n: core.read_points(SHARED / f"{n}.pts") for n in args.clouds}
    # warm torch and oneDNN up once so the first variant is not charged for it
    warm = S.ReconstructionSettings(method="neural", resolution=32)
    warm.neural = S.neural_preset("fast", max_steps=20)
    c0 = next(iter(clouds.values()))
    core.reconstruct(c0.points, c0.normals, warm)
    rows = []
    for label, overrides in VARIANTS:
        if args.only and not any(label.startswith(o) for o in args.only):
            continue
        per = []
        sphere_err = ""
        for name, cloud in clouds.items():
            s = S.ReconstructionSettings(method="neural", resolution=args.resolution)
            s.neural = S.neural_preset("fast", **overrides)
            t0 = time.perf_counter()
            try:
                r = core.reconstruct(cloud.points, cloud.normals, s)
            except core.SDFReconError as exc:
                print(label, name, "failed:", exc, flush=True)
                per.append(None)
                continue
            total = time.perf_counter() - t0
            m = score(r.mesh, reference_surface(name), samples=50_000)
            m.update(train=r.timings.get("training", 0.0), total=total)
            per.append(m)
            if name == "sphere":
                err = np.abs(np.linalg.norm(r.mesh.vertices, axis=1) - 1.0)
                sphere_err = (f"{100 * err.max():.2f} / {100 * np.percentile(err, 99):.2f} / "
                              f"{m['normal_consistency']:.4f}")
            print(label, name, {k: round(v, 4) for k, v in m.items()}, flush=True)
        ok = [m for m in per if m is not None]
        if not ok:
            rows.append([label, "failed"] + [""] * 7)
            continue

        def mean(key, ok=ok):
            return float(np.mean([m[key] for m in ok]))
        failed = "" if len(ok) == len(per) else f" ({len(per) - len(ok)} failed)"
        rows.append([label + failed, mean("train"), mean("total"),
                     100 * mean("chamfer_l1_rel"), mean("normal_consistency"), mean("f1"),
                     mean("f05"), sphere_err])
    md = table(["variant", "training s", "total s", "Chamfer-L1 %", "normal cons.", "F@1%",
                "F@0.5%", "sphere: worst / 99% radius error %, normal cons."], rows)
    print(md)
    if not args.no_doc:
        update_doc("fast_ablation", "### Fast preset ablation (mean over "
                   f"{', '.join(args.clouds)}; grid {args.resolution})\n\nEach row undoes or "
                   "varies one choice of the fast preset; everything else stays as in the "
                   "preset.\n\n" + md)


if __name__ == "__main__":
    main()
