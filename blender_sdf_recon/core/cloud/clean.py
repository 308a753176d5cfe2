"""A cloud made fit for a reconstruction: local coordinates, no duplicates, no outliers.

Real scans arrive georeferenced (x ~ 5e5, y ~ 4e6 and beyond), with overlapping passes that put
every point there twice, and with stray points far from the surface. Each breaks a
reconstruction silently: float32 vertices lose the offset's digits, a zero mean spacing shrinks
the tangent cut-off to nothing, one point at 1e7 sizes the grid so that the object falls into a
few cells. :func:`clean` fixes all three before anything else looks at the points:

* **Local origin.** Everything runs on ``points - origin`` (the centre of the cleaned points'
  bounding box, float64); results get the origin back at the end, in float64.
* **Duplicates.** Points closer than :data:`MERGE_FRACTION` of the cloud's (robust) diagonal
  are merged into one, at their mean, with their summed normal (the first one's where they
  cancel).
* **Outliers** (on by default): statistical outlier removal (a point whose mean distance to its
  :data:`K` nearest neighbours is far above the cloud's typical one, judged with the median and
  the median absolute deviation so that the outliers cannot hide themselves), and small groups
  of points detached from the rest and outside its bounding box. With removal off, a bounding
  box dominated by such points is reported in a warning (``report["warning"]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import NoSurfaceError
from .neighbors import BLOCK, knn, query

#: neighbours per point for the outlier statistics and the duplicate search
K = 8
#: points closer than this fraction of the typical distance to the K-th neighbour, or of the
#: robust diagonal (where duplicates fill every neighbour list), are one point
MERGE_SPACING = 1e-3
MERGE_FRACTION = 1e-5
#: a point is an outlier when its mean neighbour distance exceeds this many times the median
#: one and the median plus SOR_MADS median absolute deviations (both must hold)
SOR_FACTOR = 5.0
SOR_MADS = 10.0
#: detached groups: linked by neighbour edges up to LINK times the typical distance; a group is
#: dropped when it holds at most DETACHED_FRACTION of the points and lies outside the main
#: group's bounding box grown by BOX_MARGIN of its diagonal
LINK = 4.0
DETACHED_FRACTION = 0.05
BOX_MARGIN = 0.1
#: a bounding box this many times the size it has without the detected outliers is "dominated"
DOMINATED = 2.0
#: a box wider than this cannot be measured: squared distances across it overflow float64
#: (1e308), and the neighbour searches then return no neighbour at all
MEASURABLE = 1e150


@dataclass
class Cleaned:
    """The points to reconstruct, in local coordinates (``points + origin`` is the world)."""

    points: np.ndarray
    normals: np.ndarray | None
    origin: np.ndarray
    report: dict = field(default_factory=dict)
    #: (N,) each point's mean distance to its K nearest others, when the cleaned points are
    #: the ones that query was made on (nothing dropped after it); None otherwise. Poisson's
    #: area weights are exactly this (K is theirs), so a 1 M-point job skips a second query.
    mean_neighbour_distance: np.ndarray | None = None
    #: (N,) bool, where outlier removal was off and found far points that it kept: the other
    #: points, which say whether the cloud is flat (one far point makes any cloud look like a
    #: line to a whole-cloud SVD); None when every point is an inlier
    inliers: np.ndarray | None = None
    #: the per-point attributes (colour, intensity) of the cleaned points: merged duplicates
    #: get their group's mean (:func:`.attributes.merge`), dropped outliers lose theirs
    attributes: dict = field(default_factory=dict)

    def world(self, local: np.ndarray) -> np.ndarray:
        return np.asarray(local, dtype=np.float64) + self.origin


def robust_diagonal(points: np.ndarray) -> float:
    """The diagonal of the box between the 1st and 99th percentiles on every axis (what a few
    stray points cannot inflate), or the full box when that is degenerate."""
    sample = points[:: max(1, len(points) // 200_000)]
    lo, hi = np.quantile(sample, [0.01, 0.99], axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0:
        diag = float(np.linalg.norm(sample.max(axis=0) - sample.min(axis=0)))
    return diag


def _components(idx: np.ndarray, linked: np.ndarray, check=None) -> tuple[int, np.ndarray]:
    """Connected components of the graph whose edges are ``i -> idx[i, j]`` where
    ``linked[i, j]``: an (N, k) CSR matrix built in place, unlinked entries pointing at their
    own row (a self-loop changes no component), so no edge list is ever materialised.
    ``check``: called (to raise on a cancel) before the one scipy call that cannot stop."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    n, k = idx.shape
    index = np.int32 if n < 2**31 - 1 else np.int64
    own = np.arange(n, dtype=index)[:, None]
    cols = np.where(linked & (idx < n), idx, own).astype(index, copy=False).ravel()
    if check is not None:
        check()
    indptr = np.arange(0, n * k + 1, k, dtype=np.int64 if n * k >= 2**31 else index)
    # float64 weights: connected_components converts any other type to float64 first, a
    # conversion that cost most of the call on a dense scan and cannot be cancelled
    # (docs/benchmarks.md, *How soon a cancel is seen*)
    graph = csr_matrix((np.ones(n * k), cols, indptr), shape=(n, n))
    return connected_components(graph, directed=False)


def merge_duplicates(points, normals, eps: float, d=None, idx=None, progress=None,
                     labels_out: list | None = None):
    """Merge points closer than ``eps``: (points, normals, how many were merged away). ``d``,
    ``idx``: a neighbour query already made on ``points``; ``labels_out``: a list that gets
    the new index of every input point (when any were merged)."""
    n = len(points)
    if d is None:
        d, idx = knn(points, K, progress)
    close = d <= eps
    if not close.any():
        return points, normals, 0
    if close.sum() < n // 8:  # few duplicates: a graph of their edges only (same groups)
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        rows, cols = np.nonzero(close)
        ends = idx[rows, cols]
        ok = ends < n
        graph = coo_matrix((np.ones(int(ok.sum()), dtype=np.int8), (rows[ok], ends[ok])),
                           shape=(n, n)).tocsr()
        count, labels = connected_components(graph, directed=False)
    else:
        count, labels = _components(idx, close)
    if progress is not None:  # each step below is long on a dense scan (docs/benchmarks.md,
        # *Measurements quoted in the code*)
        progress.check()
    # number the groups by their first point, so the output keeps the input's order
    first = np.full(count, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    order = np.argsort(first)
    rank = np.empty(count, dtype=np.int64)
    rank[order] = np.arange(count)
    labels = rank[labels]
    first = first[order]
    if labels_out is not None:
        labels_out.append(labels)
    sizes = np.bincount(labels, minlength=count).astype(np.float64)

    def sums(values):  # per group, an axis at a time with a cancel check between (each is
        out = np.empty((count, 3))  # long on a dense scan: docs/benchmarks.md, *Measurements*)
        for a in range(3):
            if progress is not None:
                progress.check()
            out[:, a] = np.bincount(labels, weights=values[:, a], minlength=count)
        return out

    merged = sums(points) / sizes[:, None]
    merged_normals = None
    if normals is not None:
        total = sums(normals)
        if progress is not None:
            progress.check()
        length = np.linalg.norm(total, axis=1)
        cancel = length < 1e-6 * sizes  # opposite normals on the same spot: keep the first
        total[cancel] = normals[first[cancel]]
        length[cancel] = np.linalg.norm(total[cancel], axis=1)
        merged_normals = total / length[:, None]
    return merged, merged_normals, n - count


def requery_after_merge(points, d, idx, labels, progress=None):
    """The K-neighbour query on the merged ``points``, from the one made before merging (``d``,
    ``idx``, and ``labels``: each old point's new index): rows whose point and neighbours are
    all unmerged keep their lists (renumbered), unless a merged point now lies within their K-th
    distance; only the others are asked again. The same neighbour sets as a fresh query (the
    order of exactly equal distances aside), for a fraction of its cost when few points merged;
    a fresh query when many did."""
    from .neighbors import gather, tree_of

    n_old, n_new = len(labels), len(points)
    sizes = np.bincount(labels, minlength=n_new)
    if (sizes > 1).sum() > 0.05 * n_new:
        return knn(points, K, progress)
    # "no neighbour" is index n_old: it maps to False here, and its row is asked again below
    multi = np.zeros(n_old + 1, dtype=bool)
    multi[:n_old] = sizes[labels] > 1
    first = np.full(n_new, n_old, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n_old))
    # the (N, K) steps in blocks with a cancel check between them (at once, each was one of
    # the longest stretches without a check: docs/benchmarks.md, *How soon a cancel is seen*)
    old_idx = gather(idx, first, progress, BLOCK)
    new_d = gather(d, first, progress, BLOCK)
    again = multi[first] | (sizes > 1) | ~np.isfinite(new_d[:, -1])
    for start in range(0, n_new, BLOCK):
        if progress is not None:
            progress.check()
        again[start:start + BLOCK] |= multi[old_idx[start:start + BLOCK]].any(axis=1)
    if progress is not None:
        progress.check()
    tree = tree_of(points, progress)
    merged_at = np.nonzero(sizes > 1)[0]
    if len(merged_at):
        # rows that a merged point now lies within the K-th distance of: the points within
        # a radius of a merged point (a ball query per merged point, not a query per row),
        # then each row's own distance; rows whose K-th distance exceeds the radius (a few
        # times the typical one) are asked again anyway, so the balls stay small
        kth = new_d[:, -1]
        settled = kth[~again]
        radius = 4.0 * float(np.median(settled)) if len(settled) else 0.0
        again |= ~(kth <= radius)
        near = tree.query_ball_point(points[merged_at], r=radius, workers=-1,
                                     return_sorted=False)
        cand = np.unique(np.concatenate([np.asarray(c, dtype=np.int64) for c in near]))
        if len(cand):
            gap, _ = tree_of(points[merged_at]).query(points[cand], k=1, workers=-1)
            again[cand[gap <= new_d[cand, -1]]] = True
    new_idx = old_idx  # renumbered in place, block by block
    for start in range(0, n_new, BLOCK):
        if progress is not None:
            progress.check()
        part = new_idx[start:start + BLOCK]
        np.minimum(part, n_old - 1, out=part)
        part[...] = labels[part]
    del old_idx
    rows = np.nonzero(again)[0]
    if len(rows):
        k = int(min(K, n_new - 1))
        dd, ii = query(tree, points[rows], k=k + 1, progress=progress)
        new_d[rows, :k], new_idx[rows, :k] = dd[:, 1:], ii[:, 1:]
    return new_d, new_idx


def outlier_mask(points, d, idx, progress=None):
    """(statistical outliers, detached groups, typical spacing) for ``points`` and their
    neighbour distances ``d`` / indices ``idx``; ``progress`` is checked for a cancel between
    the steps."""
    check = progress.check if progress is not None else (lambda: None)
    n = len(points)
    with np.errstate(over="ignore", invalid="ignore"):
        mean_d = d.mean(axis=1)
    finite = np.isfinite(mean_d)
    typical = float(np.median(mean_d[finite])) if finite.any() else 0.0
    mad = float(np.median(np.abs(mean_d[finite] - typical))) if finite.any() else 0.0
    limit = max(SOR_FACTOR * typical, typical + SOR_MADS * 1.4826 * mad)
    sor = ~(mean_d <= limit)  # NaN and inf distances count as outliers
    detached = np.zeros(n, dtype=bool)
    if typical > 0 and n > 2 * K:
        # the tree reports "no neighbour" as index n (distance inf) for far-out coordinates
        check()
        linked = (d <= LINK * typical) & ~sor[:, None] & ~sor[np.minimum(idx, n - 1)]
        check()
        count, labels = _components(idx, linked, check)
        check()
        if count > 1:
            sizes = np.bincount(labels[~sor], minlength=count)
            main = int(np.argmax(sizes))
            core = (labels == main) & ~sor
            lo, hi = points[core].min(axis=0), points[core].max(axis=0)
            margin = BOX_MARGIN * float(np.linalg.norm(hi - lo))
            lo, hi = lo - margin, hi + margin
            inside = ((points >= lo) & (points <= hi)).all(axis=1)
            # a group touching the main box is a part of the object, not an outlier
            touches = np.bincount(labels[inside], minlength=count) > 0
            small = sizes <= DETACHED_FRACTION * n
            drop = small & ~touches
            drop[main] = False
            detached = drop[labels] & ~sor
    return sor, detached, typical


def clean(points: np.ndarray, normals: np.ndarray | None, remove_outliers: bool = True,
          progress=None, attributes: dict | None = None) -> Cleaned:
    """Local coordinates, duplicates merged, outliers removed (or, with ``remove_outliers``
    off, a warning when they dominate the bounding box). See the module docstring.
    ``attributes``: per-point arrays (:mod:`.attributes`) that follow the points."""
    from . import attributes as attrs

    attributes = dict(attributes or {})
    points = np.asarray(points, dtype=np.float64)
    n_input = len(points)
    base = np.median(points, axis=0)  # robust: a point at 1e308 cannot move it
    with np.errstate(over="ignore", invalid="ignore"):
        local = points - base
    report = {"input_points": n_input}
    if n_input <= K:
        lo, hi = local.min(axis=0), local.max(axis=0)
        centre = 0.5 * (lo + hi)
        report.update(outliers=0, detached=0, duplicates=0, points=n_input)
        return Cleaned(local - centre, normals, base + centre, report, attributes=attributes)

    d, idx = knn(local, K, progress, phase="cleaning" if progress is not None else None,
                 span=(0.0, 0.6))
    with np.errstate(invalid="ignore"):
        kth = float(np.median(d[:, -1][np.isfinite(d[:, -1])]))
    eps = max(MERGE_FRACTION * robust_diagonal(local), MERGE_SPACING * kth)
    labels = []
    if progress is not None:
        progress.update("cleaning", 0.6, detail="merging duplicates")
    local, normals, merged = merge_duplicates(local, normals, eps, d, idx, progress, labels)
    report.update(duplicates=int(merged), merge_distance=eps)
    if merged and attributes:
        attributes = attrs.merge(attributes, labels[0], len(local))
    if len(local) <= K:  # (nearly) all one point: nothing to judge outliers by
        lo, hi = local.min(axis=0), local.max(axis=0)
        centre = 0.5 * (lo + hi)
        report.update(outliers=0, detached=0, points=len(local))
        return Cleaned(local - centre, normals, base + centre, report, attributes=attributes)
    if merged:
        if progress is not None:
            progress.update("cleaning", 0.7, detail=f"neighbours after merging {merged:,}")
        d, idx = requery_after_merge(local, d, idx, labels[0], progress)
    if progress is not None:
        progress.update("cleaning", 0.8, detail="outliers")
    sor, detached, typical = outlier_mask(local, d, idx, progress)
    if progress is not None:
        progress.check()
    drop = sor | detached
    inliers = None
    if drop.any():
        keep = ~drop
        full = _diagonal(local)
        kept = _diagonal(local[keep]) if keep.sum() >= 2 else 0.0
        if not remove_outliers:
            inliers = keep
            if kept > 0 and full > DOMINATED * kept:
                report["warning"] = (
                    f"the bounding box is dominated by {int(drop.sum()):,} point(s) far from "
                    f"the other {int(keep.sum()):,} (without them it would be "
                    f"{full / kept:,.3g} times smaller), so most of the grid is empty space "
                    "and the surface gets few cells. Remove those points, or turn Outlier "
                    "Removal on (--remove-outliers).")
            report.update(outliers=0, detached=0, outliers_kept=int(drop.sum()))
        else:
            local = local[keep]
            normals = None if normals is None else normals[keep]
            attributes = attrs.subset(attributes, keep)
            d = None
            report.update(outliers=int(sor.sum()), detached=int(detached.sum()))
            if kept > 0 and full > DOMINATED * kept:
                report["box_shrunk_by"] = full / kept
    else:
        report.update(outliers=0, detached=0)
    full = _diagonal(local)
    if not np.isfinite(full) or full > MEASURABLE:
        size = f"{full:.3g}" if np.isfinite(full) else "beyond 1e308"
        far = (f"; {int(drop.sum()):,} far point(s) were kept: turn Outlier Removal on "
               "(--remove-outliers) or delete them" if drop.any() and not remove_outliers
               else "; remove the far points or split the cloud")
        raise NoSurfaceError(f"the points span {size} (the bounding box's diagonal), too far "
                             "for distances across it to be computed in double precision"
                             f"{far}.")
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre = 0.5 * (lo + hi)
    report.update(points=len(local), typical_spacing=typical)
    mean_d = None
    if d is not None and len(d) == len(local) and d.shape[1] == K and np.isfinite(d).all():
        mean_d = d.mean(axis=1)
    return Cleaned(local - centre, normals, base + centre, report, mean_d, inliers, attributes)


def _diagonal(points: np.ndarray) -> float:
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def summary(report: dict) -> str:
    """'dropped 2 outliers, merged 1,002 duplicate points' (empty when nothing happened)."""
    parts = []
    removed = report.get("outliers", 0) + report.get("detached", 0)
    if removed:
        parts.append(f"dropped {removed:,} outlier point(s)")
    if report.get("duplicates"):
        parts.append(f"merged {report['duplicates']:,} duplicate point(s)")
    return ", ".join(parts)
