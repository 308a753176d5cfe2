"""Nearest-neighbour queries that can be cancelled.

One ``cKDTree.query`` over millions of points runs for minutes without returning to Python, so
a cancel request waits until it ends (a neural job on 5 M points spent 19 minutes in one).
These helpers query in blocks of :data:`BLOCK` points and call ``progress.check()`` between
blocks (well under a second apart), so every caller stops promptly.
"""

from __future__ import annotations

import numpy as np

#: points per query block: ~0.05-0.2 s each for k <= 10 on one core
BLOCK = 1 << 16


def query(tree, points: np.ndarray, k: int = 1, progress=None, block: int = BLOCK,
          phase: str | None = None, span=(0.0, 1.0), **kw):
    """``tree.query(points, k, **kw)`` in blocks, checking ``progress`` for a cancel between
    them (and, with ``phase``, reporting the share done within ``span`` of it); returns
    (distances, indices) shaped like the one-shot query's."""
    points = np.asarray(points)
    n = len(points)
    kw.setdefault("workers", -1)
    if n <= block:
        if progress is not None:
            progress.check()
        return tree.query(points, k=k, **kw)
    shape = (n,) if k == 1 else (n, k)
    d = np.empty(shape, dtype=np.float64)
    i = np.empty(shape, dtype=np.intp)
    for start in range(0, n, block):
        if progress is not None:
            progress.check()
            if phase is not None:
                progress.update(phase, span[0] + (span[1] - span[0]) * start / n,
                                detail=f"neighbours: {start:,} of {n:,} points")
        d[start:start + block], i[start:start + block] = tree.query(
            points[start:start + block], k=k, **kw)
    return d, i


def knn(points: np.ndarray, k: int, progress=None, tree=None, phase: str | None = None,
        span=(0.0, 1.0)):
    """Distances and indices of each point's ``k`` nearest other points (itself excluded),
    ascending; ``k`` is capped at ``len(points) - 1``."""
    from scipy.spatial import cKDTree

    k = int(min(k, len(points) - 1))
    if k < 1:
        return np.empty((len(points), 0)), np.empty((len(points), 0), dtype=np.intp)
    tree = cKDTree(points) if tree is None else tree
    d, idx = query(tree, points, k=k + 1, progress=progress, phase=phase, span=span)
    return d[:, 1:], idx[:, 1:]
