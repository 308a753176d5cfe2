"""Normals for clouds that have none, or have some flipped (Hoppe et al. 1992, made robust).

Estimation: the normal of a point is the direction of least spread (PCA) of its k nearest
neighbours. That fixes a line, not a side: orientation is propagated over a neighbourhood graph
along its minimum spanning tree, which prefers edges between points whose normals agree in
direction (cost 1 - |n_i . n_j|) and that lie beside each other rather than on opposite faces of
a thin part (cost + |n_i . e_ij|, e the unit edge). Tree edges between nearly perpendicular
normals (sharp edges) decide nothing reliable, so the tree is cut there into segments oriented
on their own; segments are then joined by the agreement of all graph edges between them.
Finally each connected part is flipped so that it encloses a positive volume (the divergence
theorem: sum of (p - c) . n over the points is positive for outward normals).

Repair keeps the given normals' lines and propagates orientation by neighbour votes over the
same graph (each point takes the side its same-sheet neighbours agree on, until nothing
changes), so a minority of flipped normals is corrected whatever the shape's edges.

Estimated normals are then refined by rounds of Poisson reconstruction (iPSR, up to 12, until
they settle, on a grid that follows the cloud's density): each point takes the normal of the
reconstructed surface where it is closest. Sparse clouds (up to 2,000 points) then take the
normals of the smoothest Hermite RBF surface through the points (VIPSS's energy), which uses
the whole cloud at once where PCA and Poisson see a neighbourhood.
"""

from __future__ import annotations

import numpy as np

from ..errors import SDFReconError
from ..progress import ensure
from . import neighbors

#: tree edges with |cos| below this are cut (sharp edges, noise): segments are joined by votes
CUT_COS = 0.5


def knn(points: np.ndarray, k: int, progress=None):
    if int(min(k, len(points) - 1)) < 2:
        raise SDFReconError("at least 3 points are needed to estimate normals.")
    return neighbors.knn(points, k, progress)


def _neighbours(points: np.ndarray, k: int, idx):
    """``idx`` when a caller already has the k-nearest-neighbour lists, else a fresh query:
    estimate_oriented and repair query once and hand the lists to every step."""
    return knn(points, k)[1] if idx is None else idx


def _unit_edges(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Unit vectors from each point to each of its neighbours, shaped like ``idx`` + (3,)."""
    edge = points[idx] - points[:, None, :]
    return edge / np.maximum(np.linalg.norm(edge, axis=-1, keepdims=True), 1e-300)


def estimate(points: np.ndarray, k: int = 12, idx=None) -> np.ndarray:
    """Unoriented unit normals by PCA of each point's k nearest neighbours."""
    idx = _neighbours(points, k, idx)
    nb = points[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vecs[:, :, 0]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def inconsistency(points: np.ndarray, normals: np.ndarray, k: int = 12, idx=None) -> float:
    """Fraction of neighbour pairs whose normals point to opposite sides (dot < 0), counting
    only pairs on the same sheet (neighbours beside each other, not across a thin part)."""
    idx = _neighbours(points, k, idx)
    ni, nj = normals[:, None, :], normals[idx]
    edge = _unit_edges(points, idx)
    beside = np.abs(np.einsum("nki,nki->nk", np.broadcast_to(ni, nj.shape), edge)) < 0.5
    dots = np.einsum("nki,nki->nk", np.broadcast_to(ni, nj.shape), nj)
    sel = beside & (np.abs(dots) > CUT_COS)
    return float((dots[sel] < 0).mean()) if sel.any() else 0.0


def _graph(points, normals, idx):
    """(symmetric cost graph, edge rows, edge cols, unit edge vectors) over the kNN lists."""
    from scipy import sparse

    n = len(points)
    rows = np.repeat(np.arange(n), idx.shape[1])
    cols = idx.ravel()
    ni, nj = normals[rows], normals[cols]
    edge = _unit_edges(points, idx).reshape(-1, 3)
    cos = np.einsum("ij,ij->i", ni, nj)
    across = 0.5 * (np.abs(np.einsum("ij,ij->i", ni, edge)) +
                    np.abs(np.einsum("ij,ij->i", nj, edge)))
    cost = (1.0 - np.abs(cos)) + across + 1e-6
    graph = sparse.coo_matrix((cost, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T).tocsr()  # the cost is symmetric; kNN lists need not be
    return graph, rows, cols, edge


def _propagate(points, normals, k, progress=None, idx=None):
    """(consistently oriented normals with the same lines as ``normals``, segment labels,
    number of segments)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    progress = ensure(progress)
    n = len(points)
    graph, rows, cols, edge = _graph(points, normals, _neighbours(points, k, idx))
    mst = csgraph.minimum_spanning_tree(graph)
    mst = (mst + mst.T).tocsr()
    # cut tree edges between nearly perpendicular normals
    coo = mst.tocoo()
    cos = np.einsum("ij,ij->i", normals[coo.row], normals[coo.col])
    keep = np.abs(cos) >= CUT_COS
    tree = sparse.coo_matrix((np.ones(keep.sum()), (coo.row[keep], coo.col[keep])),
                             shape=(n, n)).tocsr()
    n_seg, seg = csgraph.connected_components(tree, directed=False)
    sign = np.ones(n)
    for s in range(n_seg):
        members = np.nonzero(seg == s)[0]
        root = members[np.argmax(points[members, 2])]
        order, pred = csgraph.breadth_first_order(tree, root, directed=False,
                                                  return_predecessors=True)
        for i, node in enumerate(order[1:]):
            if i % 8192 == 0:
                progress.check()  # a Python loop over every point: stay cancellable
            parent = pred[node]
            if np.dot(normals[node], normals[parent]) * sign[parent] < 0:
                sign[node] = -1.0
    oriented = normals * sign[:, None]
    # join segments by the agreement of all graph edges between them
    if n_seg > 1:
        oriented = _join_segments(oriented, seg, n_seg, rows, cols, edge)
    return oriented, seg, n_seg


def _join_segments(oriented, seg, n_seg, rows, cols, edge):
    from scipy import sparse
    from scipy.sparse import csgraph

    a, b = seg[rows], seg[cols]
    between = a != b
    if not between.any():
        return oriented
    cos = np.einsum("ij,ij->i", oriented[rows[between]], oriented[cols[between]])
    beside = 1.0 - np.abs(np.einsum("ij,ij->i", oriented[rows[between]], edge[between]))
    vote = sparse.coo_matrix((cos * beside, (a[between], b[between])),
                             shape=(n_seg, n_seg)).tocsr()
    vote = vote + vote.T
    strength = abs(vote)
    strength.data = 1.0 / (1e-9 + strength.data)  # strong agreement = cheap edge
    tree = csgraph.minimum_spanning_tree(strength)
    tree = (tree + tree.T).tocsr()
    flip = np.zeros(n_seg, dtype=bool)
    n_comp, comp = csgraph.connected_components(tree, directed=False)
    seg_sizes = np.bincount(seg, minlength=n_seg)
    for c in range(n_comp):
        members = np.nonzero(comp == c)[0]
        root = members[np.argmax(seg_sizes[members])]
        order, pred = csgraph.breadth_first_order(tree, root, directed=False,
                                                  return_predecessors=True)
        for node in order[1:]:
            parent = pred[node]
            agree = vote[node, parent] >= 0
            flip[node] = flip[parent] if agree else not flip[parent]
    out = oriented.copy()
    out[flip[seg]] *= -1.0
    return out


def _outward(points, normals, k, idx=None):
    """(normals with each connected part flipped to enclose a positive volume, number of
    parts)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    idx = _neighbours(points, k, idx)
    n = len(points)
    rows = np.repeat(np.arange(n), idx.shape[1])
    graph = sparse.coo_matrix((np.ones(len(rows)), (rows, idx.ravel())), shape=(n, n))
    n_comp, comp = csgraph.connected_components(graph, directed=False)
    out = normals.copy()
    for c in range(n_comp):
        m = comp == c
        centre = points[m].mean(axis=0)
        volume = np.einsum("ij,ij->i", points[m] - centre, out[m]).sum()
        if volume < 0:
            out[m] *= -1.0
    return out, n_comp


def refine_resolution(n_points: int) -> int:
    """Grid of the Poisson refinement rounds for a cloud of ``n_points``: 128 cells at 1,000
    points, scaled with the point spacing (1/sqrt(n) on a surface), in steps of 16 between
    64 and 256. A fixed 128 smoothed denser clouds below the detail their points resolve:
    on subsets of the ground truth's vertices the refined normals came much nearer the
    true normals' Chamfer at this resolution than at 128 (docs/benchmarks.md, *Estimated
    normals → Poisson*, "Denser clouds: the Poisson refinement's grid")."""
    res = 128.0 * np.sqrt(max(int(n_points), 1) / 1000.0)
    return int(np.clip(16 * round(res / 16), 64, 256))


def refine_with_poisson(points: np.ndarray, normals: np.ndarray, iterations: int = 12,
                        resolution: int | None = None, sigma: float = 2.0, progress=None,
                        settle_deg: float = 0.75) -> tuple[np.ndarray, int]:
    """Iterative Poisson refinement (the idea of iPSR, Hou et al. 2022): reconstruct with the
    current normals, give every point the normal of the surface where it is closest, repeat.
    The reconstruction integrates all points, so local PCA noise and stray flips average out.

    ``resolution`` None follows the cloud's density (:func:`refine_resolution`). Returns
    (normals, rounds run): at most ``iterations`` rounds, fewer once a round turns the
    normals by less than ``settle_deg`` degrees on average: a denser cloud settles before
    the cap with no point wrongly oriented, a sparser one keeps improving slowly and uses
    every round (bench/normals_bench.py; docs/benchmarks.md, *Measurements quoted in the
    code*)."""
    from ..fields.poisson import solve_field
    from ..meshing.extract import extract_surface
    from ..meshing.grid import DEFAULT_PADDING, make_grid
    from ..meshing.mesh import MeshDistance

    if resolution is None:
        resolution = refine_resolution(len(points))
    grid = make_grid(points, resolution, DEFAULT_PADDING)
    progress = ensure(progress)
    current = normals
    rounds = 0
    for i in range(iterations):
        progress.update("normals", 0.5 + 0.5 * i / iterations,
                        detail=f"Poisson refinement {i + 1} of {iterations}")  # checks cancel
        field, _ = solve_field(points, current, grid, sigma=sigma)
        mesh, _ = extract_surface(field, grid)
        _, _, face = MeshDistance(mesh).query(points)
        new = mesh.face_normals()[face]
        turned = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", new, current), -1, 1)))
        current, rounds = new, i + 1
        if turned.mean() < settle_deg:
            break
    return current, rounds


#: clouds up to this size get the Hermite refinement; it factorises a dense (4n+4)^2 matrix
#: of doubles (0.5 GB at n = 2,000, where the whole estimate is the slowest row of
#: docs/benchmarks.md, *Estimated normals → Poisson*), and denser clouds need it less (PCA and
#: the Poisson refinement resolve them better)
HERMITE_MAX_POINTS = 2000
#: how far the Hermite surface may pass from the points, in the units of the cloud scaled to
#: [-1, 1] (relaxed interpolation: measured better than exact on the bunnies)
HERMITE_SMOOTHING = 1e-4


def _hermite_system(x: np.ndarray, smoothing: float) -> np.ndarray:
    """The Hermite RBF interpolation matrix of f(x) = sum a_j |x - x_j|^3 + b_j . grad_j +
    linear, for the values (n rows) and gradients (3n rows, point-major) at ``x``, bordered
    by the linear polynomial's conditions."""
    n = len(x)
    d = x[:, None, :] - x[None, :, :]
    r = np.linalg.norm(d, axis=-1)
    m = np.zeros((4 * n + 4, 4 * n + 4))
    m[:n, :n] = r**3 + smoothing * np.eye(n)
    m[:n, n:4 * n] = (-3.0 * r[..., None] * d).reshape(n, 3 * n)  # value_i, d/dx_j
    m[n:4 * n, :n] = m[:n, n:4 * n].T
    hess = (d[..., :, None] * d[..., None, :]) / np.where(r > 0, r, 1.0)[..., None, None]
    hess += r[..., None, None] * np.eye(3)
    m[n:4 * n, n:4 * n] = (-3.0 * hess).transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
    del d, r, hess
    poly = np.zeros((4 * n, 4))
    poly[:n, 0] = 1.0
    poly[:n, 1:] = x
    for k in range(3):
        poly[n + k: 4 * n: 3, 1 + k] = 1.0
    m[:4 * n, 4 * n:] = poly
    m[4 * n:, :4 * n] = poly.T
    return m


def refine_with_hermite(points: np.ndarray, normals: np.ndarray,
                        smoothing: float = HERMITE_SMOOTHING, progress=None,
                        max_iterations: int = 500) -> np.ndarray:
    """Turn ``normals`` (oriented, roughly right) into those of the smoothest implicit
    surface through the points: the variational energy of VIPSS (Huang, Carr and Ju 2019).
    A Hermite RBF with the triharmonic kernel |r|^3 that is (nearly) zero at every point and
    has gradient g_i there has a bending energy g^T H g, H from the inverse of its
    interpolation matrix; minimising it over unit g_i, from the given normals, spreads
    information across the whole cloud, where PCA sees 8 neighbours and Poisson smooths.
    It brings the Chamfer nearer the true normals' than the Poisson refinement alone, on the
    bunnies and on denser subsets, and leaves no point on the wrong side where the Poisson
    refinement left some (docs/benchmarks.md, *Estimated normals → Poisson*).
    Dense O(n^3): meant for clouds up to :data:`HERMITE_MAX_POINTS`."""
    from scipy.linalg import lu_factor, lu_solve
    from scipy.optimize import minimize

    progress = ensure(progress)
    n = len(points)
    centre = points.mean(axis=0)
    x = (points - centre) / max(float(np.abs(points - centre).max()), 1e-300)
    progress.update("normals", 0.9, detail=f"smoothest surface through {n} points")
    factors = lu_factor(_hermite_system(x, smoothing), overwrite_a=True, check_finite=False)
    progress.check()
    rhs = np.zeros(4 * n + 4)

    def energy(v):
        progress.check()  # a cancel lands between iterations (each two triangular solves)
        v = v.reshape(n, 3)
        length = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        u = v / length
        rhs[n:4 * n] = u.ravel()
        hu = lu_solve(factors, rhs, check_finite=False)[n:4 * n]  # H u
        grad = 2.0 * hu.reshape(n, 3)
        grad = (grad - np.einsum("ij,ij->i", grad, u)[:, None] * u) / length
        return float(u.ravel() @ hu), grad.ravel()

    result = minimize(energy, normals.ravel(), jac=True, method="L-BFGS-B",
                      options={"maxiter": max_iterations})
    v = result.x.reshape(n, 3)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)


def estimate_oriented(points: np.ndarray, k: int = 8, progress=None, refine: int = 12,
                      hermite_refine: bool = True):
    """(oriented unit normals, report) for a cloud without normals: PCA lines, oriented by
    propagation and the positive-volume rule, then up to ``refine`` Poisson refinement rounds
    (:func:`refine_with_poisson`; the report says how many ran) and, for clouds of at most
    :data:`HERMITE_MAX_POINTS` points, :func:`refine_with_hermite` (``report['hermite']``).
    ``refine=0`` stops after the orientation."""
    progress = ensure(progress)
    progress.update("normals", 0.1, detail="PCA")
    _, idx = knn(points, k, progress)  # one query serves every step below
    normals = estimate(points, k, idx)
    progress.update("normals", 0.3, detail="orienting")
    oriented, _, n_seg = _propagate(points, normals, k, progress=progress, idx=idx)
    oriented = vote(points, oriented, k, idx=idx)
    oriented, parts = _outward(points, oriented, k, idx)
    rounds = 0
    hermite = False
    if refine:
        try:
            oriented, rounds = refine_with_poisson(points, oriented, refine, progress=progress)
        except SDFReconError:
            pass  # no surface from the first guess: keep the propagated normals
        if hermite_refine and len(points) <= HERMITE_MAX_POINTS:
            oriented = refine_with_hermite(points, oriented, progress=progress)
            oriented, _ = _outward(points, oriented, k, idx)
            hermite = True
    return oriented, {"mode": "estimate", "neighbors": k, "segments": int(n_seg),
                      "parts": int(parts), "refine_iterations": rounds, "hermite": hermite}


def vote(points: np.ndarray, normals: np.ndarray, k: int = 8, iterations: int = 10,
         idx=None):
    """Propagate orientation by neighbour votes: every point takes the side its neighbours on
    the same sheet agree on (weighted by how much they lie beside it rather than across a thin
    part), repeated until nothing changes. Fixes scattered flips whatever the shape's edges."""
    idx = _neighbours(points, k, idx)
    out = normals.copy()
    edge = _unit_edges(points, idx)
    for _ in range(iterations):
        ni = np.broadcast_to(out[:, None, :], edge.shape)
        beside = 1.0 - np.abs(np.einsum("nki,nki->nk", ni, edge))
        score = (np.einsum("nki,nki->nk", ni, out[idx]) * beside**2).sum(axis=1)
        flip = score < 0
        if not flip.any():
            break
        out[flip] *= -1.0
    return out


def repair(points: np.ndarray, normals: np.ndarray, k: int = 8, progress=None):
    """(repaired normals, report): flipped normals turned back; ``report['flipped']`` counts
    them and ``report['inconsistent_before']`` is the detected fraction of same-sheet
    neighbours that disagreed. The lines of the normals are kept."""
    progress = ensure(progress)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    _, idx = knn(points, k, progress)  # shared by the checks and the votes
    before = inconsistency(points, normals, k, idx)
    progress.update("normals", 0.3, detail="re-orienting")
    # Votes fix scattered flips, thin parts included. A whole region flipped at once is
    # consistent inside and stays as it is: spanning-tree segments voted by their original
    # normals would catch it on smooth shapes, but on parts thinner than the point spacing the
    # tree crosses to the other side and many points end up wrong, which consistency checks
    # cannot see (docs/benchmarks.md, *Measurements quoted in the code*); Estimate Normals
    # re-orients everything instead.
    oriented = vote(points, normals, k, idx=idx)
    flipped = int((np.einsum("ij,ij->i", oriented, normals) < 0).sum())
    return oriented, {"mode": "repair", "neighbors": k, "flipped": flipped,
                      "inconsistent_before": before,
                      "inconsistent_after": inconsistency(points, oriented, k, idx)}


def prepare_normals(points, normals, mode: str, k: int = 12, progress=None):
    """The normals a reconstruction uses: ``mode`` 'given', 'estimate' or 'repair'."""
    if mode == "given":
        return normals, {"mode": "given"}
    if mode == "estimate":
        return estimate_oriented(points, k, progress)
    if mode == "repair":
        if normals is None:
            raise SDFReconError("there are no normals to repair; estimate them instead.")
        return repair(points, normals, k, progress)
    raise SDFReconError(f"unknown normals mode '{mode}'.")
