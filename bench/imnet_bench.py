"""IM-NET on chairs and sofas: IM-AE reconstruction beside DeepSDF, IM-GAN generation beside a
Gaussian and the training shapes, and how many generated shapes are one closed piece.

    .venv/bin/python bench/imnet_bench.py            # ~1.5 h on 2 cores; resumable
    .venv/bin/python bench/imnet_bench.py --quick    # 4 test shapes, 12 generated

Protocol (issue 14's targets), for each family (``chair``, ``sofa``: 80 shapes, seed 0; 64
train, 16 test):

1. An IM-AE (fast preset, progressive 16^3 -> 32^3 -> 64^3) and a DeepSDF space (fast preset,
   bench/space_bench.py's for sofas) trained on the train split. Every test shape is
   reconstructed by each: IM-AE from its 64^3 voxels (one encoder pass), DeepSDF by fitting a
   code to 8,000 surface points with normals (its inference; it has no encoder). Meshes at
   128^3 in the unit-sphere frame, scored against the exact test mesh with 30,000 samples per
   surface: Chamfer-L2 x 1e-3 (mean of both directions' mean squared distance) mean and
   median, and normal consistency.
2. IM-GAN (fast preset) on the IM-AE's training features; 3 x 16 = 48 shapes generated (each
   of seeds 0, 1, 2; meshed at 64^3), against the test split: COV and MMD (Chamfer-L2; also
   1-NNA) over 2,048 surface points per shape, the mean of the seeds and their range (one
   seed's COV on 16 test shapes moves in steps of 6.25 %, and seeds differ by several steps);
   beside 48 shapes decoded from features drawn from a Gaussian fitted to the training
   features (same seeds), the 64 training features decoded (what a generator that reproduced
   its training set exactly would give through this decoder), and the 64 training meshes
   themselves (the memorisation ceiling).
3. Of the generated shapes, how many are a single closed component (after the usual speck
   removal, 0.5 % of the area).

Progressive against straight-to-64^3 training at equal wall time is bench/imnet_ablation.py.
Results are cached in out/bench/imnet/results.json (each family's own keys; the two families
may run at once in two processes, ``--families chair`` and ``--families sofa``); the tables go
to docs/benchmarks.md (section ``imnet``).
"""

from __future__ import annotations

import argparse
import fcntl
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from skimage import measure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    ROOT,
    SOFAS,
    bench_collection,
    load_resumable,
    same_package,
    save_resumable,
    table,
    update_doc,
)

from blender_sdf_recon.core import spaces
from blender_sdf_recon.core.data import collection
from blender_sdf_recon.core.errors import NoSurfaceError  # noqa: E402
from blender_sdf_recon.core.eval import metrics, setmetrics
from blender_sdf_recon.core.io.spacefile import learned_settings  # noqa: E402
from blender_sdf_recon.core.meshing.mesh import Mesh, sample_surface  # noqa: E402
from blender_sdf_recon.core.spaces.deepsdf import model as autodecoder
from blender_sdf_recon.core.spaces.imnet import model as imnet

FAMILIES = ("chair", "sofa")
GEN_SEEDS = (0, 1, 2)


def mesh_or_none(model, space, code, resolution, **kw):
    """The code's mesh, or None where the decoder is outside everywhere."""
    try:
        return spaces.mesh_of(model, space, code, resolution, **kw)
    except NoSurfaceError:
        return None


def score(mesh, gt, samples: int) -> dict:
    if mesh is None or mesh.num_faces == 0:
        return {"chamfer_l2_e3": float("nan"), "normal_consistency": float("nan"),
                "empty": True}
    m = metrics.evaluate(mesh, gt, samples=samples, tau_rel=0.01, emd_samples=0, seed=0)
    return {"chamfer_l2_e3": 1e3 * m["chamfer_l2"],
            "normal_consistency": m["normal_consistency"],
            "components": mesh.component_count(), "closed": mesh.is_closed()}


def collection_for(family: str, out: Path):
    d = SOFAS if family == "sofa" else out / family
    t0 = time.perf_counter()
    coll = bench_collection(d, family=family)  # with the validation split
    print(f"{family} collection: {time.perf_counter() - t0:.0f} s", flush=True)
    return coll


def voxel_pieces(coll, names) -> dict:
    """How many of the shapes' own 64^3 training voxels are one piece: 6- and 26-connected
    components of the occupied voxels, and the volume marched at 0.5 (padded, so closed) as one
    closed component: what the decoder is trained to reproduce."""
    by = imnet.voxel_samples(coll, names, (16, 32, 64))
    six = twenty_six = marched = 0
    for n in names:
        v = by[n].volume
        six += int(ndimage.label(v)[1] == 1)
        twenty_six += int(ndimage.label(v, structure=np.ones((3, 3, 3)))[1] == 1)
        verts, faces, _, _ = measure.marching_cubes(np.pad(v.astype(np.float32), 1), 0.5)
        m = Mesh(verts, faces)
        marched += int(m.component_count() == 1 and m.is_closed())
    return {"shapes": len(names), "six_connected": six, "twenty_six_connected": twenty_six,
            "marched_single_closed": marched}


def train_ae(coll, path: Path, results: dict, key: str):
    """The family's IM-AE space of the fast preset: the cached one while its settings are the
    preset's, else trained afresh, dropping every result made with the old one."""
    s = imnet.imnet_preset("fast")
    cached = results.get(key, {})
    if path.is_file() and cached.get("settings") == learned_settings(s):
        return spaces.load(path)[1]
    if key in results:
        print(f"{path.name}: settings differ from the fast preset's; training afresh",
              flush=True)
    recon = results.get("reconstruction", {})
    for k in [k for k in recon if k.endswith("/imae")]:
        del recon[k]
    for k in ("residuals", "gan_training", "generation"):
        results.pop(k, None)
    t0 = time.perf_counter()
    by = imnet.voxel_samples(coll, list(coll.train), (16, 32, 64))
    t_vox = time.perf_counter() - t0
    space = imnet.train_space([by[n] for n in coll.train], list(coll.train), s)
    space.save(path)
    results[key] = {"voxel_seconds": t_vox, "train_seconds": space.history["seconds"],
                    "final_loss": space.history["epoch_loss"][-1],
                    "stage_start_loss": space.history["stage_start_loss"],
                    "settings": learned_settings(s)}
    return space


def train_deepsdf(coll, path: Path, results: dict, key: str, shared: bool = False):
    """The family's DeepSDF space of the fast preset: the one at ``path`` when this run made
    it (its results say so) or it is another bench's that the package as it is now trained
    (``shared``), else trained afresh at ``path``."""
    if path.is_file() and (key in results or shared):
        results.setdefault(key, {"reused": str(path)})
        return spaces.load(path)[1]
    t0 = time.perf_counter()
    by = collection.samples(coll, list(coll.train))
    t_samples = time.perf_counter() - t0
    space = autodecoder.train_space([by[n] for n in coll.train], list(coll.train),
                                    autodecoder.deepsdf_preset("fast"))
    space.save(path)
    results[key] = {"samples_seconds": t_samples, "train_seconds": space.history["seconds"]}
    return space


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "imnet"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--gen-resolution", type=int, default=64,
                    help="extraction grid of the generated sets (COV / MMD on 2,048 surface "
                    "points do not need more)")
    ap.add_argument("--samples", type=int, default=30_000)
    ap.add_argument("--families", nargs="*", default=list(FAMILIES))
    ns = ap.parse_args()
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    results = load_resumable(results_path)  # {} when other code made it: all afresh

    def save():
        # another process may run the other family: merge this one's families under a lock
        with open(out / "results.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            merged = load_resumable(results_path)
            merged.update({f: results[f] for f in ns.families if f in results})
            save_resumable(results_path, merged)
            results.update(merged)

    im_model, sdf_model = spaces.get("imnet"), spaces.get("deepsdf")
    for family in ns.families:
        coll = collection_for(family, out)
        fam = results.setdefault(family, {})
        ae = train_ae(coll, out / f"{family}_imae.safetensors", fam, "imae_training")
        save()
        if "voxel_pieces" not in fam:
            fam["voxel_pieces"] = voxel_pieces(coll, list(coll.train) + list(coll.test))
            save()
        # the sofas' space is the space bench's (the same collection) where this package
        # trained it; else one of our own
        shared = ROOT / "out" / "bench" / "space" / "sofa_fast.safetensors"
        reuse = family == "sofa" and shared.is_file() and same_package(
            shared.parent / "results.json")
        dsdf = train_deepsdf(coll, shared if reuse else out / f"{family}_deepsdf.safetensors",
                             fam, "deepsdf_training", shared=reuse)
        save()
        test = list(coll.test)[: 4 if ns.quick else None]
        recon = fam.setdefault("reconstruction", {})
        vox = imnet.voxel_samples(coll, test, (16, 32, 64))
        for name in test:
            gt = coll.mesh(name)
            if f"{name}/imae" not in recon:
                t0 = time.perf_counter()
                code = ae.encode_volume(vox[name].volume)
                mesh = mesh_or_none(im_model, ae, code, ns.resolution)
                recon[f"{name}/imae"] = score(mesh, gt, ns.samples) | {
                    "seconds": time.perf_counter() - t0}
            if f"{name}/deepsdf" not in recon:
                p, n = sample_surface(gt, 8000, seed=7)
                t0 = time.perf_counter()
                code, _ = sdf_model.fit(dsdf, p, n, iterations=400)
                mesh = mesh_or_none(sdf_model, dsdf, code, ns.resolution)
                recon[f"{name}/deepsdf"] = score(mesh, gt, ns.samples) | {
                    "seconds": time.perf_counter() - t0}
            print(family, name, recon[f"{name}/imae"]["chamfer_l2_e3"],
                  recon[f"{name}/deepsdf"]["chamfer_l2_e3"], flush=True)
            save()

        # the prior's fit residual for unseen shapes of the family and for other shapes
        if "residuals" not in fam:
            from blender_sdf_recon.core.data import shapes
            from blender_sdf_recon.core.methods.prior import fit_frame

            res = {"test": []}
            for i, name in enumerate(test[:8]):
                p, n = sample_surface(coll.mesh(name), 2000, seed=100 + i)
                res["test"].append(imnet.fit(ae, p, n, iterations=200)[1]["residual"])
            for shape in ("sphere", "torus", "thin_figure"):
                p, n = shapes.sample(shape, 2000, seed=0)
                centre, scale = fit_frame(p)
                res[shape] = imnet.fit(ae, (p - centre) / scale, n, iterations=200)[1][
                    "residual"]
            fam["residuals"] = res
            print(family, "residuals", res, flush=True)
            save()

        # generation
        count = 12 if ns.quick else 3 * len(coll.test)
        gan_path = out / f"{family}_imgan.safetensors"
        if not gan_path.is_file() or "gan_training" not in fam:
            imnet.train_gan(ae, imnet.gan_preset("fast"))
            ae.save(gan_path)
            fam["gan_training"] = {"seconds": ae.gan_history["seconds"],
                                   "iterations": ae.gan_history["iterations"],
                                   "wasserstein": ae.gan_history["wasserstein"][-1]}
            save()
        _, gan = spaces.load(gan_path)
        seeds = list(GEN_SEEDS[:1] if ns.quick else GEN_SEEDS)
        if "generation" not in fam or fam["generation"].get("count") != count or \
                fam["generation"].get("seeds") != seeds:
            sets = {}
            for seed in seeds:
                sets[("IM-GAN", seed)] = gan.generate(count, seed=seed)
                sets[("Gaussian", seed)] = imnet.gaussian_features(gan.codes, count, seed=seed)
            sets[("training features, decoded", None)] = gan.codes
            reference = [coll.mesh(n) for n in coll.test]
            gen = {"count": count, "seeds": seeds, "sets": {}}
            for (label, seed), codes in sets.items():
                gen["sets"].setdefault(label, {})[str(seed)] = score_codes(
                    im_model, gan, codes, reference, ns.gen_resolution)
                print(family, label, seed, gen["sets"][label][str(seed)], flush=True)
            gen["sets"]["training shapes"] = {"None": evaluate_set(
                [coll.mesh(n) for n in coll.train], reference, len(coll.train))}
            fam["generation"] = gen
            save()
    report(results, ns)


def score_codes(model, space, codes, reference, resolution: int) -> dict:
    """:func:`evaluate_set` of the codes' meshes (at ``resolution``, specks under
    :data:`.spaces.MIN_PIECE` of the area dropped) and how many are one closed piece, after
    and before the specks go (``single_closed``, ``single_closed_raw``)."""
    meshes, single, single_raw = [], 0, 0
    for code in codes:
        raw = mesh_or_none(model, space, code, resolution, min_piece=0.0)
        if raw is None:
            continue
        mesh, _ = raw.drop_small_pieces(spaces.MIN_PIECE)
        meshes.append(mesh)
        single += int(mesh.component_count() == 1 and mesh.is_closed())
        single_raw += int(raw.component_count() == 1 and mesh.is_closed())
    return evaluate_set(meshes, reference, len(codes)) | {"single_closed": single,
                                                          "single_closed_raw": single_raw}


def evaluate_set(meshes, reference, shapes: int) -> dict:
    """COV / MMD / 1-NNA of the non-empty ``meshes`` against ``reference``."""
    usable = [m for m in meshes if m.num_faces > 0]
    r = (setmetrics.evaluate_sets(usable, reference, samples=2048, seed=0) if usable
         else dict.fromkeys(setmetrics.SET_METRIC_KEYS))
    return {k: r[k] for k in setmetrics.SET_METRIC_KEYS} | {"shapes": shapes,
                                                            "empty": shapes - len(usable)}


def _fmt(v, d=3):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{d}f}"


def _set_cells(runs: list[dict]) -> list[str]:
    """Table cells of one set over its seeds: a metric's mean and, with several seeds, its
    range."""
    def cell(key, factor, d):
        v = [factor * r[key] for r in runs if r[key] is not None]
        if not v:
            return "-"
        text = _fmt(float(np.mean(v)), d)
        return text if len(v) == 1 else f"{text} ({_fmt(min(v), d)}-{_fmt(max(v), d)})"

    shapes = sum(r["shapes"] for r in runs)
    closed = [r.get("single_closed") for r in runs]
    return [str(runs[0]["shapes"]), str(len(runs)), str(sum(r.get("empty", 0) for r in runs)),
            cell("cov_l2", 100, 1), cell("mmd_l2", 1e3, 3), cell("one_nna_l2", 100, 1),
            "-" if None in closed else f"{sum(closed)}/{shapes}"]


def report(results: dict, ns) -> None:
    rows_r, rows_g, rows_t, rows_p, rows_v = [], [], [], [], []
    for family in FAMILIES:
        fam = results.get(family)
        if not fam:
            continue
        recon = fam.get("reconstruction", {})
        for method, label in (("imae", "IM-AE (from 64^3 voxels)"),
                              ("deepsdf", "DeepSDF (code fitted to 8,000 points)")):
            rows = [v for k, v in recon.items() if k.endswith("/" + method)]
            cd = np.array([r["chamfer_l2_e3"] for r in rows], dtype=float)
            nc = np.array([r["normal_consistency"] for r in rows], dtype=float)
            if not len(rows):
                continue
            rows_r.append([family, label, str(len(rows)), _fmt(np.nanmean(cd)),
                           _fmt(np.nanmedian(cd)), _fmt(np.nanmean(nc)),
                           str(int(np.isnan(cd).sum()))])
        gen = fam.get("generation")
        if gen:
            for label, by_seed in gen["sets"].items():
                rows_g.append([family, label] + _set_cells(list(by_seed.values())))
        res = fam.get("residuals")
        if res:
            rows_p.append([family, _fmt(max(res["test"]), 4), _fmt(float(np.mean(res["test"])), 4),
                           _fmt(res["sphere"], 4), _fmt(res["torus"], 4),
                           _fmt(res["thin_figure"], 4)])
        v = fam.get("voxel_pieces")
        if v:
            rows_v.append([family, str(v["shapes"])] + [
                f"{v[k]}/{v['shapes']}" for k in ("six_connected", "twenty_six_connected",
                                                   "marched_single_closed")])
        t = fam.get("imae_training", {})
        g = fam.get("gan_training", {})
        rows_t.append([family, _fmt(t.get("voxel_seconds"), 0), _fmt(t.get("train_seconds"), 0),
                       _fmt(g.get("seconds"), 0)])
    md = ("### IM-NET on chairs and sofas (IM-AE, IM-GAN)\n\n"
          "One training thread (the add-on's rule on 2 cores); other jobs shared the cores "
          "(bench/imnet_bench.py).\n\n"
          "IM-AE reconstruction of the 16 unseen shapes of each family (meshes at 128^3, "
          "30,000 samples per surface; Chamfer-L2 x 1e-3, unit-sphere frame):\n\n"
          + table(["family", "space", "shapes", "Chamfer-L2 mean", "median",
                   "normal consistency", "empty"], rows_r)
          + "\n\nGeneration against the test split (meshes at 64^3, 2,048 points per shape; "
          "COV and 1-NNA in %, MMD Chamfer-L2 x 1e-3; IM-GAN and Gaussian: the mean over "
          "generation seeds 0, 1, 2 and their range; single closed = one closed component "
          "after dropping specks under 0.5 % of the area, over all seeds; 'training features, "
          "decoded' is what a generator that reproduced its training set exactly would give "
          "through this decoder):\n\n"
          + table(["family", "set", "shapes", "seeds", "empty", "COV", "MMD", "1-NNA",
                   "single closed"], rows_g)
          + "\n\nThe training data's own pieces: each shape's 64^3 voxels (train and test "
          "split), one piece as 6- and 26-connected voxels, and marched at 0.5 as one closed "
          "component (voxels that enclose a cavity march into an outer and an inner surface, "
          "two components):\n\n"
          + table(["family", "shapes", "6-connected one piece", "26-connected one piece",
                   "marched, single closed"], rows_v)
          + "\n\nThe Prior method's fit residual with an IM-AE space (first-order distance "
          "|f - 0.5| / |grad f| at 2,000 points with normals, unit-sphere units, 200 refinement "
          "steps): unseen shapes of the family (8) against other shapes:\n\n"
          + table(["family", "unseen max", "unseen mean", "sphere", "torus", "stick figure"],
                  rows_p)
          + "\n\nSeconds: voxelising the train split (0: an earlier run's cache; about 0.7 s "
          "per sofa made afresh), IM-AE training, IM-GAN training:\n\n"
          + table(["family", "voxels", "IM-AE", "IM-GAN"], rows_t))
    print(md)
    if not ns.quick:
        update_doc("imnet", md)


if __name__ == "__main__":
    main()
