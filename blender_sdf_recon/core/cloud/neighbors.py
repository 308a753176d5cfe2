"""Nearest-neighbour queries that can be cancelled.

One ``cKDTree.query`` over millions of points runs for minutes without returning to Python, so
a cancel request waits until it ends (docs/benchmarks.md, *Measurements quoted in the code*).
These helpers query in blocks of :data:`BLOCK` points and call ``progress.check()`` between
blocks (well under a second apart), so every caller stops promptly.
"""

from __future__ import annotations

import numpy as np

#: points per query block: a small fraction of a second each for k <= 10 on one core
#: (docs/benchmarks.md, *Measurements quoted in the code*)
BLOCK = 1 << 16


def query(tree, points: np.ndarray, k: int = 1, progress=None, block: int = BLOCK,
          phase: str | None = None, span=(0.0, 1.0), order: np.ndarray | None = None, **kw):
    """``tree.query(points, k, **kw)`` in blocks, checking ``progress`` for a cancel between
    them (and, with ``phase``, reporting the share done within ``span`` of it); returns
    (distances, indices) shaped like the one-shot query's. ``order``: a permutation of the
    rows to ask them in (results still by row): neighbouring rows one after another keep the
    tree's nodes in cache (a self-query in the tree's own order is clearly faster on a dense
    scan: docs/benchmarks.md, *Dense scans*)."""
    points = np.asarray(points)
    n = len(points)
    kw.setdefault("workers", -1)
    if n <= block and order is None:
        if progress is not None:
            progress.check()
        return tree.query(points, k=k, **kw)
    shape = (n,) if k == 1 else (n, k)
    d = touched(shape, np.float64, progress, block)
    i = touched(shape, np.intp, progress, block)
    for start in range(0, n, block):
        if progress is not None:
            progress.check()
            if phase is not None:
                progress.update(phase, span[0] + (span[1] - span[0]) * start / n,
                                detail=f"neighbours: {start:,} of {n:,} points")
        rows = slice(start, start + block) if order is None else order[start:start + block]
        d[rows], i[rows] = tree.query(points[rows], k=k, **kw)
    return d, i


def touched(shape, dtype, progress=None, block: int = BLOCK) -> np.ndarray:
    """``np.empty(shape, dtype)`` with its memory written in blocks of ``block`` rows, checking
    ``progress`` for a cancel between them. A process's first touch of fresh memory can be
    slow on the 2-core VM the tests run on, and all of it fell inside the first query block
    when that block's rows (in the tree's order) lie all over the output, so a cancel waited
    that long (docs/benchmarks.md, *How soon a cancel is seen*). Touched in order, the same
    cost comes in cancellable pieces."""
    out = np.empty(shape, dtype=dtype)
    for start in range(0, len(out), block):
        if progress is not None:
            progress.check()
        out[start:start + block] = 0
    return out


def gather(array: np.ndarray, rows: np.ndarray, progress=None, block: int = BLOCK):
    """``array[rows]`` in blocks of ``block`` rows, checking ``progress`` for a cancel between
    them (a one-shot gather of a dense scan's neighbour lists into fresh memory was one of
    the long stretches in docs/benchmarks.md, *How soon a cancel is seen*)."""
    out = touched((len(rows),) + array.shape[1:], array.dtype, progress, block)
    for start in range(0, len(rows), block):
        if progress is not None:
            progress.check()
        out[start:start + block] = array[rows[start:start + block]]
    return out


def tree_of(points: np.ndarray, progress=None):
    """A k-d tree for many queries: built by sliding midpoints (``balanced_tree=False``),
    faster to build on a dense scan than the median split and as fast to ask
    (docs/benchmarks.md, *Dense scans*). With ``progress``, a cancel during the build is seen
    at once (the build itself runs on; see :func:`.progress.cancellable`)."""
    from scipy.spatial import cKDTree

    from ..progress import cancellable

    return cancellable(progress, cKDTree, points, balanced_tree=False, compact_nodes=False)


def knn(points: np.ndarray, k: int, progress=None, tree=None, phase: str | None = None,
        span=(0.0, 1.0)):
    """Distances and indices of each point's ``k`` nearest other points (itself excluded),
    ascending; ``k`` is capped at ``len(points) - 1``."""
    k = int(min(k, len(points) - 1))
    if k < 1:
        return np.empty((len(points), 0)), np.empty((len(points), 0), dtype=np.intp)
    tree = tree_of(points, progress) if tree is None else tree
    # asked in the tree's leaf order (its points, so neighbours in turn); any permutation of
    # the rows gives the same results, so a tree of other points of the same count is safe
    order = tree.indices if tree.n == len(points) else None
    d, idx = query(tree, points, k=k + 1, progress=progress, phase=phase, span=span,
                   order=order)
    return d[:, 1:], idx[:, 1:]
