"""Procedural test shapes with exact signed distance functions, and oriented point clouds on them.

Used to generate the project's own data (``data/generate.py``), tests and benchmarks on clouds the
methods were not tuned on. Points are area-uniform: the zero set is meshed finely, sampled by
area, then projected onto the exact surface; normals are the normalised SDF gradient.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SDF = Callable[[np.ndarray], np.ndarray]


def sphere(center=(0.0, 0.0, 0.0), radius=1.0) -> SDF:
    c = np.asarray(center, dtype=np.float64)
    return lambda p: np.linalg.norm(p - c, axis=1) - radius


def capsule(a, b, radius) -> SDF:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ab = b - a
    denom = float(ab @ ab)

    def f(p):
        t = np.clip((p - a) @ ab / denom, 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - radius
    return f


def torus(major=0.7, minor=0.25) -> SDF:
    def f(p):
        q = np.linalg.norm(p[:, :2], axis=1) - major
        return np.sqrt(q**2 + p[:, 2] ** 2) - minor
    return f


def rounded_box(half=(0.8, 0.5, 0.35), radius=0.12) -> SDF:
    h = np.asarray(half, dtype=np.float64) - radius

    def f(p):
        q = np.abs(p) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        return outside + inside - radius
    return f


def union(*parts: SDF) -> SDF:
    return lambda p: np.min(np.stack([f(p) for f in parts]), axis=0)


def thin_figure(limb_radius: float = 0.025) -> SDF:
    """A stick figure: a body, a head and four limbs far thinner than the body (and, at 1,000
    points, thinner than the point spacing: the case where nearest tangent planes go wrong)."""
    r = limb_radius
    return union(
        capsule((0, 0, -0.25), (0, 0, 0.35), 0.22),        # body
        sphere((0, 0, 0.75), 0.17),                        # head
        capsule((-0.15, 0, 0.25), (-0.85, 0, 0.6), r),     # arms
        capsule((0.15, 0, 0.25), (0.85, 0, 0.6), r),
        capsule((-0.1, 0, -0.35), (-0.35, 0, -1.0), r),    # legs
        capsule((0.1, 0, -0.35), (0.35, 0, -1.0), r),
    )


SHAPES: dict[str, Callable[[], SDF]] = {
    "sphere": sphere,
    "torus": torus,
    "rounded_box": rounded_box,
    "thin_figure": thin_figure,
}
#: a box that surely contains each shape
BOUNDS = {"sphere": 1.1, "torus": 1.0, "rounded_box": 0.9, "thin_figure": 1.1}
#: open surfaces, each a part of a closed shape: (shape, which of its points belong), as
#: data/generate.py samples them and as their references are cut (open_reference_mesh)
OPEN: dict[str, tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "hemisphere_open": ("sphere", lambda p: p[:, 2] > 0),
}


def gradient(f: SDF, p: np.ndarray, h: float = 1e-5) -> np.ndarray:
    g = np.empty_like(p)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        g[:, a] = (f(p + e) - f(p - e)) / (2 * h)
    return g


def sample(name_or_sdf, count: int, seed: int = 0, bound: float | None = None,
           resolution: int = 160, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform points on the zero set of an SDF, with outward unit normals.

    ``noise``: standard deviation of Gaussian noise added to positions (normals unchanged).
    """
    from ..meshing.extract import extract_dense
    from ..meshing.grid import Grid
    from ..meshing.mesh import sample_surface

    if isinstance(name_or_sdf, str):
        f = SHAPES[name_or_sdf]()
        bound = BOUNDS[name_or_sdf] if bound is None else bound
    else:
        f = name_or_sdf
        bound = 1.5 if bound is None else bound
    spacing = 2 * bound / resolution
    grid = Grid((-bound, -bound, -bound), spacing, (resolution + 1,) * 3)
    mesh, _ = extract_dense(lambda q: (f(q).astype(np.float32), None), grid)
    pts, _ = sample_surface(mesh, count, seed)
    for _ in range(3):  # Newton steps onto the exact surface
        g = gradient(f, pts)
        pts = pts - (f(pts) / np.maximum((g**2).sum(axis=1), 1e-12))[:, None] * g
    normals = gradient(f, pts)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    if noise:
        pts = pts + np.random.default_rng(seed + 1).normal(scale=noise, size=pts.shape)
    return pts, normals


def open_reference_mesh(name: str, resolution: int = 256):
    """The reference of an open surface of ``OPEN``: the faces of its closed shape's reference
    whose centres belong to it (a closed reconstruction of it is then charged for the surface
    it invents across the opening)."""
    from ..meshing.mesh import Mesh

    shape, keep = OPEN[name]
    closed = reference_mesh(shape, resolution)
    faces = closed.faces[keep(closed.triangles().mean(axis=1))]
    used, inverse = np.unique(faces, return_inverse=True)
    return Mesh(closed.vertices[used], inverse.reshape(-1, 3))


def reference_mesh(name_or_sdf, resolution: int = 256, bound: float | None = None):
    """A fine marching-cubes mesh of the shape, as a reference surface for metrics."""
    from ..meshing.extract import extract_adaptive
    from ..meshing.grid import Grid

    if isinstance(name_or_sdf, str):
        f = SHAPES[name_or_sdf]()
        bound = BOUNDS[name_or_sdf] if bound is None else bound
    else:
        f = name_or_sdf
        bound = 1.5 if bound is None else bound
    spacing = 2 * bound / resolution
    grid = Grid((-bound, -bound, -bound), spacing, (resolution + 1,) * 3)
    mesh, _ = extract_adaptive(lambda q: (f(q).astype(np.float32), None), grid)
    return mesh
