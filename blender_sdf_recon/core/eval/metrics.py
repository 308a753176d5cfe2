"""Quality metrics of a reconstructed surface against a reference surface. No bpy.

All metrics are computed on seeded, area-weighted samples of both surfaces. Distances are exact
point-to-surface distances (point to nearest triangle, or to the analytic sphere), not distances
between samples, so they do not carry the sampling density as a bias. With ``A`` the samples of
the reconstruction, ``B`` those of the reference, ``d(a, S)`` the distance from ``a`` to surface
``S`` and ``D`` the diagonal of the reference's bounding box:

- ``chamfer_l1 = (mean_a d(a, ref) + mean_b d(b, rec)) / 2``; ``chamfer_l1_rel = chamfer_l1 / D``
- ``chamfer_l2 = (mean_a d(a, ref)^2 + mean_b d(b, rec)^2) / 2``; ``chamfer_l2_rel`` divides by
  ``D^2`` (squared distances in units of the squared diagonal)
- ``normal_consistency``: mean over both directions of ``|cos|`` between a sample's normal and
  the normal of the other surface at its closest point
- ``precision``: fraction of ``A`` within ``tau`` of the reference; ``recall``: fraction of ``B``
  within ``tau`` of the reconstruction; ``fscore = 2 P R / (P + R)``; ``tau_rel = tau / D``
- ``hausdorff = max(max_a d(a, ref), max_b d(b, rec))``; ``hausdorff_rel`` divides by ``D``
- ``emd``: Earth Mover's distance between random subsets of ``A`` and ``B`` of equal size
  (default 2,000), the mean distance of an exact optimal one-to-one assignment
  (``scipy.optimize.linear_sum_assignment``); ``emd_rel`` divides by ``D``
- ``input_mean`` / ``input_max`` (when input points are given): distance from the input points
  to the reconstruction; ``_rel`` variants divide by ``D``
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SDFReconError
from ..meshing.mesh import Mesh, MeshDistance, sample_surface
from ..spec import spec

#: keys of :func:`evaluate`'s result, in the order tables show them
METRIC_KEYS = ["chamfer_l1", "chamfer_l1_rel", "chamfer_l2", "chamfer_l2_rel",
               "normal_consistency", "fscore", "precision", "recall", "tau", "tau_rel",
               "hausdorff", "hausdorff_rel", "emd", "emd_rel"]


class MeshSurface:
    def __init__(self, mesh: Mesh):
        if mesh.num_faces == 0:
            from ..errors import SDFReconError

            raise SDFReconError("a surface to score has no faces (a point object or an empty "
                                "mesh); choose a mesh with faces.")
        self.mesh = mesh
        self._dist = None
        self._normals = mesh.face_normals()

    def sample(self, count: int, seed: int):
        return sample_surface(self.mesh, count, seed)

    def distance(self, points: np.ndarray):
        """(distance, unit normal of the surface at the closest point)."""
        if self._dist is None:
            self._dist = MeshDistance(self.mesh)
        d, _, face = self._dist.query(points)
        return d, self._normals[face]

    def diagonal(self) -> float:
        return self.mesh.diagonal()


@dataclass
class Sphere:
    """An analytic sphere, as an exact reference surface."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 1.0

    def sample(self, count: int, seed: int):
        rng = np.random.default_rng(seed)
        n = rng.normal(size=(count, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return np.asarray(self.center) + self.radius * n, n

    def distance(self, points: np.ndarray):
        rel = np.asarray(points, dtype=np.float64) - np.asarray(self.center)
        r = np.linalg.norm(rel, axis=1)
        normals = rel / np.maximum(r, 1e-300)[:, None]
        return np.abs(r - self.radius), normals

    def diagonal(self) -> float:
        return float(2.0 * self.radius * np.sqrt(3.0))


def as_surface(obj):
    if isinstance(obj, (MeshSurface, Sphere)):
        return obj
    if isinstance(obj, Mesh):
        return MeshSurface(obj)
    raise TypeError(f"cannot use {type(obj).__name__} as a surface")


#: memory per surface sample of :func:`evaluate` (both surfaces' samples, normals, distances
#: and the closest-point queries) and per entry of EMD's dense cost matrix (float64): the
#: growth of the measured peaks between two sample counts, with headroom (bench/safety_bench.py,
#: docs/benchmarks.md, *Data safety*, memory of the metrics)
BYTES_PER_SAMPLE = 200
BYTES_PER_EMD_PAIR = 9
#: what the imports, the mesh and its distance tree take besides
METRICS_SLACK_BYTES = 256 << 20


def evaluate_memory(samples: int, emd_samples: int) -> int:
    """The estimated peak of :func:`evaluate` with these counts, in bytes."""
    k = min(int(emd_samples), int(samples))
    return BYTES_PER_SAMPLE * int(samples) + BYTES_PER_EMD_PAIR * k * k + METRICS_SLACK_BYTES


def check_evaluate_memory(samples: int, emd_samples: int, limit_gb: float = 8.0,
                          flags=("--samples", "--emd-samples")) -> int:
    """Refuse sample counts whose memory (:func:`evaluate_memory`) exceeds ``limit_gb`` or 90 %
    of the free memory, before any work; returns the estimate. ``flags`` name the two counts
    in the message."""
    from ..meshing.grid import available_memory, format_bytes

    for name, value, least in ((flags[0], samples, 1), (flags[1], emd_samples, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise SDFReconError(f"{name} is {value}; give a whole number of at least {least}.")
    if not (isinstance(limit_gb, (int, float)) and np.isfinite(limit_gb) and limit_gb > 0):
        raise SDFReconError(f"the memory limit is {limit_gb}; give a number of GB above 0.")
    need = evaluate_memory(samples, emd_samples)
    k = min(int(emd_samples), int(samples))
    detail = (f"{format_bytes(BYTES_PER_SAMPLE * int(samples))} for {int(samples):,} samples per "
              f"surface, {format_bytes(BYTES_PER_EMD_PAIR * k * k)} for the {k:,} x {k:,} EMD "
              "matrix")
    limit = limit_gb * 1024**3
    avail = available_memory()
    if need > limit or (avail is not None and need > 0.9 * avail):
        bound = (f"the limit of {format_bytes(limit)}" if need > limit else
                 f"the {format_bytes(avail)} free")
        raise SDFReconError(f"scoring with {flags[0]} {int(samples):,} and {flags[1]} "
                            f"{int(emd_samples):,} needs about {format_bytes(need)} of memory "
                            f"({detail}), more than {bound}. Lower {flags[0]} (100,000 is "
                            f"plenty) or {flags[1]} (2,000), or raise --max-memory-gb.")
    return need


@dataclass
class EvaluationSettings:
    """How a result is scored: the one home of these defaults. The CLI's ``evaluate`` and
    ``figure``, the panel's Evaluate & Compare, figures from files or from the scene and the
    demo all read :data:`EVALUATION`."""

    samples: int = spec(100_000, "Surface samples per mesh for the metrics", min=1000,
                        max=10_000_000, label="Samples")
    emd_samples: int = spec(2000, "Points per mesh for the Earth Mover's distance (an exact "
                            "assignment, quadratic in them); 0 skips it", min=0, max=10_000,
                            label="EMD Samples")
    tau_rel: float = spec(0.01, "F-score distance threshold, as a fraction of the reference's "
                          "bounding-box diagonal", min=1e-5, max=1.0, label="F-score τ")
    seed: int = spec(0, "Sampling seed", min=0, label="Seed")


#: the defaults every caller uses
EVALUATION = EvaluationSettings()


def earth_movers_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of the optimal one-to-one matching between two equal-size point sets."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def evaluate(reconstruction, reference, samples: int = EVALUATION.samples,
             tau: float | None = None, tau_rel: float = EVALUATION.tau_rel,
             emd_samples: int = EVALUATION.emd_samples, seed: int = EVALUATION.seed,
             input_points: np.ndarray | None = None) -> dict:
    """All metrics of ``reconstruction`` against ``reference`` (each a Mesh or Sphere).

    ``tau`` is absolute; when None it is ``tau_rel`` times the reference's diagonal.
    A mesh without faces or of zero area cannot be scored: :class:`SDFReconError` says which,
    as it does for sample counts below one (EMD: below zero) and a NaN or non-positive tau.
    """
    import math

    for name, value, least in (("samples", samples, 1), ("emd_samples", emd_samples, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise SDFReconError(f"{name} is {value}; it must be a whole number of at least "
                                f"{least}.")
    for name, value in (("tau", tau), ("tau_rel", tau_rel)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise SDFReconError(f"{name} is {value}; it must be a finite distance above zero.")
    for label, obj in (("reconstruction", reconstruction), ("reference", reference)):
        if isinstance(obj, Mesh) and not obj.face_areas().sum() > 0:
            what = "has no faces" if obj.num_faces == 0 else "has zero area"
            raise SDFReconError(f"cannot evaluate: the {label} mesh {what}; metrics need a "
                                "surface (give a mesh with triangles).")
    rec, ref = as_surface(reconstruction), as_surface(reference)
    diag = ref.diagonal()
    if tau is None:
        tau = tau_rel * diag
    pa, na = rec.sample(samples, seed)
    pb, nb = ref.sample(samples, seed + 1)
    d_ab, n_ab = ref.distance(pa)
    d_ba, n_ba = rec.distance(pb)
    cos_ab = np.abs(np.einsum("ij,ij->i", na, n_ab))
    cos_ba = np.abs(np.einsum("ij,ij->i", nb, n_ba))
    precision = float(np.mean(d_ab < tau))
    recall = float(np.mean(d_ba < tau))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    out = {
        "chamfer_l1": float(0.5 * (d_ab.mean() + d_ba.mean())),
        "chamfer_l2": float(0.5 * ((d_ab**2).mean() + (d_ba**2).mean())),
        "normal_consistency": float(0.5 * (cos_ab.mean() + cos_ba.mean())),
        "fscore": float(fscore),
        "precision": precision,
        "recall": recall,
        "tau": float(tau),
        "hausdorff": float(max(d_ab.max(), d_ba.max())),
        "diagonal": float(diag),
        "samples": int(samples),
    }
    if emd_samples:
        rng = np.random.default_rng(seed + 2)
        k = min(emd_samples, samples)
        out["emd"] = earth_movers_distance(pa[rng.choice(samples, k, replace=False)],
                                           pb[rng.choice(samples, k, replace=False)])
    else:
        out["emd"] = None  # skipped (emd_samples=0); the key stays, as the JSON contract lists it
    for key in ("chamfer_l1", "hausdorff", "emd", "tau"):
        if out.get(key) is not None:
            out[key + "_rel"] = out[key] / diag
    out.setdefault("emd_rel", None)
    out["chamfer_l2_rel"] = out["chamfer_l2"] / diag**2
    if input_points is not None:
        d_in, _ = rec.distance(np.asarray(input_points, dtype=np.float64))
        out["input_mean"] = float(d_in.mean())
        out["input_max"] = float(d_in.max())
        out["input_mean_rel"] = out["input_mean"] / diag
        out["input_max_rel"] = out["input_max"] / diag
    return out


def format_metrics(m: dict) -> str:
    """A short human-readable block of the main metrics."""
    lines = [f"Chamfer-L1 {m['chamfer_l1']:.6g} ({100 * m['chamfer_l1_rel']:.3f}% of diagonal)",
             f"Chamfer-L2 {m['chamfer_l2']:.6g}",
             f"Normal consistency {m['normal_consistency']:.4f}",
             f"F-score@{100 * m['tau_rel']:.2g}% {m['fscore']:.4f} (precision "
             f"{m['precision']:.4f}, recall {m['recall']:.4f})",
             f"Hausdorff {m['hausdorff']:.6g} ({100 * m['hausdorff_rel']:.2f}%)"]
    if m.get("emd") is not None:
        lines.append(f"EMD {m['emd']:.6g} ({100 * m['emd_rel']:.3f}%)")
    if "input_mean" in m:
        lines.append(f"Input points to surface: mean {m['input_mean']:.6g}, max "
                     f"{m['input_max']:.6g}")
    return "\n".join(lines)


def parse_reference(spec: str):
    """A reference surface from a CLI string: a mesh file (.ply/.obj), ``sphere`` (unit sphere at
    the origin) or ``sphere:cx,cy,cz,r``."""
    from ..errors import SDFReconError
    from ..io.pointio import read_mesh

    text = str(spec).strip()
    if text.lower() == "sphere":
        return Sphere()
    if text.lower().startswith("sphere:"):
        try:
            cx, cy, cz, r = (float(v) for v in text.split(":", 1)[1].split(","))
        except ValueError:
            raise SDFReconError(f"reference '{text}': write sphere:cx,cy,cz,r, e.g. "
                                "sphere:0,0,0,1.") from None
        if not r > 0:
            raise SDFReconError(f"reference '{text}': the radius must be positive.")
        return Sphere((cx, cy, cz), r)
    mesh = read_mesh(text)
    if mesh.num_faces == 0:
        raise SDFReconError(f"reference '{text}' has no faces.")
    return mesh


def vertex_errors(mesh: Mesh, reference) -> np.ndarray:
    """Distance from every vertex of ``mesh`` to the reference surface."""
    return as_surface(reference).distance(mesh.vertices)[0]


#: the stops of the error colour scale, as fractions of its top: blue, white at half, red
ERROR_LEGEND_STOPS = (0.0, 0.25, 0.5, 0.75, 1.0)


def error_legend(scale: float, stops=ERROR_LEGEND_STOPS) -> list[tuple[float, tuple]]:
    """[(distance, (r, g, b, a))] of :func:`error_colors` at ``stops`` of ``scale`` (the last
    colour stands for that distance and more): the key to the colours."""
    distances = np.asarray(stops, dtype=np.float64) * scale
    colors = error_colors(distances, scale)
    return [(float(d), tuple(float(v) for v in c)) for d, c in zip(distances, colors,
                                                                   strict=True)]


def error_colors(errors: np.ndarray, scale: float) -> np.ndarray:
    """RGBA (N, 4) float colours: blue (0) through white (scale/2) to red (>= scale)."""
    t = np.clip(np.asarray(errors, dtype=np.float64) / max(scale, 1e-300), 0.0, 1.0)
    blue, white, red = np.array([0.1, 0.3, 0.9]), np.array([0.95, 0.95, 0.95]), \
        np.array([0.85, 0.1, 0.1])
    lo = t[:, None] < 0.5
    a = np.where(lo, t[:, None] * 2, (t[:, None] - 0.5) * 2)
    rgb = np.where(lo, blue + a * (white - blue), white + a * (red - white))
    return np.hstack([rgb, np.ones((len(t), 1))]).astype(np.float32)
