"""Tangent-plane signed distance (Hoppe et al. 1992): f(p) = n_j . (p - p_j), j nearest to p."""

from __future__ import annotations

import numpy as np


def mean_spacing(points: np.ndarray, progress=None) -> float:
    """Mean distance from each point to its nearest other point (duplicates are merged before
    a reconstruction, so this is not 0 for overlapping scans)."""
    from ..cloud.neighbors import knn

    d, _ = knn(points, 1, progress)
    spacing = float(np.mean(d[:, 0]))
    return spacing if spacing > 0 else float(np.max(d[:, 0]))


class TangentPlaneField:
    """The tangent-plane SDF of an oriented point cloud, as an extraction field.

    With a ``cutoff`` distance, points farther than it from every input point are reported as
    untrusted (their value is the unsigned distance; the extractor gives them the sign of their
    region and makes no faces there). This removes the phantom sheets that nearest tangent planes
    grow far from the points.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, cutoff: float | None = None,
                 far_bound: float = 0.0):
        from scipy.spatial import cKDTree

        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.normals = np.ascontiguousarray(normals, dtype=np.float64)
        self.tree = cKDTree(self.points)
        self.cutoff = cutoff if cutoff and cutoff > 0 else None
        #: untrusted points report their distance up to this bound (the extractor's largest
        #: block diagonal is enough for it to decide what to refine); beyond, the k-d tree
        #: search stops early, which is what makes far cells cheap
        self.bound = None if self.cutoff is None else max(self.cutoff, far_bound) * 1.001

    def __call__(self, q: np.ndarray):
        if self.cutoff is None:
            _, j = self.tree.query(q, k=1, workers=-1)
            f = np.einsum("ij,ij->i", q - self.points[j], self.normals[j])
            return f.astype(np.float32), None
        d, j = self.tree.query(q, k=1, workers=-1, distance_upper_bound=self.bound)
        valid = d <= self.cutoff
        f = np.empty(len(q), dtype=np.float32)
        jv = j[valid]
        f[valid] = np.einsum("ij,ij->i", q[valid] - self.points[jv], self.normals[jv])
        f[~valid] = np.minimum(d[~valid], self.bound)
        return f, valid


def cutoff_distance(points: np.ndarray, cutoff_spacings: float, voxel: float,
                    margin_voxels: float, progress=None) -> float | None:
    """The trust distance in world units (None when the cut-off is off):
    ``cutoff_spacings`` mean point spacings plus ``margin_voxels`` voxels."""
    if not cutoff_spacings or cutoff_spacings <= 0:
        return None
    return cutoff_spacings * mean_spacing(points, progress) + margin_voxels * voxel
