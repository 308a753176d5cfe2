"""Triangle meshes as plain numpy arrays, and the geometry the rest of the package needs of them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Mesh:
    """A triangle mesh: ``vertices`` (V, 3) float64 and ``faces`` (F, 3) int64, counter-clockwise
    seen from outside (so face normals point out of a closed surface)."""

    vertices: np.ndarray
    faces: np.ndarray
    #: free-form facts about how the mesh was made (timings, counts); copied to results
    info: dict = field(default_factory=dict)
    #: per-vertex attributes carried from the points (core.cloud.attributes): "color" (V, 3)
    #: linear RGB float32 in [0, 1], "intensity" (V,) float32
    attributes: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner positions."""
        return self.vertices[self.faces]

    def face_normals(self, normalize: bool = True) -> np.ndarray:
        tri = self.triangles()
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if normalize:
            length = np.linalg.norm(n, axis=1, keepdims=True)
            n = n / np.maximum(length, 1e-300)
        return n

    def face_areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self.face_normals(normalize=False), axis=1)

    def area(self) -> float:
        return float(self.face_areas().sum())

    def signed_volume(self) -> float:
        """Volume by the divergence theorem; positive when faces are oriented outward."""
        tri = self.triangles()
        return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted vertex normals (unit length; zero for unreferenced vertices)."""
        fn = self.face_normals(normalize=False)
        vn = np.zeros_like(self.vertices)
        for corner in range(3):
            np.add.at(vn, self.faces[:, corner], fn)
        length = np.linalg.norm(vn, axis=1, keepdims=True)
        return vn / np.maximum(length, 1e-300)

    def boundary_edge_count(self) -> int:
        """Number of edges used by exactly one face (0 for a closed surface)."""
        if self.num_faces == 0:
            return 0
        f = self.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges.sort(axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        return int((counts == 1).sum())

    def component_count(self) -> int:
        """Number of connected pieces (faces sharing a vertex are connected; unused vertices
        are not counted)."""
        if self.num_faces == 0:
            return 0
        return int(self.component_labels().max()) + 1

    def component_labels(self) -> np.ndarray:
        """The connected piece of each face, numbered from 0."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        f = self.faces
        n = self.num_vertices
        graph = coo_matrix((np.ones(2 * len(f), dtype=np.int8),
                            (np.concatenate([f[:, 0], f[:, 1]]),
                             np.concatenate([f[:, 1], f[:, 2]]))), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        _, per_face = np.unique(labels[f[:, 0]], return_inverse=True)
        return per_face

    def drop_small_pieces(self, min_fraction: float) -> tuple[Mesh, int]:
        """Remove the connected pieces whose area is below ``min_fraction`` of the whole
        surface's (specks where a learned field grazes zero); returns the mesh and the number
        of pieces removed. The largest piece is always kept."""
        if self.num_faces == 0 or min_fraction <= 0:
            return self, 0
        labels = self.component_labels()
        area = np.bincount(labels, weights=self.face_areas())
        keep = area >= min_fraction * area.sum()
        keep[int(np.argmax(area))] = True
        if keep.all():
            return self, 0
        return self.remove_faces(keep[labels]), int((~keep).sum())

    def is_closed(self) -> bool:
        return self.num_faces > 0 and self.boundary_edge_count() == 0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))

    def transformed(self, matrix: np.ndarray) -> Mesh:
        """A copy with vertices multiplied by a 4x4 affine matrix (winding fixed if it mirrors)."""
        m = np.asarray(matrix, dtype=np.float64)
        verts = self.vertices @ m[:3, :3].T + m[:3, 3]
        faces = self.faces if np.linalg.det(m[:3, :3]) >= 0 else self.faces[:, ::-1]
        return Mesh(verts, faces.copy(), dict(self.info))

    def remove_faces(self, keep: np.ndarray) -> Mesh:
        """Keep faces where ``keep`` is True and drop vertices no face uses any more."""
        faces = self.faces[keep]
        used = np.zeros(self.num_vertices, dtype=bool)
        used[faces.ravel()] = True
        remap = np.cumsum(used) - 1
        return Mesh(self.vertices[used], remap[faces], dict(self.info))


#: Taubin's pair of steps (lambda, mu): a shrinking Laplacian step and a slightly larger
#: inflating one, so that one pass removes the lattice's facet noise without shrinking the
#: surface (G. Taubin, "A signal processing approach to fair surface design", 1995; pass-band
#: k = 1/lambda + 1/mu = 0.11)
TAUBIN = (0.5, -0.53)


def taubin_smooth(mesh: Mesh, passes: int = 1, steps: tuple[float, float] = TAUBIN,
                  progress=None, in_place: bool = False) -> Mesh:
    """``mesh`` with its vertices smoothed by ``passes`` Taubin passes (each a Laplacian step
    of ``steps[0]`` then one of ``steps[1]``, uniform neighbour weights); faces unchanged.

    The neighbour sums come from the faces alone (each face adds its other two corners to a
    corner, so on a closed surface every neighbour counts twice, as the faces around a vertex
    are as many as its neighbours): no adjacency is built, and the memory is a few arrays of
    the face count. Positions are smoothed in float32 around their centre (the displacements
    are a fraction of an edge) and added to the float64 vertices. ``progress`` (optional) is
    checked twice in every step of every coordinate, for cancel. A vertex in no face stays where
    it is. ``in_place``: move ``mesh``'s own vertices (and return it) instead of a copy's."""
    if passes <= 0 or mesh.num_faces == 0:
        return mesh
    # every temporary is one value per vertex or per face and reused: on a large mesh fresh
    # pages cost more than the arithmetic (the corners' columns are read strided, not copied)
    n = mesh.num_vertices
    faces = mesh.faces
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    count = np.bincount(faces.ravel(), minlength=n).astype(np.float32)
    inv = (1.0 / np.maximum(2.0 * count, 1.0)).astype(np.float32)
    lonely = np.flatnonzero(count == 0)
    out = mesh if in_place else Mesh(mesh.vertices.copy(), faces, dict(mesh.info))
    centre = out.vertices.mean(axis=0)
    x, x0 = np.empty(n, np.float32), np.empty(n, np.float32)
    s, t = np.empty(len(faces), np.float32), np.empty(len(faces), np.float32)
    for k in range(3):
        col = out.vertices[:, k]
        np.subtract(col, centre[k], out=x, casting="same_kind")
        x0[:] = x
        for _ in range(passes):
            for step in steps:
                # checked twice a step: one coordinate's step over a 10 M-point scan's mesh
                # is long (docs/benchmarks.md, *Measurements quoted in the code*)
                if progress is not None:
                    progress.check()
                np.take(x, a, out=s)
                s += np.take(x, b, out=t)
                s += np.take(x, c, out=t)
                if progress is not None:
                    progress.check()
                lap = np.bincount(a, s, n)
                lap += np.bincount(b, s, n)
                lap += np.bincount(c, s, n)
                lap -= count * x  # each face also added the vertex itself
                lap *= inv
                lap -= x  # the neighbours' mean minus the vertex
                lap[lonely] = 0.0
                x += np.float32(step) * lap.astype(np.float32)
        x -= x0
        col += x
    return out


def sample_surface(mesh: Mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points drawn uniformly by area on the surface, with their face normals."""
    if mesh.num_faces == 0:
        raise ValueError("cannot sample an empty mesh")
    rng = np.random.default_rng(seed)
    areas = mesh.face_areas()
    total = areas.sum()
    if not total > 0:
        raise ValueError("cannot sample a mesh of zero area")
    face = rng.choice(mesh.num_faces, size=count, p=areas / total)
    u = rng.random((count, 2))
    flip = u.sum(axis=1) > 1.0
    u[flip] = 1.0 - u[flip]
    tri = mesh.triangles()[face]
    pts = tri[:, 0] + u[:, :1] * (tri[:, 1] - tri[:, 0]) + u[:, 1:] * (tri[:, 2] - tri[:, 0])
    return pts, mesh.face_normals()[face]


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                                ) -> np.ndarray:
    """Closest point to each p[i] on triangle (a[i], b[i], c[i]); all arrays (N, 3).

    Region-based closest-point test (vertex, edge and face regions), vectorised.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # face region

        # edge regions
        t_ab = np.clip(np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0), 0, 1)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t_ac = np.clip(np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0), 0, 1)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t_bc = np.clip(np.where((d4 - d3) + (d5 - d6) != 0,
                                (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0), 0, 1)
        on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out = np.where(on_bc[:, None], b + (c - b) * t_bc[:, None], out)
    out = np.where(on_ac[:, None], a + ac * t_ac[:, None], out)
    out = np.where(on_ab[:, None], a + ab * t_ab[:, None], out)
    # vertex regions
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


class MeshDistance:
    """Unsigned distance from query points to a triangle mesh.

    Candidate triangles come from a k-d tree over triangle centroids (the ``k`` nearest), then the
    exact point-triangle distance is taken; a triangle whose centroid is farther than the best
    candidate by more than the largest triangle radius cannot be closer, and the candidate set is
    widened until that holds, so the result is exact.
    """

    def __init__(self, mesh: Mesh, k: int = 8, _radii=None):
        from scipy.spatial import cKDTree

        if mesh.num_faces == 0:
            raise ValueError("mesh has no faces")
        self.mesh = mesh
        tri = mesh.triangles()
        self._centroids = tri.mean(axis=1)
        self._radii = (np.linalg.norm(tri - self._centroids[:, None], axis=2).max(axis=1)
                       if _radii is None else _radii)
        self._parts = None
        if mesh.num_faces > 1000:
            # a few large triangles (a mesh closing a hole, Open3D's far surface) would widen
            # every query's candidate ball to their radius: they get a search of their own and
            # the answer is the nearer of the two (still exact)
            limit = 4.0 * float(np.quantile(self._radii, 0.999))
            large = self._radii > limit
            if large.any():
                self._parts = []
                for mask in (~large, large):
                    faces = np.nonzero(mask)[0]
                    part = MeshDistance(Mesh(mesh.vertices, mesh.faces[faces]), k,
                                        self._radii[faces])
                    self._parts.append((part, faces))
                return
        self._a, self._b, self._c = tri[:, 0], tri[:, 1], tri[:, 2]
        self._radius = float(self._radii.max())
        self._tree = cKDTree(self._centroids)
        self._k = min(k, mesh.num_faces)

    def query(self, points: np.ndarray, chunk: int = 50_000
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, closest point, index of the closest face) for each query point."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self._parts is not None:
            best = None
            for part, faces in self._parts:
                d, c, f = part.query(points, chunk)
                f = faces[f]
                if best is None:
                    best = [d, c, f]
                else:
                    nearer = d < best[0]
                    best[0][nearer], best[1][nearer], best[2][nearer] = (d[nearer], c[nearer],
                                                                         f[nearer])
            return best[0], best[1], best[2]
        dist = np.empty(len(points))
        closest = np.empty_like(points)
        face = np.empty(len(points), dtype=np.int64)
        for start in range(0, len(points), chunk):
            p = points[start:start + chunk]
            d, c, f = self._query_chunk(p)
            dist[start:start + chunk] = d
            closest[start:start + chunk] = c
            face[start:start + chunk] = f
        return dist, closest, face

    def _best_of(self, p, cand):
        n, k = cand.shape
        pp = np.repeat(p, k, axis=0)
        flat = cand.ravel()
        q = closest_points_on_triangles(pp, self._a[flat], self._b[flat], self._c[flat])
        d = np.linalg.norm(q - pp, axis=1).reshape(n, k)
        best = d.argmin(axis=1)
        rows = np.arange(n)
        return d[rows, best], q.reshape(n, k, 3)[rows, best], cand[rows, best]

    def _query_chunk(self, p):
        k = self._k
        cd, cand = self._tree.query(p, k=k, workers=-1)
        cd = cd.reshape(len(p), -1)
        cand = cand.reshape(len(p), -1)
        dist, closest, face = self._best_of(p, cand)
        if k >= self.mesh.num_faces:
            return dist, closest, face
        # a triangle closer than `dist` has its centroid within dist + radius: where the k-th
        # centroid is nearer than that, test every triangle inside that ball
        unsure = np.nonzero(cd[:, -1] < dist + self._radius)[0]
        flat = np.zeros(0, dtype=np.int64)
        if len(unsure):
            balls = self._tree.query_ball_point(p[unsure], dist[unsure] + self._radius,
                                                workers=-1, return_sorted=False)
            counts = np.fromiter((len(b) for b in balls), dtype=np.int64, count=len(balls))
            keep = counts > 0
            if keep.any() and len(unsure):
                unsure, counts = unsure[keep], counts[keep]
                flat = np.concatenate([np.asarray(b, dtype=np.int64)
                                       for b, ok in zip(balls, keep, strict=True) if ok])
                owner = np.repeat(unsure, counts)
                # only triangles whose own bounding ball comes nearer than the best so far
                reach = (np.linalg.norm(p[owner] - self._centroids[flat], axis=1)
                         - self._radii[flat])
                near = reach < dist[owner]
                flat, owner = flat[near], owner[near]
                counts = np.bincount(np.searchsorted(unsure, owner), minlength=len(unsure))
                keep = counts > 0
                unsure, counts = unsure[keep], counts[keep]
            if len(unsure) and len(flat):
                q = closest_points_on_triangles(p[owner], self._a[flat], self._b[flat],
                                                self._c[flat])
                d = np.linalg.norm(q - p[owner], axis=1)
                starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
                best_d = np.minimum.reduceat(d, starts)
                # position of the minimum inside each segment
                is_best = d == np.repeat(best_d, counts)
                pos = np.flatnonzero(is_best)
                seg = np.searchsorted(starts, pos, side="right") - 1
                first = np.unique(seg, return_index=True)[1]
                pos = pos[first]
                better = best_d < dist[unsure]
                tgt = unsure[better]
                dist[tgt] = best_d[better]
                closest[tgt] = q[pos[better]]
                face[tgt] = flat[pos[better]]
        return dist, closest, face


def icosphere(subdivisions: int = 1) -> Mesh:
    """A unit icosphere (12 vertices, then 4x the faces per subdivision)."""
    t = (1.0 + 5**0.5) / 2.0
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
             (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.asarray(p, dtype=np.float64) / np.linalg.norm(p) for p in verts]
    f = faces

    def mid(a, b, cache):
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = v[a] + v[b]
            v.append(m / np.linalg.norm(m))
            cache[key] = len(v) - 1
        return cache[key]

    for _ in range(subdivisions):
        cache: dict = {}
        new = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b, cache), mid(b, c, cache), mid(c, a, cache)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = new
    return Mesh(np.array(v), np.array(f))


def spheres_at(points: np.ndarray, radius: float, subdivisions: int = 1) -> Mesh:
    """One small icosphere per point, as a single mesh (points you can see in any renderer)."""
    ball = icosphere(subdivisions)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    verts = (points[:, None, :] + radius * ball.vertices[None, :, :]).reshape(-1, 3)
    offsets = (np.arange(len(points)) * ball.num_vertices)[:, None, None]
    faces = (ball.faces[None, :, :] + offsets).reshape(-1, 3)
    return Mesh(verts, faces)

