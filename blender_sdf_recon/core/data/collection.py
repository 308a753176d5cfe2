"""Shape collections for learned shape spaces (DeepSDF-style): meshes in the unit sphere, a fixed
train/test split, and cached training samples with exact signed distances. No bpy.

File layout of a collection folder ``DIR``::

    DIR/collection.json          the manifest (below)
    DIR/<name>.ply               one closed or open triangle mesh per shape, in the unit sphere
    DIR/samples/<name>.npz       cached training samples (made on demand by samples()):
                                 arrays "xyz" (M, 3) float32, "sdf" (M,) float32 and "key"
                                 (the JSON of what they were computed from)
    DIR/onet|sap|voxels/         the ONet, SAP and IM-NET spaces' caches, alike (CACHE_DIRS)

Where DIR cannot be written (read-only storage), the caches go to the user's cache folder
instead (:func:`user_cache_dir`). A collection is written beside DIR, in a hidden
``.DIR.build-XXXXXXXX.tmp``, and swapped in when complete, under the lock ``.DIR.lock``
(:func:`_building`): an interrupted or failed run leaves what was at DIR as it was.

Every mesh is normalised: the centre of its bounding box at the origin, its farthest vertex at
radius :data:`~.families.UNIT_RADIUS` (just under 1), faces counter-clockwise seen from outside.
Signed distances are in those units, negative inside.

The manifest (JSON, ``"version": 1``)::

    {"format": "blender_sdf_recon.collection", "version": 1,
     "source": "family" | "import",
     "family": "sofa" | null,          # the family of generated shapes
     "seed": 0,                        # the seed of the shapes (generated) and of the split
     "test_fraction": 0.2, "val_fraction": 0.0, "unit_radius": 0.97,
     "resolution": 128,                # generated: the marching-cubes resolution asked for
     "source_folder": "/abs/path",     # imported: the folder the meshes came from
     "names": [...], "train": [...], "test": [...],   # train, test and val partition names
     "val": [...],                     # validation: for choosing settings, never trained on
                                       # and never reported (absent in older manifests: none)
     "shapes": {"<name>": {
         "file": "<name>.ply", "faces": 31000, "vertices": 15502, "sha256": "<hex>",
         "watertight": true,           # closed, manifold edges, consistently oriented
         "sign": "pseudonormal" | "winding",   # how samples() tells inside from outside
         # generated shapes:
         "params": {...},              # families.make()'s parameters (seed, normalisation, ...)
         # imported shapes:
         "source": "chair.stl",        # the file in the imported folder
         "centre": [x, y, z], "scale": s,   # x_collection = (x_source - centre) * scale
         "reoriented": false,          # faces were turned to face outwards
         "boundary_edges": 0}}}

Signs. Generated shapes are marching-cubes meshes, closed and free of self-intersections, so the
sign of the angle-weighted pseudo-normal at the closest feature (Baerentzen and Aanaes) is exact.
Imported meshes may be open or intersect themselves, so their sign is the generalized winding
number (Jacobson et al.) thresholded at 0.5, computed hierarchically (Barill et al.: dipole and
first-moment expansion of far clusters, exact solid angles near the query). An imported mesh
whose inside cannot be told apart from its outside is refused rather than given wrong signs.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import unicodedata
import zlib
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputFileError, ResourceError, SDFReconError
from ..io import npzcache
from ..io.meshio import MESH_SUFFIXES, read_any_mesh
from ..io.pointio import read_mesh, write_mesh
from ..io.safeio import TEMP_SUFFIX, TEMP_TAG, FolderLock, atomic_write, temp_prefix, write_error
from ..meshing.mesh import Mesh, sample_surface
from ..progress import CheckOnly, ensure
from ..spec import seed_spec, spec
from .families import (
    DEFAULT_RESOLUTION,
    FAMILIES,
    UNIT_RADIUS,
    check_family,
    check_resolution,
    check_seed,
    make,
    normalise,
)

FORMAT = "blender_sdf_recon.collection"
FORMAT_VERSION = 1
MANIFEST = "collection.json"
SAMPLES_DIR = "samples"
#: training samples per shape (DeepSDF used about 500,000; training draws a few ten thousand per
#: shape and epoch, so half of that keeps sampling a large collection affordable)
DEFAULT_SAMPLE_COUNT = 250_000
#: shares of the samples: surface points + N(0, 0.05^2), surface points + N(0, 0.0158^2),
#: uniform in the unit sphere (DeepSDF's variances 0.0025 and 0.00025)
SAMPLE_SHARES = (0.45, 0.45, 0.10)
SAMPLE_SIGMAS = (math.sqrt(0.0025), math.sqrt(0.00025))
#: bumped whenever a change here changes the samples computed from the same inputs
SAMPLING_VERSION = 1
#: imported meshes with more faces are refused (decimate them first)
MAX_IMPORT_FACES = 2_000_000
MAX_SHAPES = 100_000
MAX_MANIFEST_BYTES = 256 << 20
MAX_SAMPLE_COUNT = 20_000_000
#: points queried at a time (a cancel takes effect between chunks)
QUERY_CHUNK = 4096
#: winding-number far field: a cluster is expanded when the query is beyond BETA cluster radii
WINDING_BETA = 2.0
#: import probes: points this far from the surface (normalised units) must be clearly in or out
PROBE_OFFSET = 0.01
#: refuse an import when more probes than this are neither clearly inside nor outside
AMBIGUOUS_LIMIT = 0.02

#: a shape name: letters and digits of any script, then also _ . - (no separators, no spaces)
_NAME = re.compile(r"^[^\W_][\w.-]{0,127}$")
_SHA = re.compile(r"^[0-9a-f]{64}$")
_FOUR_PI = 4.0 * math.pi


# --------------------------------------------------------------------------------------------
# mesh checks


@dataclass
class ClosedReport:
    """Edge statistics of a triangle mesh. ``watertight`` means: at least one face, no face
    repeating a vertex, every edge shared by exactly two faces that traverse it in opposite
    directions (closed, edge-manifold and consistently oriented)."""

    faces: int
    boundary_edges: int
    nonmanifold_edges: int
    misoriented_edges: int
    degenerate_faces: int

    @property
    def watertight(self) -> bool:
        return self.faces > 0 and not (self.boundary_edges or self.nonmanifold_edges
                                       or self.misoriented_edges or self.degenerate_faces)


def closed_report(mesh: Mesh) -> ClosedReport:
    f = mesh.faces
    degenerate = int(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])).sum())
    if len(f) == 0:
        return ClosedReport(0, 0, 0, 0, 0)
    n = np.int64(max(mesh.num_vertices, 1))
    u = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    v = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    undirected = np.minimum(u, v) * n + np.maximum(u, v)
    forward = (u < v).astype(np.int64)
    order = np.argsort(undirected, kind="stable")
    key, fwd = undirected[order], forward[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    ups = np.add.reduceat(fwd, starts)
    return ClosedReport(
        faces=len(f), boundary_edges=int((counts == 1).sum()),
        nonmanifold_edges=int((counts > 2).sum()),
        misoriented_edges=int(((counts == 2) & (ups != 1)).sum()),
        degenerate_faces=degenerate)


def is_watertight(mesh: Mesh) -> bool:
    return closed_report(mesh).watertight


# --------------------------------------------------------------------------------------------
# exact signed distance to a triangle mesh


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def closest_on_triangles(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """The closest point to each ``p[i]`` on triangle ``(a[i], b[i], c[i])`` (all (N, 3)) and
    the feature it lies on: 0 the interior, 1/2/3 the edge ab/bc/ca, 4/5/6 the corner a/b/c.

    Ericson's region tests (Real-Time Collision Detection, 5.1.5), vectorised; where regions
    meet, the first of his tests wins."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 1.0 / 3.0)
        w = np.where(denom != 0, vc / denom, 1.0 / 3.0)
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        e = (d4 - d3) + (d5 - d6)
        t_bc = np.where(e != 0, (d4 - d3) / e, 0.0)
    q = a + ab * v[:, None] + ac * w[:, None]
    region = np.zeros(len(p), dtype=np.int8)
    # from Ericson's last test to his first, so that the first one that holds is kept
    tests = [((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 2, lambda: b + (c - b) * t_bc[:, None]),
             ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 3, lambda: a + ac * t_ac[:, None]),
             ((d6 >= 0) & (d5 <= d6), 6, lambda: c),
             ((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1, lambda: a + ab * t_ab[:, None]),
             ((d3 >= 0) & (d4 <= d3), 5, lambda: b),
             ((d1 <= 0) & (d2 <= 0), 4, lambda: a)]
    for on, code, point in tests:
        if on.any():
            q = np.where(on[:, None], point(), q)
            region[on] = code
    return q, region


def solid_angles(p, a, b, c) -> np.ndarray:
    """Signed solid angle of each triangle seen from ``p[i]`` (Van Oosterom and Strackee):
    positive where ``p`` lies behind the triangle's counter-clockwise normal."""
    a, b, c = a - p, b - p, c - p
    la, lb, lc = (np.sqrt(_dot(x, x)) for x in (a, b, c))
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = a.T, b.T, c.T
    det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    den = la * lb * lc + _dot(a, b) * lc + _dot(b, c) * la + _dot(c, a) * lb
    return 2.0 * np.arctan2(det, den)


@dataclass
class _Level:
    starts: np.ndarray   # first triangle of each node (tree order)
    lo: np.ndarray       # node bounding boxes
    hi: np.ndarray
    centre: np.ndarray   # area-weighted centroid of the node's triangles
    radius: np.ndarray   # farthest triangle corner from centre
    dipole: np.ndarray   # sum of area vectors (area times unit normal)
    moment: np.ndarray   # (n, 9): sum of area * (centroid - centre) outer unit normal
    ball: np.ndarray = None       # (n, 4): centre, (beta radius)^2
    expansion: np.ndarray = None  # (n, 13): dipole, trace of moment, moment


class TriangleTree:
    """A complete binary tree over a mesh's triangles for exact closest points and fast
    winding numbers.

    Built level by level: every node's triangles (a contiguous range in tree order) are split
    at the median of their centroids along the longest side of the centroids' box, until leaves
    hold at most ``leaf`` triangles. All leaves are on the last level, so queries walk the
    tree breadth first with one numpy array of (point, node) pairs per level.
    """

    def __init__(self, mesh: Mesh, leaf: int = 8, beta: float = WINDING_BETA, progress=None):
        progress = CheckOnly(progress)
        if mesh.num_faces == 0:
            raise ValueError("mesh has no faces")
        tri = mesh.triangles()
        n = len(tri)
        self.count = n
        self.depth = depth = max(0, math.ceil(math.log2(max(n / leaf, 1.0))))
        cent = tri.mean(axis=1)
        perm = np.arange(n)
        for k in range(depth):
            progress.check()
            starts = self._starts(k)
            seg = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
            c = cent[perm]
            extent = np.maximum.reduceat(c, starts) - np.minimum.reduceat(c, starts)
            key = c[np.arange(n), extent.argmax(axis=1)[seg]]
            perm = perm[np.lexsort((key, seg))]
        #: tree position -> face index of the mesh
        self.perm = perm
        tri = tri[perm]
        cent = cent[perm]
        self.a, self.b, self.c = (np.ascontiguousarray(tri[:, i]) for i in range(3))
        area_vec = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(area_vec, axis=1)
        corner_lo, corner_hi = tri.min(axis=1), tri.max(axis=1)
        levels: list[_Level] = []
        for k in range(depth + 1):
            progress.check()
            starts = self._starts(k)
            counts = np.diff(np.r_[starts, n])
            owner = np.repeat(np.arange(len(starts)), counts)
            weight = np.add.reduceat(area, starts)
            plain = np.add.reduceat(cent, starts) / counts[:, None]
            weighted = np.add.reduceat(cent * area[:, None], starts)
            with np.errstate(invalid="ignore", divide="ignore"):
                centre = np.where(weight[:, None] > 0, weighted / weight[:, None], plain)
            offset = cent - centre[owner]
            radius = np.maximum.reduceat(
                np.linalg.norm(tri - centre[owner][:, None], axis=2).max(axis=1), starts)
            moment = np.add.reduceat((offset[:, :, None] * area_vec[:, None, :]).reshape(-1, 9),
                                     starts)
            dipole = np.add.reduceat(area_vec, starts)
            trace = moment[:, 0] + moment[:, 4] + moment[:, 8]
            levels.append(_Level(
                starts, np.minimum.reduceat(corner_lo, starts),
                np.maximum.reduceat(corner_hi, starts), centre, radius, dipole, moment,
                np.concatenate([centre, ((beta * radius) ** 2)[:, None]], axis=1),
                np.concatenate([dipole, trace[:, None], moment], axis=1)))
        self.levels = levels

    def _starts(self, level: int) -> np.ndarray:
        # node j of a level holds triangles [j n / 2^k, (j + 1) n / 2^k): never empty, since
        # n / 2^depth > leaf / 2 >= 1
        return (np.arange(2**level, dtype=np.int64) * self.count) // 2**level

    def _leaf_pairs(self, pi: np.ndarray, leaf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point, leaf) pairs -> (point, triangle) pairs, in the same order."""
        starts = self.levels[-1].starts
        ends = np.r_[starts[1:], self.count]
        counts = ends[leaf] - starts[leaf]
        offset = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        return np.repeat(pi, counts), np.repeat(starts[leaf], counts) + offset

    @staticmethod
    def _children(pi, node):
        return np.repeat(pi, 2), (2 * node[:, None] + np.array([0, 1])).ravel()

    def winding(self, points: np.ndarray) -> np.ndarray:
        """Generalized winding number at each point: 1 inside a closed outward-oriented surface,
        0 outside, in between near the holes of an open one. Clusters farther than ``beta``
        (of the constructor) radii are replaced by their dipole and first moment; the rest is
        exact."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        out = np.zeros(n)
        pi = np.arange(n)
        node = np.zeros(n, dtype=np.int64)
        for k, lv in enumerate(self.levels):
            ball = lv.ball[node]  # centre and (beta radius)^2
            r = ball[:, 0:3] - points[pi]
            rr = _dot(r, r)
            far = rr > ball[:, 3]
            if far.any():
                g, r, rr = lv.expansion[node[far]], r[far], rr[far]
                rmr = np.einsum("ni,nij,nj->n", r, g[:, 4:13].reshape(-1, 3, 3), r)
                term = (_dot(g[:, 0:3], r) + g[:, 3] - 3.0 * rmr / rr) / (rr * np.sqrt(rr))
                out += np.bincount(pi[far], term, minlength=n)
            near = ~far
            pi, node = pi[near], node[near]
            if k < self.depth:
                pi, node = self._children(pi, node)
        tp, ti = self._leaf_pairs(pi, node)
        if len(tp):
            out += np.bincount(tp, solid_angles(points[tp], self.a[ti], self.b[ti], self.c[ti]),
                               minlength=n)
        return out / _FOUR_PI

    def closest(self, points: np.ndarray, guess: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact (distance, closest point, tree position of the face, feature code of
        :func:`closest_on_triangles`). ``guess`` (tree positions, one per point) gives the
        first upper bound; then every leaf whose box comes nearer than it is searched."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        q, region = closest_on_triangles(points, self.a[guess], self.b[guess], self.c[guess])
        best = _dot(q - points, q - points)
        face = np.array(guess, dtype=np.int64)
        pi = np.arange(n)
        node = np.zeros(n, dtype=np.int64)
        for k, lv in enumerate(self.levels):
            p = points[pi]
            gap = np.maximum(np.maximum(lv.lo[node] - p, p - lv.hi[node]), 0.0)
            keep = _dot(gap, gap) < best[pi]
            pi, node = pi[keep], node[keep]
            if k < self.depth:
                pi, node = self._children(pi, node)
        tp, ti = self._leaf_pairs(pi, node)
        if len(tp):
            cq, creg = closest_on_triangles(points[tp], self.a[ti], self.b[ti], self.c[ti])
            diff = cq - points[tp]
            cd = _dot(diff, diff)
            order = np.lexsort((cd, tp))  # per point, nearest first
            first = order[np.r_[True, tp[order][1:] != tp[order][:-1]]]
            owner = tp[first]
            better = cd[first] < best[owner]
            owner, first = owner[better], first[better]
            best[owner] = cd[first]
            q[owner] = cq[first]
            region[owner] = creg[first]
            face[owner] = ti[first]
        return np.sqrt(best), q, face, region


class SignedDistance:
    """Exact signed distance to a triangle mesh (negative inside).

    ``sign="pseudonormal"`` (closed, consistently oriented meshes without self-intersections):
    the sign of ``(p - q) . n`` with ``q`` the closest point and ``n`` the angle-weighted
    pseudo-normal of the feature ``q`` lies on (face, edge or vertex), exact for such meshes.
    ``sign="winding"`` (any mesh): inside where the generalized winding number is at least
    0.5. The distance itself is exact in both cases (branch and bound over a box tree).
    """

    def __init__(self, mesh: Mesh, sign: str = "pseudonormal", progress=None):
        from scipy.spatial import cKDTree

        if sign not in ("pseudonormal", "winding"):
            raise ValueError(f"unknown sign method {sign!r}")
        if mesh.num_faces == 0:
            raise SDFReconError("the mesh has no faces; there is no surface to measure from.")
        self.mesh = mesh
        self.sign = sign
        self.tree = TriangleTree(mesh, progress=progress)
        t = self.tree
        self._kd = cKDTree((t.a + t.b + t.c) / 3.0)
        if sign == "pseudonormal":
            self._pseudo_normals()

    def _pseudo_normals(self) -> None:
        mesh = self.mesh
        report = closed_report(mesh)
        if not report.watertight:
            raise ValueError("pseudo-normal signs need a closed, consistently oriented mesh")
        fn = mesh.face_normals(normalize=False)
        length = np.linalg.norm(fn, axis=1)
        if not (length > 0).all():
            raise ValueError("pseudo-normal signs need faces of non-zero area")
        fn = fn / length[:, None]
        f = mesh.faces
        nv = np.int64(mesh.num_vertices)
        # the face across each edge (a->b, b->c, c->a) is the one holding the reverse edge
        u = f.T.ravel()                      # corners 0,1,2 of all faces: edge k starts at k
        v = f[:, [1, 2, 0]].T.ravel()
        keys = u * nv + v
        order = np.argsort(keys)
        across = order[np.searchsorted(keys[order], v * nv + u)] % len(f)
        across = across.reshape(3, -1).T     # (F, 3): face across edge k of face i
        edge_normals = fn[:, None, :] + fn[across]
        # angle-weighted vertex normals
        tri = mesh.triangles()
        vertex_normals = np.zeros_like(mesh.vertices)
        for k in range(3):
            e1 = tri[:, (k + 1) % 3] - tri[:, k]
            e2 = tri[:, (k + 2) % 3] - tri[:, k]
            cos = _dot(e1, e2) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
            angle = np.arccos(np.clip(cos, -1.0, 1.0))
            np.add.at(vertex_normals, f[:, k], angle[:, None] * fn)
        perm = self.tree.perm
        self._fn = fn[perm]
        self._en = edge_normals[perm]
        self._vn = vertex_normals
        self._faces = f[perm]

    def query(self, points: np.ndarray, progress=None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signed distance (N,), closest point (N, 3), index of the closest face (N,)), in
        chunks of :data:`QUERY_CHUNK` points with a cancel check between chunks."""
        return self._chunked(points, progress, signed=True)

    def unsigned(self, points: np.ndarray, progress=None) -> np.ndarray:
        """The exact distance to the surface, without the cost of a sign."""
        return self._chunked(points, progress, signed=False)[0]

    def winding(self, points: np.ndarray, progress=None) -> np.ndarray:
        """The generalized winding number (see :meth:`TriangleTree.winding`)."""
        progress = CheckOnly(progress)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(points))
        for start in range(0, len(points), QUERY_CHUNK):
            progress.check()
            out[start:start + QUERY_CHUNK] = self.tree.winding(points[start:start + QUERY_CHUNK])
        return out

    def _chunked(self, points, progress, signed: bool):
        progress = CheckOnly(progress)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        sdf = np.empty(n)
        closest = np.empty((n, 3))
        face = np.empty(n, dtype=np.int64)
        for start in range(0, n, QUERY_CHUNK):
            progress.check()
            p = points[start:start + QUERY_CHUNK]
            _, guess = self._kd.query(p, k=1)
            dist, q, pos, region = self.tree.closest(p, np.asarray(guess, dtype=np.int64))
            if signed:
                dist = np.where(self._inside(p, q, pos, region), -dist, dist)
            sdf[start:start + len(p)] = dist
            closest[start:start + len(p)] = q
            face[start:start + len(p)] = self.tree.perm[pos]
        return sdf, closest, face

    def _inside(self, p, q, pos, region) -> np.ndarray:
        if self.sign == "winding":
            return self.tree.winding(p) >= 0.5
        normal = self._fn[pos]
        on_edge = (region >= 1) & (region <= 3)
        normal[on_edge] = self._en[pos[on_edge], region[on_edge] - 1]
        on_vertex = region >= 4
        normal[on_vertex] = self._vn[self._faces[pos[on_vertex], region[on_vertex] - 4]]
        return _dot(p - q, normal) < 0


# --------------------------------------------------------------------------------------------
# collections on disk


@dataclass
class Collection:
    """A loaded collection: ``root`` folder and its validated ``manifest``."""

    root: Path
    manifest: dict = field(repr=False)

    @property
    def names(self) -> list[str]:
        return list(self.manifest["names"])

    @property
    def train(self) -> list[str]:
        return list(self.manifest["train"])

    @property
    def test(self) -> list[str]:
        return list(self.manifest["test"])

    @property
    def val(self) -> list[str]:
        """The validation shapes: not trained on, not in the test split; a bench chooses its
        settings on these so that the numbers it reports on ``test`` never saw the choice."""
        return list(self.manifest.get("val", []))

    @property
    def source(self) -> str:
        return self.manifest["source"]

    @property
    def family(self) -> str | None:
        return self.manifest["family"]

    def __len__(self) -> int:
        return len(self.manifest["names"])

    def __contains__(self, name) -> bool:
        return name in self.manifest["shapes"]

    def record(self, name: str) -> dict:
        """The manifest's entry of one shape."""
        if name not in self.manifest["shapes"]:
            shown = ", ".join(self.manifest["names"][:5])
            raise SDFReconError(f"the collection in {self.root} has no shape '{name}' (it has "
                                f"{len(self)}: {shown}{', ...' if len(self) > 5 else ''}).")
        return self.manifest["shapes"][name]

    def path(self, name: str) -> Path:
        return self.root / self.record(name)["file"]

    def mesh(self, name: str) -> Mesh:
        """The shape's mesh (normalised frame)."""
        return read_mesh(self.path(name))

    def sample_path(self, name: str) -> Path:
        """Where the shape's training samples are cached (see :meth:`cache_target`)."""
        return self.cache_target(SAMPLES_DIR, name)

    def cache_target(self, kind: str, name: str) -> Path:
        """Where a cache of ``kind`` (one of :data:`CACHE_DIRS`) for shape ``name`` is
        written: in the collection's folder, or, where that cannot be written (read-only
        storage, someone else's folder), in the user's cache folder (:func:`user_cache_dir`)."""
        self.record(name)
        return self._cache_dir(kind) / f"{name}.npz"

    def find_cache(self, kind: str, name: str, read):
        """(``read(path)`` of the first cache of ``kind`` for ``name`` that gives a value, or
        None; the path to write a fresh one to). The collection's own folder is read first, so
        caches shipped with a read-only collection are used."""
        own = self.root / kind / f"{name}.npz"
        target = self.cache_target(kind, name)
        for path in dict.fromkeys([own, target]):
            if path.is_file():
                value = read(path)
                if value is not None:
                    return value, target
        return None, target

    def _cache_dir(self, kind: str) -> Path:
        if kind not in CACHE_DIRS:
            raise ValueError(f"unknown cache {kind!r}")
        known = self.__dict__.setdefault("_caches", {})
        if kind not in known:
            own = self.root / kind
            elsewhere = user_cache_dir() / "collections" / hashlib.sha256(
                os.fsencode(os.path.realpath(self.root))).hexdigest()[:16] / kind
            for place in (own, elsewhere):
                if _can_write(place):
                    known[kind] = place
                    break
            else:
                raise SDFReconError(f"the collection {self.root} cannot be written (read-only "
                                    f"storage?) and neither can the cache folder {elsewhere}; "
                                    "set SDF_RECON_CACHE to a folder that can be written, or "
                                    "copy the collection somewhere writable.")
        return known[kind]


def user_cache_dir() -> Path:
    """Where caches go when a collection's own folder cannot be written: ``SDF_RECON_CACHE``,
    else the platform's user cache folder (``XDG_CACHE_HOME`` or ``~/.cache`` on Linux)."""
    given = os.environ.get("SDF_RECON_CACHE")
    if given:
        return Path(given)
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local"
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "blender_sdf_recon"


def _can_write(folder: Path) -> bool:
    """Whether files can be made in ``folder`` (made if missing): tried, not guessed from the
    permission bits, which say nothing about read-only mounts."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".probe", suffix=TEMP_SUFFIX)
        os.close(fd)
        os.unlink(probe)
        return True
    except OSError:
        return False


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, data: dict, sweep_stale: bool = True) -> None:
    with atomic_write(path, "w", newline="\n", sweep_stale=sweep_stale) as fh:
        json.dump(data, fh, indent=1, allow_nan=False)
        fh.write("\n")


@dataclass
class SplitSettings:
    """How ``collection generate`` and ``collection import`` split the shapes (their options are
    generated from these fields; :func:`_check_fractions` adds that the two leave shapes to
    train on)."""

    test_fraction: float = spec(0.2, "Share of shapes held out for testing", min=0.0,
                                max=0.99, label="Test Fraction")
    val_fraction: float = spec(0.0, "Share of shapes held out for validation: for choosing "
                               "settings, neither trained on nor tested", min=0.0, max=0.99,
                               label="Validation Fraction")
    seed: int = seed_spec("Seed of the split (and of a generated family's parameters)")


def _check_count(count, what: str, most: int) -> int:
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or not \
            1 <= int(count) <= most:
        raise SDFReconError(f"the {what} must be a whole number from 1 to {most}, not {count!r}.")
    return int(count)


def _check_fraction(fraction, what: str = "test") -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, int | float | np.floating) or \
            not 0.0 <= float(fraction) < 1.0:
        raise SDFReconError(f"the {what} fraction must be a number from 0 up to (not "
                            f"including) 1, not {fraction!r}.")
    return float(fraction)


def _check_fractions(test_fraction, val_fraction) -> tuple[float, float]:
    test, val = _check_fraction(test_fraction), _check_fraction(val_fraction, "validation")
    if test + val >= 1.0:
        raise SDFReconError(f"the test and validation fractions ({test:g} + {val:g}) must leave "
                            "shapes to train on (their sum below 1).")
    return test, val


def _split(names: list[str], fraction: float, seed: int,
           val_fraction: float = 0.0) -> tuple[list[str], list[str], list[str]]:
    """A fixed split (train, test, val): ``round(fraction * len)`` test shapes drawn by the
    seed, then ``round(val_fraction * len)`` validation shapes drawn from the rest by a stream
    of their own (so the test split is the same with or without a validation split), at least
    one training shape; each list in the order of ``names``."""
    n_test = min(int(round(fraction * len(names))), len(names) - 1)
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(b"split")]))
    test = set(rng.permutation(len(names))[:n_test].tolist())
    rest = [i for i in range(len(names)) if i not in test]
    n_val = min(int(round(val_fraction * len(names))), len(rest) - 1)
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(b"validation")]))
    val = {rest[j] for j in rng.permutation(len(rest))[:n_val].tolist()}
    return ([m for i, m in enumerate(names) if i not in test and i not in val],
            [m for i, m in enumerate(names) if i in test],
            [m for i, m in enumerate(names) if i in val])


#: the folders a collection's own caches live in (made by samples() and by training the ONet,
#: SAP and IM-NET spaces): part of the collection, so --overwrite replaces them with it
CACHE_DIRS = (SAMPLES_DIR, "onet", "sap", "voxels")
#: ``.NAME.build-XXXXXXXX.tmp`` / ``.NAME.old-XXXXXXXX.tmp``: a collection being built beside
#: the old one, and the old one during the swap
_BUILD_TAGS = ("build-", "old-")


def _site(out) -> Path:
    """The folder a collection goes to (a link to a folder is followed: the collection is
    built beside the folder it points to)."""
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise SDFReconError(f"the output {root} is a file; give a folder for the collection.")
    if root.is_symlink():
        root = Path(os.path.realpath(root))
    root.parent.mkdir(parents=True, exist_ok=True)
    return root


def _check_replaceable(root: Path, overwrite: bool) -> None:
    """Refuse to build where a non-empty folder is, unless it is a collection and
    ``overwrite`` is given; refuse a collection folder holding files that are not its own."""
    if not root.exists():
        return
    entries = list(root.iterdir())
    if not entries:
        return
    if not overwrite:
        raise SDFReconError(f"the output folder {root} is not empty; choose an empty or new "
                            "folder, or add --overwrite to replace the collection in it.")
    if not (root / MANIFEST).is_file():
        raise SDFReconError(f"--overwrite replaces a collection, but {root} is not a shape "
                            f"collection (it has no {MANIFEST}); choose an empty or new "
                            "folder.")
    old = load(root)  # refuses a damaged manifest
    other = {e.name for e in entries} - {MANIFEST, *CACHE_DIRS} - \
        {old.record(n)["file"] for n in old.names}
    if other:
        raise SDFReconError(f"the output folder {root} holds files that are not part of its "
                            f"collection ({', '.join(sorted(other)[:3])}); --overwrite would "
                            "delete them. Move them away or choose another folder.")


def _build_name(root: Path, tag: str) -> str:
    return temp_prefix(root.name, root.parent)[:-len(TEMP_TAG)] + "." + tag


def _remove_dead_builds(root: Path) -> None:
    """Under the folder's lock: remove what killed runs left beside it (a half-built
    collection); an old collection caught between the two renames of a swap is put back."""
    names = {tag: _build_name(root, tag) for tag in _BUILD_TAGS}
    for entry in root.parent.iterdir():
        if not entry.name.endswith(TEMP_SUFFIX) or not entry.is_dir() or entry.is_symlink():
            continue
        if entry.name.startswith(names["old-"]) and not root.exists():
            entry.rename(root)
        elif entry.name.startswith(names["build-"]) or entry.name.startswith(names["old-"]):
            shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders in one atomic step (Linux's renameat2 RENAME_EXCHANGE); False where
    the system or the file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    return False


def _swap_in(build: Path, root: Path) -> None:
    """Put the finished collection ``build`` where ``root`` is, in one step where the system
    allows (else two renames, which a later run repairs if it is killed between them)."""
    if not root.exists():
        os.rename(build, root)
        return
    if not any(root.iterdir()):
        root.rmdir()
        os.rename(build, root)
        return
    if _exchange(build, root):
        shutil.rmtree(build, ignore_errors=True)  # now the old collection
        return
    old = Path(tempfile.mkdtemp(dir=root.parent, prefix=_build_name(root, "old-"),
                                suffix=TEMP_SUFFIX))
    old.rmdir()
    os.rename(root, old)
    try:
        os.rename(build, root)
    except BaseException:
        os.rename(old, root)
        raise
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def _building(out, overwrite: bool):
    """A new collection for folder ``out``: yields the hidden folder beside it to write into
    (``.NAME.build-XXXXXXXX.tmp``), then swaps it in when the block succeeds. The folder is
    locked against other writers meanwhile; a failure, Ctrl-C or SIGTERM removes the build and
    leaves what was at ``out`` untouched."""
    root = _site(out)
    with FolderLock(root, "collection folder"):
        _remove_dead_builds(root)  # first: an old collection it puts back must be checked too
        _check_replaceable(root, overwrite)
        build = None
        try:
            try:
                build = Path(tempfile.mkdtemp(dir=root.parent, suffix=TEMP_SUFFIX,
                                              prefix=_build_name(root, "build-")))
            except OSError as exc:
                raise write_error(root, exc) from None
            os.chmod(build, 0o777 & ~_umask())
            yield build
            _swap_in(build, root)
        except BaseException:
            if build is not None:
                shutil.rmtree(build, ignore_errors=True)
            raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _name_width(count: int) -> int:
    return max(4, len(str(count - 1)))


def shape_seed(seed: int, index: int) -> int:
    """The seed of shape ``index`` of a generated collection: independent streams, so that
    collections of neighbouring seeds share no shapes."""
    state = np.random.SeedSequence([seed, index]).generate_state(2, dtype=np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])


def generate(family: str, count: int, seed: int, out, test_fraction: float = 0.2,
             progress=None, resolution: int = DEFAULT_RESOLUTION,
             overwrite: bool = False, val_fraction: float = 0.0) -> Collection:
    """A collection of ``count`` shapes of ``family`` in folder ``out``, named
    ``<family>_0000`` and up, shape ``i`` made by :func:`~.families.make` with
    :func:`shape_seed` ``(seed, i)``; ``round(test_fraction * count)`` of them (drawn by
    ``seed``) form the test split and ``round(val_fraction * count)`` the validation split
    (:func:`_split`). The collection is built in a hidden folder beside ``out``
    and swapped in only when complete (``overwrite``: replacing the collection there), with
    ``out`` locked against other writers meanwhile: a generation that fails or is cancelled
    (Ctrl-C, SIGTERM) leaves whatever was at ``out`` untouched."""
    family = check_family(family)
    count = _check_count(count, "number of shapes", MAX_SHAPES)
    seed = check_seed(seed)
    fraction, val_fraction = _check_fractions(test_fraction, val_fraction)
    resolution = check_resolution(resolution)
    progress = ensure(progress)
    names = [f"{family}_{i:0{_name_width(count)}d}" for i in range(count)]
    train, test, val = _split(names, fraction, seed, val_fraction)
    shapes: dict[str, dict] = {}
    with _building(out, overwrite) as build:
        for i, name in enumerate(names):
            progress.update("generating", i / count, f"{name} ({i + 1} of {count})")
            mesh, params = make(family, shape_seed(seed, i), resolution, progress=progress)
            report = closed_report(mesh)
            path = build / f"{name}.ply"
            write_mesh(path, mesh)
            shapes[name] = {"file": path.name, "faces": mesh.num_faces,
                            "vertices": mesh.num_vertices, "sha256": _sha256(path),
                            "watertight": report.watertight,
                            "sign": "pseudonormal" if report.watertight else "winding",
                            "params": params}
        manifest = {"format": FORMAT, "version": FORMAT_VERSION, "source": "family",
                    "family": family, "seed": seed, "test_fraction": fraction,
                    "val_fraction": val_fraction, "unit_radius": UNIT_RADIUS,
                    "resolution": resolution, "names": names, "train": train, "test": test,
                    "val": val, "shapes": shapes}
        _write_json(build / MANIFEST, manifest)
    progress.update("generating", 1.0, f"{count} shapes")
    return Collection(Path(out), manifest)


# -- import ------------------------------------------------------------------------------------


def _clean(mesh: Mesh) -> Mesh:
    """Bit-identical vertices merged, faces that repeat a vertex or have no area (relative to
    the mesh's size) dropped, unused vertices dropped."""
    verts = mesh.vertices + 0.0  # -0.0 and 0.0 are one position
    rows = np.ascontiguousarray(verts).view(np.dtype((np.void, 24))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[mesh.faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & \
        (faces[:, 2] != faces[:, 0])
    merged = Mesh(verts[first], faces[keep])
    if merged.num_faces:
        lo, hi = merged.bounds()
        size = float((hi - lo).max())
        merged = Mesh(merged.vertices, merged.faces[merged.face_areas() > (1e-12 * size) ** 2])
    return merged.remove_faces(np.ones(merged.num_faces, dtype=bool))


def _prepare_import(mesh: Mesh, path: Path) -> tuple[Mesh, np.ndarray, float]:
    """The mesh cleaned (see :func:`_clean`) and normalised: (mesh, centre, scale) with
    ``x_collection = (x_source - centre) * scale``. Refuses what has no surface, no volume or
    too many faces."""
    if mesh.num_faces == 0:
        raise InputFileError(path, "has no faces; a surface mesh is needed to import a shape.")
    if mesh.num_faces > MAX_IMPORT_FACES:
        raise ResourceError(f"{path.name}: {mesh.num_faces} faces is more than the "
                            f"{MAX_IMPORT_FACES} a shape may have; decimate it first (e.g. "
                            "Blender's Decimate modifier).")
    degenerate = InputFileError(path, "is degenerate: every face has zero area (all corners on "
                                "a line or at one point, at the file's precision).")
    mesh = mesh.remove_faces(np.ones(mesh.num_faces, dtype=bool))  # unused vertices out
    lo, hi = mesh.bounds()
    if not (np.isfinite(hi - lo).all() and (hi - lo).max() < 1e100):
        raise InputFileError(path, "has coordinates too large to measure distances in; scale "
                             "it down first.")
    mesh = _clean(mesh)
    if mesh.num_faces == 0:
        raise degenerate
    mesh, centre, scale = normalise(mesh)
    # scaled into the unit sphere, vertices far smaller than the whole may coincide
    again = _clean(mesh)
    if again.num_faces == 0:
        raise degenerate
    if again.num_faces != mesh.num_faces or again.num_vertices != mesh.num_vertices:
        again, centre2, scale2 = normalise(again)
        centre, scale = centre + centre2 / scale, scale * scale2
    lo, hi = again.bounds()
    centred = again.vertices - (lo + hi) / 2
    spread = np.linalg.eigvalsh(centred.T @ centred)  # principal moments, ascending
    if not spread[0] > 1e-18 * spread[2]:
        raise InputFileError(path, "is flat (all vertices in one plane), so it encloses no "
                             "volume; import a solid's surface.")
    return again, centre, scale


def _orient_closed_components(mesh: Mesh) -> tuple[Mesh, bool]:
    """Turn every closed component whose faces point inwards (negative volume) outwards."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces
    nv = mesh.num_vertices
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(nv, nv))
    _, label = connected_components(graph, directed=False)
    comp = label[f[:, 0]]
    tri = mesh.triangles()
    volume = np.bincount(comp, _dot(tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0)
    flip = (volume < 0)[comp]
    if not flip.any():
        return mesh, False
    faces = f.copy()
    faces[flip] = faces[flip][:, ::-1]
    return Mesh(mesh.vertices, faces), True


def _probe_winding(mesh: Mesh, signed: SignedDistance, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Winding numbers at probe points just off the surface on both sides (along the face
    normal by :data:`PROBE_OFFSET`) and uniform in the unit sphere, with their distance to
    the surface."""
    pts, normals = sample_surface(mesh, 1000, seed)
    rng = np.random.default_rng(seed)
    uniform = _uniform_ball(rng, 1000)
    probes = np.concatenate([pts + PROBE_OFFSET * normals, pts - PROBE_OFFSET * normals,
                             uniform])
    return signed.winding(probes), signed.unsigned(probes)


def _import_one(path: Path, seed: int, progress) -> tuple[Mesh, dict]:
    mesh, centre, scale = _prepare_import(read_any_mesh(path), path)
    report = closed_report(mesh)
    reoriented = False
    if report.watertight:
        mesh, reoriented = _orient_closed_components(mesh)
    signed = SignedDistance(mesh, "winding", progress=progress)
    w, dist = _probe_winding(mesh, signed, seed)
    clear = dist > 2 * PROBE_OFFSET / 3
    if (w[clear] < -0.5).sum() > (w[clear] > 0.5).sum():
        # consistently oriented, but inwards (an open mesh: no volume to test before)
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
        w, reoriented = -w, not reoriented
    inverted = (w[clear] < -0.5).mean() if clear.any() else 0.0
    ambiguous = ((np.abs(w[clear]) > 0.25) & (np.abs(w[clear]) < 0.75)).mean() \
        if clear.any() else 1.0
    if inverted > AMBIGUOUS_LIMIT:
        raise InputFileError(path, "has parts whose faces point inwards and parts whose faces "
                             "point outwards, so inside and outside cannot be told apart; make "
                             "the normals consistent (Blender: Mesh > Normals > Recalculate "
                             "Outside) and import again.")
    if ambiguous > AMBIGUOUS_LIMIT:
        raise InputFileError(path, f"is too open to tell inside from outside ({ambiguous:.0%} "
                             "of test points near the surface are neither clearly inside nor "
                             "outside); close its holes (Blender: Mesh > Clean Up > Fill "
                             "Holes) or make its normals consistent, and import again.")
    if not (w[clear] >= 0.5).any():
        raise InputFileError(path, "encloses no volume (no point near it is inside); import a "
                             "solid's surface.")
    record = {"source": path.name, "centre": [float(c) for c in centre], "scale": float(scale),
              "faces": mesh.num_faces, "vertices": mesh.num_vertices,
              "watertight": report.watertight, "reoriented": bool(reoriented),
              "boundary_edges": report.boundary_edges,
              # winding for every import: a closed mesh may still intersect itself
              "sign": "winding"}
    return mesh, record


def _import_name(stem: str, taken: set[str]) -> str:
    """A shape name from a file name: letters and digits of every script kept (``ü.ply`` is
    ``ü``, ``椅子.stl`` is ``椅子``; NFC, as macOS stores names decomposed), anything else
    turned into ``_``; names differing only in case get a number."""
    stem = unicodedata.normalize("NFC", stem)
    base = re.sub(r"[^\w.-]", "_", stem)[:100].strip("._-") or "shape"
    name, i = base, 1
    while name.casefold() in taken:
        i += 1
        name = f"{base}_{i}"
    taken.add(name.casefold())
    return name


def import_folder(src, out, test_fraction: float = 0.2, seed: int = 0, progress=None,
                  overwrite: bool = False, val_fraction: float = 0.0) -> Collection:
    """A collection of the meshes (.ply, .obj, .stl, .off) directly inside folder ``src``,
    written to ``out``. Each mesh is cleaned (bit-identical vertices merged, zero-area faces
    dropped), normalised to the unit sphere (its ``centre`` and ``scale`` recorded), closed
    components turned outwards, and checked: a mesh that is empty, degenerate, flat, too big,
    or so open or inconsistently oriented that the winding number cannot tell inside from
    outside is refused with an error naming it. Names come from the file names; ``seed``
    draws the split (test and validation fractions as in :func:`generate`). Files whose names
    begin with a dot (macOS's ``._chair.ply``, hidden files) are skipped. Like
    :func:`generate`, the collection is swapped in only when complete: a failed or interrupted
    import leaves whatever was at ``out`` untouched."""
    src = Path(src)
    if not src.is_dir():
        raise SDFReconError(f"the folder to import, {src}, does not exist or is not a folder.")
    files = sorted(p for p in src.iterdir() if p.suffix.lower() in MESH_SUFFIXES
                   and not p.name.startswith(".") and p.is_file())
    if not files:
        raise SDFReconError(f"the folder {src} holds no mesh files ({', '.join(MESH_SUFFIXES)}).")
    if len(files) > MAX_SHAPES:
        raise ResourceError(f"the folder {src} holds {len(files)} meshes, more than the "
                            f"{MAX_SHAPES} a collection may have.")
    fraction, val_fraction = _check_fractions(test_fraction, val_fraction)
    seed = check_seed(seed)
    progress = ensure(progress)
    if Path(out).resolve() == src.resolve():
        raise SDFReconError("the output folder must not be the folder being imported.")
    taken: set[str] = set()
    names: list[str] = []
    shapes: dict[str, dict] = {}
    with _building(out, overwrite) as build:
        for i, path in enumerate(files):
            progress.update("importing", i / len(files), f"{path.name} ({i + 1} of "
                            f"{len(files)})")
            mesh, record = _import_one(path, seed, progress)
            name = _import_name(path.stem, taken)
            target = build / f"{name}.ply"
            write_mesh(target, mesh)
            record.update(file=target.name, sha256=_sha256(target))
            names.append(name)
            shapes[name] = record
        train, test, val = _split(names, fraction, seed, val_fraction)
        manifest = {"format": FORMAT, "version": FORMAT_VERSION, "source": "import",
                    "family": None, "seed": seed, "test_fraction": fraction,
                    "val_fraction": val_fraction, "unit_radius": UNIT_RADIUS,
                    "source_folder": str(src.resolve()), "names": names, "train": train,
                    "test": test, "val": val, "shapes": shapes}
        _write_json(build / MANIFEST, manifest)
    progress.update("importing", 1.0, f"{len(names)} shapes")
    return Collection(Path(out), manifest)


# -- load ------------------------------------------------------------------------------------


def _bad(path: Path, what: str) -> InputFileError:
    return InputFileError(path, f"is damaged: {what}. Make the collection again (generate or "
                          "import).")


def _validate(path: Path, data) -> dict:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputFileError(path, "is not a shape collection manifest (its 'format' is not "
                             f"'{FORMAT}').")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise _bad(path, "'version' is not a positive whole number")
    if version > FORMAT_VERSION:
        raise InputFileError(path, f"was written by a newer version of the add-on (collection "
                             f"format {version}; this one reads {FORMAT_VERSION}). Update the "
                             "add-on.")
    source = data.get("source")
    if source not in ("family", "import"):
        raise _bad(path, "'source' is neither 'family' nor 'import'")
    if source == "family" and data.get("family") not in FAMILIES:
        raise _bad(path, f"'family' is not one of {', '.join(FAMILIES)}")
    names = data.get("names")
    if not isinstance(names, list) or not names or len(names) > MAX_SHAPES:
        raise _bad(path, "'names' is not a non-empty list")
    for name in names:
        if not isinstance(name, str) or not _NAME.match(name):
            raise _bad(path, f"the shape name {str(name)[:40]!r} is not a plain file name")
    if len({n.casefold() for n in names}) != len(names):
        raise _bad(path, "a shape name appears twice")
    train, test, val = data.get("train"), data.get("test"), data.get("val", [])
    if not isinstance(train, list) or not isinstance(test, list) or \
            not isinstance(val, list) or \
            not all(isinstance(n, str) for n in train + test + val) or \
            sorted(train + test + val) != sorted(names):
        raise _bad(path, "'train', 'test' and 'val' do not divide 'names' between them")
    shapes = data.get("shapes")
    if not isinstance(shapes, dict) or set(shapes) != set(names):
        raise _bad(path, "'shapes' does not hold one entry per name")
    for name in names:
        rec = shapes[name]
        if not isinstance(rec, dict):
            raise _bad(path, f"the entry of '{name}' is not an object")
        if rec.get("file") != f"{name}.ply":
            raise _bad(path, f"the file of '{name}' is not '{name}.ply'")
        for key in ("faces", "vertices"):
            value = rec.get(key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise _bad(path, f"'{key}' of '{name}' is not a positive whole number")
        if not isinstance(rec.get("watertight"), bool):
            raise _bad(path, f"'watertight' of '{name}' is not true or false")
        if rec.get("sign") not in ("pseudonormal", "winding") or \
                (rec["sign"] == "pseudonormal" and not rec["watertight"]):
            raise _bad(path, f"'sign' of '{name}' is not a method that fits the mesh")
        if not isinstance(rec.get("sha256"), str) or not _SHA.match(rec["sha256"]):
            raise _bad(path, f"'sha256' of '{name}' is not a SHA-256 digest")
        if source == "family" and not isinstance(rec.get("params"), dict):
            raise _bad(path, f"'{name}' has no 'params'")
        if source == "import":
            centre, scale = rec.get("centre"), rec.get("scale")
            if not isinstance(centre, list) or len(centre) != 3 or not all(
                    isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c)
                    for c in centre) or isinstance(scale, bool) or \
                    not isinstance(scale, int | float) or not (math.isfinite(scale) and scale > 0):
                raise _bad(path, f"the normalisation ('centre', 'scale') of '{name}' is not "
                           "valid")
    return data


def load(folder) -> Collection:
    """The collection in ``folder``, its manifest validated and every mesh file present.
    Mesh contents are checked against their SHA-256 when samples are made, not here."""
    root = Path(folder)
    if not root.is_dir():
        raise SDFReconError(f"the collection folder {root} does not exist or is not a folder.")
    path = root / MANIFEST
    if not path.is_file():
        raise InputFileError(path, f"not found: {root} is not a shape collection (it has no "
                             f"{MANIFEST}). Make one with 'collection generate' or "
                             "'collection import'.")
    size = path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise InputFileError(path, f"is {size} bytes, more than a collection manifest can be "
                             f"({MAX_MANIFEST_BYTES}).")
    raw = path.read_bytes()
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise _bad(path, "it is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(path, f"is damaged: {exc.msg} (column {exc.colno}). Make the "
                             "collection again (generate or import).", line=exc.lineno) from None
    except RecursionError:
        raise _bad(path, "it is nested too deeply") from None
    manifest = _validate(path, data)
    missing = [n for n in manifest["names"] if not (root / manifest["shapes"][n]["file"]).is_file()]
    if missing:
        shown = ", ".join(f"{n}.ply" for n in missing[:5])
        raise SDFReconError(f"the collection in {root} lacks {len(missing)} of its mesh files "
                            f"({shown}{', ...' if len(missing) > 5 else ''}); make it again or "
                            "restore them.")
    return Collection(root, manifest)


# --------------------------------------------------------------------------------------------
# training samples


def _uniform_ball(rng: np.random.Generator, count: int) -> np.ndarray:
    direction = rng.normal(size=(count, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    return direction * rng.random((count, 1)) ** (1.0 / 3.0)


def sample_counts(count: int) -> tuple[int, int, int]:
    """(near, nearer, uniform) for a total of ``count`` samples."""
    near = int(round(SAMPLE_SHARES[0] * count))
    nearer = int(round(SAMPLE_SHARES[1] * count))
    return near, nearer, count - near - nearer


def _sample_key(record: dict, sha: str, count: int, seed: int) -> str:
    return json.dumps({"sampling": SAMPLING_VERSION, "mesh_sha256": sha, "count": count,
                       "seed": seed, "shares": list(SAMPLE_SHARES),
                       "sigmas": list(SAMPLE_SIGMAS), "sign": record["sign"]}, sort_keys=True)


def _compute_samples(mesh: Mesh, sign: str, count: int, seed: int, name: str, progress,
                     done: float, share: float) -> tuple[np.ndarray, np.ndarray]:
    """DeepSDF samples of one shape: ``near`` surface points + N(0, 0.05^2) noise per axis,
    ``nearer`` ones + N(0, 0.0158^2), ``uniform`` in the unit sphere (in that order), with
    the exact signed distance of each to the mesh."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode())]))
    near, nearer, uniform = sample_counts(count)
    surface, _ = sample_surface(mesh, near + nearer, int(rng.integers(2**63)))
    sigma = np.repeat(np.array(SAMPLE_SIGMAS), [near, nearer])[:, None]
    xyz = np.concatenate([surface + sigma * rng.normal(size=surface.shape),
                          _uniform_ball(rng, uniform)])
    progress.check()
    signed = SignedDistance(mesh, sign, progress=progress)
    sdf = np.empty(count)
    step = QUERY_CHUNK * 8
    for start in range(0, count, step):
        sdf[start:start + step] = signed.query(xyz[start:start + step], progress)[0]
        progress.update("sampling", done + share * min(start + step, count) / count,
                        f"{name}: {min(start + step, count)} of {count} points")
    return xyz.astype(np.float32), sdf.astype(np.float32)


def _read_cache(path: Path, key: str, count: int):
    data = npzcache.read(path, key)
    if data is None or "xyz" not in data or "sdf" not in data:
        return None
    xyz, sdf = data["xyz"], data["sdf"]
    if xyz.shape != (count, 3) or sdf.shape != (count,) or xyz.dtype != np.float32 or \
            sdf.dtype != np.float32:
        return None
    return xyz, sdf


def _write_cache(path: Path, key: str, xyz: np.ndarray, sdf: np.ndarray) -> None:
    npzcache.write(path, key, compressed=False, xyz=xyz, sdf=sdf)


def checked_sha256(collection: Collection, name: str) -> str:
    """The SHA-256 of shape ``name``'s mesh file, refused when it no longer matches the
    manifest's (the manifest's facts about it, such as watertightness, would no longer hold)."""
    path = collection.path(name)
    try:
        sha = _sha256(path)
    except OSError as exc:
        raise InputFileError(path, f"cannot be read: {exc.strerror or exc}.") from None
    if sha != collection.record(name)["sha256"]:
        raise InputFileError(path, "has changed since the collection was made (its SHA-256 "
                             "no longer matches the manifest); make the collection again.")
    return sha


def samples(collection: Collection, names: str | Sequence[str],
            count: int = DEFAULT_SAMPLE_COUNT, seed: int = 0, progress=None):
    """DeepSDF training samples of one shape (``names`` a string: returns ``(xyz, sdf)``) or of
    several (a list: returns ``{name: (xyz, sdf)}``).

    ``xyz`` is (count, 3) float32 in the collection's normalised frame, ``sdf`` (count,)
    float32 the exact signed distance to the mesh (negative inside). Of the ``count`` points,
    45 % are surface points (uniform by area) moved by Gaussian noise of standard deviation
    0.05 per axis, 45 % by 0.0158 (variances 0.0025 and 0.00025), and 10 % are uniform in the
    unit sphere, in that order (see :func:`sample_counts`). The same collection, shape,
    ``count`` and ``seed`` give the same samples.

    Results are cached in ``DIR/samples/<name>.npz`` (written atomically), keyed by the mesh
    file's SHA-256 and the sampling parameters: a later call with the same key reads the
    file, any change computes and replaces it. A mesh file whose SHA-256 differs from the
    manifest's is refused (the manifest's facts about it, such as watertightness, would no
    longer hold). Progress is reported per shape and per chunk, and a cancel stops the work
    within a chunk (well under a second).
    """
    single = isinstance(names, str)
    wanted = [names] if single else list(names)
    count = _check_count(count, "number of samples", MAX_SAMPLE_COUNT)
    seed = check_seed(seed)
    progress = ensure(progress)
    result = {}
    for i, name in enumerate(wanted):
        record = collection.record(name)
        share = 1.0 / len(wanted)
        progress.update("sampling", i * share, f"{name} ({i + 1} of {len(wanted)})")
        sha = checked_sha256(collection, name)
        key = _sample_key(record, sha, count, seed)
        cached, cache = collection.find_cache(SAMPLES_DIR, name,
                                              lambda p, k=key: _read_cache(p, k, count))
        if cached is None:
            cached = _compute_samples(collection.mesh(name), record["sign"], count, seed, name,
                                      progress, i * share, share)
            _write_cache(cache, key, *cached)
        result[name] = cached
    progress.update("sampling", 1.0, f"{len(wanted)} shape(s)")
    return result[wanted[0]] if single else result


# --------------------------------------------------------------------------------------------
# input clouds of a collection's shapes (what the ONet and SAP spaces are trained and tested on)

#: points of an input cloud, as the Shape As Points and Occupancy Networks documents use
INPUT_POINTS = 3000


def noise_sigma(noise: float) -> float:
    """The standard deviation, in a collection's unit-sphere frame, of input noise ``noise``
    given in the documents' convention (a fraction of the unit box their shapes fill: 0.005,
    0.025); a collection's shapes span about 2 units, hence twice the number."""
    return 2.0 * float(noise)


def input_cloud(mesh: Mesh, count: int = INPUT_POINTS, noise: float = 0.0, seed: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points drawn by area on ``mesh`` with Gaussian noise of ``noise`` (see
    :func:`noise_sigma`) added to the positions, and the exact normals of the faces they were
    drawn from (positions-only methods ignore them); the same seed gives the same cloud."""
    from ..meshing.mesh import sample_surface

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5A9]))
    points, normals = sample_surface(mesh, int(count), seed=int(rng.integers(2**31)))
    if noise > 0:
        points = points + rng.normal(scale=noise_sigma(noise), size=points.shape)
    return points, normals
