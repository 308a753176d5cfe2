"""The Occupancy method (IM-NET's occupancy decoder fitted to one cloud) beside Neural's fast
preset and Poisson, and the sweep its fast preset was chosen by.

    .venv/bin/python bench/occupancy_bench.py [--clouds bunny-500 bunny-1000 sphere]
        [--resolution 128] [--sweep] [--fresh] [--doc]

Every run is in this process, on one training thread (``threads=1`` for Neural and Occupancy:
the automatic count on a 2-core machine), seed 0, grid 128, scored against the ground truth
(bunny_gt.ply; the exact unit sphere) with F-score at 0.5% and 1% of the reference's diagonal,
Chamfer-L1 (% of the diagonal) and normal consistency. Each run's result is cached in
out/bench/occupancy/ under a key made of the method, the cloud, every setting and the source of
the modules that make the result, so a rerun only runs what changed (``--fresh`` runs
everything again). ``--sweep`` adds the table of variants of the fast preset (one change each)
on bunny-1000 and bunny-500; ``--doc`` writes the tables into docs/benchmarks.md (section
``occupancy``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import time

import numpy as np
from common import ROOT, SHARED, machine, table, update_doc
from neural_reference import reference_surface, score

from blender_sdf_recon import core
from blender_sdf_recon.core import settings as S
from blender_sdf_recon.core.methods import occupancy as occ

CACHE = ROOT / "out" / "bench" / "occupancy"
CLOUDS = ["bunny-500", "bunny-1000", "sphere"]
SWEEP_CLOUDS = ["bunny-1000", "bunny-500"]

#: (label, overrides of the fast preset, seed); "scale" is the bench's own switch (below)
VARIANTS = [
    ("fast (the preset)", {}, 0),
    ("fast, seed 1", {}, 1),
    ("fast, seed 2", {}, 2),
    ("width 256 halving to 32 (IM-NET's shape)", {"width": 256, "min_width": 32}, 0),
    ("no skip connections", {"skip": False}, 0),
    ("3000 steps", {"steps": 3000}, 0),
    ("4500 steps", {"steps": 4500}, 0),
    ("3000 steps of batch 1024", {"steps": 3000, "batch_size": 1024}, 0),
    ("learning rate 2e-3", {"lr": 2e-3}, 0),
    ("learning rate 5e-3", {"lr": 5e-3}, 0),
    ("sample noise 0.025", {"noise_std": 0.025}, 0),
    ("near noise 0.005", {"near_noise_std": 0.005}, 0),
    ("near fraction 0.75", {"near_fraction": 0.75}, 0),
    ("labels along the normal", {"target": "normal"}, 0),
    ("space samples 0.1", {"space_samples": 0.1}, 0),
    ("far weight 1", {"far_weight": 1.0}, 0),
    ("far pieces kept", {"drop_far": False}, 0),
    ("field scaled by the transition width", {"scale": "transition"}, 0),
]


@contextlib.contextmanager
def transition_scale():
    """The field's value scaled by the decoder's measured transition width (a first-order
    distance near the surface) instead of twice the sample noise."""
    original = occ.Occupancy.field

    def field(self, progress=None):
        self.value_scale = self.radius * self.history["transition_width"]
        return original(self, progress)

    occ.Occupancy.field = field
    try:
        yield
    finally:
        occ.Occupancy.field = original


#: the modules whose code decides each method's result (a cached result is stale when one
#: of them changed)
SOURCES = {"occupancy": ["core/methods/occupancy.py", "core/fields/neural.py",
                         "core/spaces/imnet/model.py"],
           "neural": ["core/methods/neural.py", "core/fields/neural.py"],
           "poisson": ["core/methods/poisson.py", "core/fields/poisson.py"]}


def source_hash(method: str) -> str:
    digest = hashlib.sha256()
    for name in SOURCES.get(method, []) + ["core/meshing/extract.py", "core/reconstruct.py"]:
        digest.update((ROOT / "blender_sdf_recon" / name).read_bytes())
    return digest.hexdigest()[:16]


def settings_for(method: str, resolution: int, overrides: dict | None = None, seed: int = 0):
    s = S.ReconstructionSettings(method=method, resolution=resolution, seed=seed)
    if method == "neural":
        s.neural = S.neural_preset("fast", threads=1)
    elif method == "occupancy":
        s.occupancy = occ.occupancy_preset("fast", threads=1, **(overrides or {}))
    return s


def run(method: str, cloud_name: str, resolution: int, overrides=None, seed=0,
        fresh=False) -> dict:
    overrides = dict(overrides or {})
    scale = overrides.pop("scale", None)
    s = settings_for(method, resolution, overrides, seed)
    # the common settings and the method's own (another method's defaults do not matter)
    everything = s.to_dict()
    own = {k: v for k, v in everything.items() if not isinstance(v, dict) or k == method}
    key_text = json.dumps({"method": method, "cloud": cloud_name, "settings": own,
                           "scale": scale, "source": source_hash(method)}, sort_keys=True)
    key = hashlib.sha256(key_text.encode()).hexdigest()[:16]
    path = CACHE / f"{method}-{cloud_name}-{key}.json"
    if path.exists() and not fresh:
        return json.loads(path.read_text())
    cloud = core.read_points(SHARED / f"{cloud_name}.pts")
    with transition_scale() if scale == "transition" else contextlib.nullcontext():
        t0 = time.perf_counter()
        r = core.reconstruct(cloud.points, cloud.normals, s)
        total = time.perf_counter() - t0
    m = score(r.mesh, reference_surface(cloud_name), samples=50_000)
    row = {"method": method, "cloud": cloud_name, **m, "total": total,
           "training": r.timings.get("training", 0.0), "evaluations": r.stats["evaluations"],
           "pieces": r.mesh.component_count(), "faces": r.mesh.num_faces,
           "dropped_pieces": r.stats.get("occupancy", {}).get("dropped_pieces"),
           "transition_width_rel": r.stats.get("occupancy", {}).get("transition_width_rel"),
           "measured": time.strftime("%Y-%m-%d %H:%M"), "machine": machine(),
           "settings": json.loads(key_text)}
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, default=float))
    print(json.dumps({k: v for k, v in row.items() if k not in ("settings", "machine")},
                     default=float), flush=True)
    return row


def warm_up():
    """Load torch and its kernels once, so that the first timed run is not charged for it."""
    cloud = core.read_points(SHARED / "sphere.pts")
    for method in ("neural", "occupancy"):
        s = settings_for(method, 32)
        if method == "neural":
            s.neural.max_steps = 20
        else:
            s.occupancy.steps = 20
        core.reconstruct(cloud.points, cloud.normals, s)


def main_table(clouds, resolution, fresh) -> str:
    rows = []
    for cloud in clouds:
        for method, label in (("occupancy", "Occupancy (fast)"), ("neural", "Neural (fast)"),
                              ("poisson", "Poisson")):
            r = run(method, cloud, resolution, fresh=fresh)
            rows.append([label, cloud, r["f05"], r["f1"], 100 * r["chamfer_l1_rel"],
                         r["normal_consistency"], r["training"], r["total"]])
    return table(["method", "cloud", "F@0.5%", "F@1%", "Chamfer-L1 %", "normal cons.",
                  "training s", "total s"], rows)


def sweep_table(resolution, fresh) -> str:
    rows = []
    for label, overrides, seed in VARIANTS:
        per = {c: run("occupancy", c, resolution, overrides, seed, fresh) for c in SWEEP_CLOUDS}
        first = per[SWEEP_CLOUDS[0]]
        rows.append([label] + [per[c]["f05"] for c in SWEEP_CLOUDS]
                    + [float(np.mean([100 * per[c]["chamfer_l1_rel"] for c in SWEEP_CLOUDS])),
                       float(np.mean([per[c]["normal_consistency"] for c in SWEEP_CLOUDS])),
                       float(np.mean([per[c]["hausdorff_rel"] for c in SWEEP_CLOUDS])),
                       " / ".join(str(per[c]["pieces"]) for c in SWEEP_CLOUDS),
                       float(np.mean([per[c]["training"] for c in SWEEP_CLOUDS])),
                       float(np.mean([per[c]["total"] for c in SWEEP_CLOUDS])),
                       f"{first['evaluations']:,}"])
    return table(["variant"] + [f"F@0.5% {c}" for c in SWEEP_CLOUDS]
                 + ["Chamfer-L1 % (mean)", "normal cons. (mean)", "Hausdorff (mean)",
                    "pieces", "training s (mean)", "total s (mean)",
                    f"evaluations {SWEEP_CLOUDS[0]}"], rows)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--clouds", nargs="+", default=CLOUDS)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--sweep", action="store_true", help="also the preset's sweep")
    parser.add_argument("--fresh", action="store_true", help="ignore the cached results")
    parser.add_argument("--doc", action="store_true", help="write docs/benchmarks.md")
    args = parser.parse_args()
    warm_up()
    md = (f"### Occupancy beside Neural and Poisson (grid {args.resolution}, one training "
          "thread)\n\n" + main_table(args.clouds, args.resolution, args.fresh))
    if args.sweep:
        md += (f"\n\n### Occupancy fast preset: one change at a time (grid {args.resolution})"
               "\n\nF-score at 0.5% of the diagonal per cloud; Hausdorff as a fraction of the "
               "diagonal (a speck far from the surface shows there); pieces: connected pieces "
               "of the mesh per cloud.\n\n" + sweep_table(args.resolution, args.fresh))
    print(md)
    print(f"\n_{machine()}_")
    if args.doc:
        update_doc("occupancy", md)


if __name__ == "__main__":
    main()
