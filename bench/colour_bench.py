"""Colour carried onto the mesh: how faithful, per method and shape, and what it costs.

    .venv/bin/python bench/colour_bench.py [--points 10000] [--dense-points 1000000]
        [--methods tangent poisson neural occupancy sap] [--doc colour]

Each shape is coloured by a known smooth function of position (:func:`truth`: three sines of
the position scaled to the shape's box, linear RGB in [0.1, 0.9]); points are drawn on the
shape's surface with their exact normals and that colour, every method reconstructs them at
its automatic resolution, and the mean absolute error of the mesh's vertex colours against the
function at the vertices' own positions is reported (linear units, and in sRGB 8-bit steps).
A vertex that lies off the true surface by ``e`` is scored at its own position, so the error is
the transfer's, not the surface's.

- **Validation**: the number of nearest points blended (``k``) and the search's tolerance
  (``eps``) are chosen on the rounded box only (``--val-shape``), which is not among the
  reported shapes: the fewest neighbours, then the loosest search, whose mean error is within
  :data:`STEP_MARGIN` of an 8-bit step of the best exact search (the transfer's cost grows with
  k and falls with eps); the bench says whether the package's ``TRANSFER_K`` and
  ``TRANSFER_EPS`` are the ones chosen.
- **Test**: the bunny (the shipped ground truth), the torus and the stick figure
  (core.data.shapes), which no choice saw.
- **Cost**: ``--dense-points`` points on the bunny, Poisson at its defaults, reconstructed
  with colour and without (same process, one run each); the colour step's own seconds
  (``timings["attributes"]``) against the whole reconstruction's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import SHARED, machine, table, update_doc, write_record

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import attributes as attrs
from blender_sdf_recon.core.data import shapes
from blender_sdf_recon.core.io import meshio

TEST_SHAPES = ("bunny", "torus", "thin_figure")
#: k is the fewest neighbours whose mean validation error is within this many sRGB 8-bit steps
#: of the best k's
STEP_MARGIN = 0.1


def reference(name: str) -> core.Mesh:
    if name == "bunny":
        return meshio.read_any_mesh(SHARED / "bunny_gt.ply")
    return shapes.reference_mesh(name, resolution=192)


def truth(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The known colour (linear RGB) at positions ``p`` of a shape whose box is lo..hi."""
    u = 2.0 * (p - lo) / np.maximum(hi - lo, 1e-12) - 1.0
    c = np.stack([np.sin(3.0 * u[:, 0]), np.cos(2.5 * u[:, 1] + u[:, 2]),
                  np.sin(2.0 * u[:, 2] - 1.5 * u[:, 0])], axis=1)
    return (0.5 + 0.4 * c).astype(np.float32)


def cloud_of(name: str, count: int, seed: int):
    mesh = reference(name)
    pts, nrm = core.sample_surface(mesh, count, seed)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    return pts, nrm, lo, hi


def colour_error(result, lo, hi) -> tuple[float, float]:
    got = result.mesh.attributes["color"]
    want = truth(result.mesh.vertices, lo, hi)
    linear = float(np.abs(got - want).mean())
    srgb = float(np.abs(attrs.linear_to_srgb(got) - attrs.linear_to_srgb(want)).mean() * 255)
    return linear, srgb


def settings_for(method: str) -> core.ReconstructionSettings:
    return core.ReconstructionSettings(method=method)


def choose_transfer(ns) -> tuple[int, float, list[list]]:
    """k, then the search tolerance eps, on the validation shape: the fewest neighbours, then
    the loosest search, whose mean error (over tangent and Poisson) stays within
    STEP_MARGIN of an 8-bit step of the best k's exact search."""
    pts, nrm, lo, hi = cloud_of(ns.val_shape, ns.points, seed=100)
    colours = truth(pts, lo, hi)
    results = [core.reconstruct(pts, nrm, settings_for(m), attributes={"color": colours})
               for m in ("tangent", "poisson")]
    rows = []

    def score(k, eps) -> float:
        errors = []
        for method, result in zip(("tangent", "poisson"), results, strict=True):
            local = result.mesh.vertices - result.origin
            spacing = result.stats["attributes"]["spacing"]
            result.mesh.attributes = attrs.transfer(result.points - result.origin,
                                                    result.attributes, local, spacing, k=k,
                                                    eps=eps)
            err = colour_error(result, lo, hi)
            rows.append([ns.val_shape, method, k, f"{eps:g}", f"{err[0]:.4f}", f"{err[1]:.2f}"])
            errors.append(err[1])
        return float(np.mean(errors))

    exact = {k: score(k, 0.0) for k in (1, 3, 6, 12, 24)}
    limit = min(exact.values()) + STEP_MARGIN
    # the transfer's cost grows with k and falls with eps; a tenth of a step cannot be seen
    k = min(k for k, e in exact.items() if e <= limit)
    eps = 0.0
    for candidate in (0.3, 0.6, 1.0, 2.0, 4.0):
        if score(k, candidate) <= limit:
            eps = candidate
        else:
            break
    return k, eps, rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--dense-points", type=int, default=1_000_000)
    parser.add_argument("--methods", nargs="+",
                        default=["tangent", "poisson", "neural", "occupancy", "sap"])
    parser.add_argument("--val-shape", default="rounded_box")
    parser.add_argument("--doc", default=None, help="docs/benchmarks.md section to write")
    ns = parser.parse_args()
    print(machine(), flush=True)

    k, eps, val_rows = choose_transfer(ns)
    val_md = table(["validation shape", "method", "k", "eps", "colour error (linear)",
                    "error (sRGB 8-bit steps)"], val_rows)
    print(val_md, flush=True)
    same = k == attrs.TRANSFER_K and eps == attrs.TRANSFER_EPS
    print(f"chosen on {ns.val_shape}: k = {k}, eps = {eps:g}; the package's TRANSFER_K = "
          f"{attrs.TRANSFER_K}, TRANSFER_EPS = {attrs.TRANSFER_EPS:g} "
          f"({'the same' if same else 'DIFFERENT: change them'})", flush=True)

    rows, data = [], {"k_chosen": k, "transfer_k": attrs.TRANSFER_K, "eps_chosen": eps,
                      "transfer_eps": attrs.TRANSFER_EPS, "accuracy": []}
    for shape in TEST_SHAPES:
        pts, nrm, lo, hi = cloud_of(shape, ns.points, seed=0)
        colours = truth(pts, lo, hi)
        for method in ns.methods:
            if core.methods.get(method).missing():
                rows.append([shape, method, "–", "–", "–", "needs " +
                             ", ".join(core.methods.get(method).missing())])
                continue
            t0 = time.perf_counter()
            result = core.reconstruct(pts, nrm, settings_for(method),
                                      attributes={"color": colours})
            seconds = time.perf_counter() - t0
            err = colour_error(result, lo, hi)
            share = result.timings.get("attributes", 0.0) / max(result.timings["total"], 1e-9)
            rows.append([shape, method, f"{result.mesh.num_vertices:,}", f"{err[0]:.4f}",
                         f"{err[1]:.2f}", f"{100 * share:.1f} %"])
            data["accuracy"].append({"shape": shape, "method": method, "linear": err[0],
                                     "srgb8": err[1], "seconds": seconds,
                                     "vertices": result.mesh.num_vertices})
            print(rows[-1], flush=True)
    acc_md = table(["shape", "method", "vertices", "colour error (linear)",
                    "error (sRGB 8-bit steps)", "colour's share of the time"], rows)
    print(acc_md, flush=True)

    pts, nrm, lo, hi = cloud_of("bunny", ns.dense_points, seed=0)
    colours = truth(pts, lo, hi)
    base = core.reconstruct(pts, nrm, settings_for("poisson"))
    coloured = core.reconstruct(pts, nrm, settings_for("poisson"), attributes={"color": colours})
    step = coloured.timings["attributes"]
    cost_rows = [[f"{ns.dense_points:,}", "poisson (defaults)", f"{coloured.mesh.num_vertices:,}",
                  f"{base.timings['total']:.2f}", f"{coloured.timings['total']:.2f}",
                  f"{step:.2f}", f"{100 * step / base.timings['total']:.1f} %"]]
    data["cost"] = {"points": ns.dense_points, "without": base.timings["total"],
                    "with": coloured.timings["total"], "step": step,
                    "vertices": coloured.mesh.num_vertices}
    cost_md = table(["points", "method", "vertices", "s without colour", "s with colour",
                     "colour step s", "step / reconstruction"], cost_rows)
    print(cost_md, flush=True)
    md = (f"Weighting: each vertex gets the mean of its k nearest points' linear colours, "
          f"weights 1/(d² + s²) (s: the cloud's typical spacing), the neighbours found by a "
          f"search approximate within (1 + eps) of the true distances. Chosen on the "
          f"validation shape ({ns.val_shape}): the fewest neighbours, then the loosest "
          f"search, within {STEP_MARGIN} of an 8-bit step of the best exact search: "
          f"**k = {k}, eps = {eps:g}** (the package uses {attrs.TRANSFER_K} and "
          f"{attrs.TRANSFER_EPS:g}).\n\n"
          f"{val_md}\n\n{ns.points:,} points per shape, each method at its automatic "
          f"resolution (test shapes, never used for a choice):\n\n{acc_md}\n\nCost at "
          f"{ns.dense_points:,} points (bunny, one run each, same process):\n\n{cost_md}\n")
    if ns.doc:
        update_doc(ns.doc, md, data)
    else:
        write_record("colour-scratch", md, data)


if __name__ == "__main__":
    main()
