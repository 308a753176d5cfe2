"""Open3D's screened Poisson (and its normal estimation), run inside the Open3D bench venv.

Not part of the add-on and not imported by it: ``bench/setup_open3d.sh`` builds
``.venv-open3d`` and ``common.open3d_poisson`` runs this file there in a subprocess, so the
project's own environment never needs Open3D.

    .venv-open3d/bin/python bench/open3d_worker.py IN.npz OUT.npz [--depth D] [--trim Q]
    .venv-open3d/bin/python bench/open3d_worker.py --check

IN holds ``points`` (N, 3), optionally ``normals`` (N, 3), ``depth``, ``k`` and
``density_quantile``; ``--depth`` and ``--trim`` override the file's (so one IN serves several
depths, each run in its own process for bench/dense_bench.py's peak memory). Without normals,
they are estimated the classic Open3D way: PCA over the k nearest neighbours, then
``orient_normals_consistent_tangent_plane(k)`` (Hoppe's spanning tree), flipped as a whole so
they enclose a positive volume. OUT holds ``vertices``, ``triangles``, ``normals`` (the ones
used) and ``seconds`` (the Poisson solve alone) and ``estimate_seconds``, and ``trimmed`` (the
vertices removed). A density quantile above 0 removes the vertices whose Open3D density (how
many input points support them) is below that quantile, the usual way of cutting
away the surface Poisson invents far from the points; 0 (the default, what the other benches
score) keeps Open3D's mesh whole.
"""

import ctypes
import pathlib
import sys
import time

import numpy as np


def _load_open3d():
    # The Open3D wheel links libusb, which this machine lacks; the libusb-package wheel ships
    # one. Loaded globally first, the dynamic linker finds it by its soname.
    try:
        import libusb_package

        lib = pathlib.Path(libusb_package.__file__).parent / "libusb-1.0.so"
        if lib.exists():
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    except ImportError:
        pass
    import open3d

    return open3d


def main(src: str, dst: str, depth: int | None = None, trim: float | None = None) -> None:
    o3d = _load_open3d()
    data = np.load(src)
    points = data["points"].astype(np.float64)
    if depth is None:
        depth = int(data["depth"]) if "depth" in data else 8
    if trim is None:
        trim = float(data["density_quantile"]) if "density_quantile" in data else 0.0
    k = int(data["k"]) if "k" in data else 8
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    est_sec = 0.0
    if "normals" in data:
        pcd.normals = o3d.utility.Vector3dVector(data["normals"].astype(np.float64))
    else:
        t0 = time.perf_counter()
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
        pcd.orient_normals_consistent_tangent_plane(k)
        normals = np.asarray(pcd.normals)
        if np.einsum("ij,ij->", points - points.mean(axis=0), normals) < 0:
            pcd.normals = o3d.utility.Vector3dVector(-normals)
        est_sec = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    sec = time.perf_counter() - t0
    trimmed = 0
    if trim > 0:
        densities = np.asarray(densities)
        low = densities < np.quantile(densities, trim)
        trimmed = int(low.sum())
        mesh.remove_vertices_by_mask(low)
    np.savez(dst, vertices=np.asarray(mesh.vertices), triangles=np.asarray(mesh.triangles),
             normals=np.asarray(pcd.normals), seconds=sec, estimate_seconds=est_sec,
             version=o3d.__version__, trimmed=trimmed, depth=depth)


if __name__ == "__main__":
    if sys.argv[1:] == ["--check"]:
        print("Open3D", _load_open3d().__version__, "imports")
    else:
        import argparse

        parser = argparse.ArgumentParser()
        parser.add_argument("src")
        parser.add_argument("dst")
        parser.add_argument("--depth", type=int)
        parser.add_argument("--trim", type=float, help="density quantile to remove (0: none)")
        ns = parser.parse_args()
        main(ns.src, ns.dst, ns.depth, ns.trim)
