"""Learned shape space (DeepSDF auto-decoder, fast preset) against the per-shape methods on
unseen sofas: clean, partial and sparse clouds; interpolation; the reference preset's cost.

    .venv/bin/python bench/space_bench.py            # ~30 min on 2 cores; resumable
    .venv/bin/python bench/space_bench.py --quick    # 4 test shapes, for a smoke run

Protocol (issue 13's targets): a ``sofa`` collection of 80 shapes (seed 0; 64 train, 16
test), a space trained with the fast preset on the train split, then for each test shape:
2,000 surface points with normals ("clean"), the same with every point on one side of a
random plane through the centre removed ("partial"), and 200 points ("sparse"). Each cloud
goes through ``prior`` (the clouds lie in the collection's frame: ``frame=space``, as DeepSDF
evaluates), ``neural`` (fast) and ``poisson``, all at resolution 128, scored against the
exact test mesh with 30,000 samples per surface: Chamfer-L2 x 1e-3 and EMD (1,000 points) in
the unit-sphere frame (the source documents' Table 1 convention), Chamfer-L1, and F-score at
tau = 0.01. Results are cached in out/bench/space/results.json; the table goes to
docs/benchmarks.md (section ``spaces``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, bench_collection, load_resumable, save_resumable, table, update_doc  # noqa: E402

from blender_sdf_recon import core  # noqa: E402
from blender_sdf_recon.core import spaces  # noqa: E402
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.eval import metrics
from blender_sdf_recon.core.meshing.mesh import sample_surface  # noqa: E402
from blender_sdf_recon.core.spaces.deepsdf import model as autodecoder

METHODS = ("prior", "neural", "poisson")
INPUTS = ("clean", "partial", "sparse")


def clouds(mesh, index: int) -> dict:
    """The three inputs of test shape ``index`` (seeded by it)."""
    p, n = sample_surface(mesh, 2000, seed=1000 + index)
    rng = np.random.default_rng(2000 + index)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    keep = p @ d < 0.0  # the bounding-box centre is the origin
    sp, sn = sample_surface(mesh, 200, seed=3000 + index)
    return {"clean": (p, n), "partial": (p[keep], n[keep]), "sparse": (sp, sn),
            "_removed": float(1.0 - keep.mean())}


def run_method(method: str, points, normals, space_path: Path, resolution: int):
    settings = core.ReconstructionSettings(method=method, resolution=resolution)
    if method == "prior":
        settings.prior.space = str(space_path)
        settings.prior.frame = "space"
    t0 = time.perf_counter()
    result = core.reconstruct(points, normals, settings)
    return result, time.perf_counter() - t0


def score(mesh, gt, samples: int) -> dict:
    """Metrics in the unit-sphere frame; F-score at the project's usual tau (1% of the
    reference's bounding-box diagonal) and at the stricter tau = 0.01."""
    m = metrics.evaluate(mesh, gt, samples=samples, tau_rel=0.01, emd_samples=1000, seed=0)
    strict = metrics.evaluate(mesh, gt, samples=samples, tau=0.01, emd_samples=0, seed=0)
    return {"chamfer_l2_e3": 1e3 * m["chamfer_l2"], "chamfer_l1": m["chamfer_l1"],
            "emd": m["emd"], "fscore": m["fscore"], "tau": m["tau"],
            "fscore_001": strict["fscore"], "normal_consistency": m["normal_consistency"],
            "components": mesh.component_count(), "closed": mesh.is_closed()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "space"))
    ap.add_argument("--count", type=int, default=80)
    ap.add_argument("--quick", action="store_true", help="4 test shapes only")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--samples", type=int, default=30_000)
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--no-doc", action="store_true")
    ns = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, (os.cpu_count() or 2) - 1))
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    coll_dir = out / "sofa"
    t0 = time.perf_counter()
    coll = bench_collection(coll_dir, count=ns.count)  # with the validation split
    print(f"collection: {time.perf_counter() - t0:.1f} s", flush=True)
    results_path = out / "results.json"
    results = load_resumable(results_path)  # {} when other code made it: all afresh

    space_path = out / "sofa_fast.safetensors"
    if ns.retrain or not space_path.exists() or "training" not in results:
        t0 = time.perf_counter()
        by_name = collection.samples(coll, list(coll.train))
        t_samples = time.perf_counter() - t0
        model = spaces.get("deepsdf")
        settings = model.preset("fast")
        t0 = time.perf_counter()
        space = autodecoder.train_space([by_name[n] for n in coll.train], list(coll.train),
                                        settings)
        t_train = time.perf_counter() - t0
        space.save(space_path)
        results["training"] = {"shapes": len(coll.train), "samples_seconds": t_samples,
                               "train_seconds": t_train, "epochs": settings.epochs,
                               "final_loss": space.history.get("epoch_loss", [None])[-1]}
        save_resumable(results_path, results)
    print("training:", results["training"], flush=True)

    test = list(coll.test)[: 4 if ns.quick else None]
    runs = results.setdefault("runs", {})
    removed = []
    for i, name in enumerate(test):
        gt = coll.mesh(name)
        inputs = clouds(gt, i)
        removed.append(inputs.pop("_removed"))
        for kind, (p, n) in inputs.items():
            for method in METHODS:
                key = f"{name}/{kind}/{method}"
                if key in runs:
                    continue
                try:
                    result, seconds = run_method(method, p, n, space_path, ns.resolution)
                    meshes = out / "meshes"
                    meshes.mkdir(exist_ok=True)
                    core.write_mesh(meshes / f"{name}_{kind}_{method}.ply", result.mesh)
                    row = score(result.mesh, gt, ns.samples) | {"seconds": seconds}
                    if method == "prior":
                        row["residual"] = result.stats["prior"]["residual"]
                        row["dropped_pieces"] = result.stats["prior"]["dropped_pieces"]
                        row["code"] = result.stats["prior"]["code"]
                except core.SDFReconError as exc:
                    row = {"error": str(exc)}
                runs[key] = row
                save_resumable(results_path, results)
                print(key, {k: v for k, v in row.items() if k != "code"}, flush=True)
    results["partial_removed"] = float(np.mean(removed))

    # interpolation between the prior's reconstructions of the first two test shapes
    if len(test) >= 2 and "interpolation" not in results:
        model, space = spaces.load(space_path)
        a = np.array(runs[f"{test[0]}/clean/prior"]["code"], dtype=np.float32)
        b = np.array(runs[f"{test[1]}/clean/prior"]["code"], dtype=np.float32)
        steps = []
        for code in autodecoder.interpolate(a, b, 8):
            raw = spaces.mesh_of(model, space, code, ns.resolution, min_piece=0.0)
            mesh, dropped = raw.drop_small_pieces(spaces.MIN_PIECE)
            labels = raw.component_labels()
            areas = sorted(np.bincount(labels, weights=raw.face_areas()) / raw.area())
            steps.append({"components": mesh.component_count(), "closed": mesh.is_closed(),
                          "faces": mesh.num_faces, "raw_components": raw.component_count(),
                          "dropped": dropped, "largest_dropped_share":
                          float(areas[-2]) if len(areas) > 1 else 0.0})
        results["interpolation"] = {"from": test[0], "to": test[1], "steps": steps}
        save_resumable(results_path, results)

    # how far the fit residual says a cloud is from the space: unseen sofas above, other
    # shapes here (the Prior method's warning threshold sits between them)
    if "far_clouds" not in results:
        from blender_sdf_recon.core.data import shapes
        from blender_sdf_recon.core.methods.prior import fit_frame

        model, space = spaces.load(space_path)
        far = {}
        for shape in ("sphere", "torus", "thin_figure", "rounded_box"):
            p, n = shapes.sample(shape, 2000, seed=0)
            centre, scale = fit_frame(p)
            _, info = model.fit(space, (p - centre) / scale, n, iterations=400)
            far[shape] = info["residual"]
        results["far_clouds"] = far
        save_resumable(results_path, results)

    # the reference preset: a short run proves it trains and saves; its cost is extrapolated
    if "reference" not in results:
        names = list(coll.train)[:8]
        by_name = collection.samples(coll, names)
        settings = spaces.get("deepsdf").preset("reference", epochs=2, shapes_per_batch=8)
        t0 = time.perf_counter()
        space = autodecoder.train_space([by_name[n] for n in names], names, settings)
        seconds = time.perf_counter() - t0
        path = space.save(out / "sofa_reference_2ep.safetensors")
        spaces.load(path)
        # one epoch of 8 shapes is one step of 8 x 16,384 samples; the paper's epoch over
        # 64 shapes is one step of 64 x 16,384: 8x the rows
        per_step8 = seconds / 2
        results["reference"] = {"seconds_2_epochs_8_shapes": seconds,
                                "estimated_epoch_64_shapes_s": 8 * per_step8,
                                "estimated_2000_epochs_h": 8 * per_step8 * 2000 / 3600,
                                "saved": str(path)}
        save_resumable(results_path, results)
    report(results, test, ns)


def report(results: dict, test: list[str], ns) -> None:
    runs = results["runs"]
    rows = []
    for kind in INPUTS:
        for method in METHODS:
            got = [runs.get(f"{n}/{kind}/{method}", {}) for n in test]
            ok = [g for g in got if "error" not in g and g]
            if not ok:
                rows.append([kind, method, "failed", "", "", "", "", "", "", f"{len(got)}"])
                continue
            l2 = np.array([g["chamfer_l2_e3"] for g in ok])
            emd = np.array([g["emd"] for g in ok])
            rows.append([kind, method, float(l2.mean()), float(np.median(l2)),
                         float(emd.mean()), float(np.median(emd)),
                         float(np.mean([g["chamfer_l1"] for g in ok])),
                         float(np.mean([g["fscore"] for g in ok])),
                         float(np.mean([g["fscore_001"] for g in ok])),
                         f"{len(ok)}/{len(got)}"])
    wins = []
    for kind in ("clean", "partial", "sparse"):
        both = 0
        for n in test:
            p = runs.get(f"{n}/{kind}/prior", {})
            others = [runs.get(f"{n}/{kind}/{m}", {}) for m in ("neural", "poisson")]
            if "chamfer_l1" not in p:
                continue
            if all("chamfer_l1" not in o or (p["chamfer_l1"] < o["chamfer_l1"]
                                             and p["fscore"] > o["fscore"]) for o in others):
                both += 1
        wins.append([kind, f"{both}/{len(test)}", f"{100 * both / max(1, len(test)):.0f}%"])
    tr = results["training"]
    lines = [f"Sofa collection: {tr['shapes']} training shapes, {len(test)} unseen test shapes; "
             f"space trained with the fast preset in {tr['train_seconds'] / 60:.1f} min "
             f"({tr['epochs']} epochs; computing the training samples, cached after, "
             f"{tr['samples_seconds'] / 60:.1f} min). Partial clouds lost "
             f"{100 * results.get('partial_removed', 0):.0f}% of their points.", "",
             table(["input", "method", "Chamfer-L2 x1e-3 mean", "median", "EMD mean",
                    "median", "Chamfer-L1 mean", "F-score (1% diag.)", "F-score (tau 0.01)",
                    "runs"], rows), "",
             "Shapes where the prior beats both per-shape methods on Chamfer-L1 and F-score "
             "(target: at least 75% on partial and sparse):", "",
             table(["input", "prior wins", "share"], wins)]
    interp = results.get("interpolation")
    if interp:
        single = sum(s["components"] == 1 and s["closed"] for s in interp["steps"])
        raw = interp["steps"]
        share = max(s["largest_dropped_share"] for s in raw)
        lines += ["", f"Interpolation {interp['from']} -> {interp['to']} (8 steps between the "
                  f"prior's clean reconstructions): {single} of {len(raw)} meshes are a single "
                  "closed component after specks below "
                  f"{100 * spaces.MIN_PIECE:.1f}% of the area are dropped (as the prior and "
                  "interpolation do by default). As extracted, pieces per step: "
                  f"{', '.join(str(s['raw_components']) for s in raw)}; the largest dropped "
                  f"speck is {100 * share:.3f}% of its mesh's area."]
        dropped = [r.get("dropped_pieces", 0) for k, r in runs.items()
                   if k.endswith("/prior") and "error" not in r]
        lines += ["", f"Prior reconstructions with specks dropped: {sum(d > 0 for d in dropped)}"
                  f" of {len(dropped)} ({sum(dropped)} pieces in all)."]
    far = results.get("far_clouds")
    if far:
        from blender_sdf_recon.core.spaces import RESIDUAL_WARNING

        own = [r["residual"] for k, r in runs.items() if k.endswith("/prior") and "residual" in r]
        lines += ["", f"Fit residual (mean distance of the fitted surface from the points, "
                  f"unit-sphere units): unseen sofas {min(own):.4f}-{max(own):.4f} (every input "
                  "kind); other shapes (2,000 points, fit frame): "
                  + ", ".join(f"{k} {v:.4f}" for k, v in far.items())
                  + f". The Prior warns above {RESIDUAL_WARNING}."]
    ref = results.get("reference")
    if ref:
        took = ref["seconds_2_epochs_8_shapes"]
        lines += ["", f"Reference preset (DeepSDF's 8 x 512, latent 256, 64 shapes x 16,384 "
                  f"samples per step): 2 epochs on 8 shapes took {took:.0f} s "
                  f"and saved a space that loads; one epoch over 64 shapes is estimated at "
                  f"{ref['estimated_epoch_64_shapes_s'] / 60:.1f} min, the paper's 2,000 "
                  f"epochs at {ref['estimated_2000_epochs_h']:.0f} h on these cores "
                  "(not run)."]
    text = "\n".join(lines)
    print(text)
    if not ns.no_doc and not ns.quick:
        update_doc("spaces", text)


if __name__ == "__main__":
    main()
