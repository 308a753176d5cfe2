"""Set metrics for generative / shape-space evaluation: COV, MMD and 1-NNA. No bpy.

These compare a *set* of generated shapes with a *set* of reference shapes (a held-out test
split), as in Achlioptas et al. (latent-GAN) and IM-NET when light-field descriptors are not
used. Every shape is a point cloud; meshes are sampled (area-weighted, seeded) first.

Distance between two clouds ``A`` (n points) and ``B`` (m points), with ``d(a, B)`` the
Euclidean distance from ``a`` to its nearest point of ``B``:

- ``chamfer_l1(A, B) = (mean_a d(a, B) + mean_b d(b, A)) / 2``
- ``chamfer_l2(A, B) = (mean_a d(a, B)^2 + mean_b d(b, A)^2) / 2``

The two directions are **averaged** (half their sum), the convention of :mod:`.metrics`. Several
published implementations (Achlioptas et al.'s among them) *sum* the two directions: their MMD
is twice ours. COV and 1-NNA only compare distances with each other, so the factor does not
change them. Nothing is normalised: distances are in the shapes' own units, so put both sets in
the same frame and scale (a unit box or sphere, say) before comparing with published numbers.

Matrix convention: in ``D[i, j]`` the **rows are generated** shapes and the **columns are
reference** shapes. ``D_gg`` (generated x generated) and ``D_rr`` (reference x reference) have
rows and columns from the same set; their diagonals are ignored.

Ties are exact equalities of float distances (exact copies give exactly 0; sampled clouds
almost never tie otherwise). Both tie rules are chosen so that no metric depends on the order of
the shapes in a set (see :func:`coverage` and :func:`one_nna`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import SDFReconError
from ..meshing.mesh import Mesh, sample_surface
from ..progress import ensure
from ..spec import seed_spec, spec

#: points sampled on each mesh unless told otherwise (the count the literature uses)
DEFAULT_SET_SAMPLES = 2048


@dataclass
class SetEvaluationSettings:
    """What ``evaluate-set`` takes (its options are generated from these fields)."""

    # no maximum: the memory estimate bounds it (max_memory_gb)
    samples: int = spec(DEFAULT_SET_SAMPLES, "Points sampled on each mesh", min=1,
                        label="Samples")
    seed: int = seed_spec("Sampling seed")
    max_memory_gb: float = spec(8.0, "Refuse sample counts whose estimated memory exceeds "
                                "this", min=0.01, max=1e6, label="Memory Limit (GB)")

#: keys of the metrics in :func:`evaluate_sets`'s result, in the order tables show them
SET_METRIC_KEYS = ["cov_l1", "mmd_l1", "one_nna_l1", "cov_l2", "mmd_l2", "one_nna_l2"]

#: mesh files :func:`evaluate_dirs` reads
MESH_SUFFIXES = (".ply", ".obj")

#: the file in a folder that may name the shapes to use (its "test" list, else its "names")
COLLECTION_FILE = "collection.json"

_CHAMFER_PHASE = "chamfer distances"


class Chamfer(NamedTuple):
    """Chamfer-L1 and Chamfer-L2 (floats for one pair, arrays for a matrix)."""

    l1: float | np.ndarray
    l2: float | np.ndarray


# --------------------------------------------------------------------------------------------
# Chamfer distances


def _as_cloud(points, what: str) -> np.ndarray:
    try:
        cloud = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise SDFReconError(f"{what} is not an array of numbers; give an (n, 3) point "
                            "array or a Mesh.") from None
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise SDFReconError(f"{what} has shape {cloud.shape}; a point cloud is an (n, 3) array "
                            "with at least one point.")
    if not np.isfinite(cloud).all():
        raise SDFReconError(f"{what} has a NaN or infinite coordinate.")
    return cloud


class _Prepared:
    """Clouds with one KD-tree each. Each cloud is stored in its tree's order: spatially close
    points are queried one after another, which makes the queries faster (the means do not
    depend on the order)."""

    def __init__(self, clouds: list[np.ndarray]):
        from scipy.spatial import cKDTree

        self.trees = [cKDTree(c) for c in clouds]
        self.points = [c[t.indices] for c, t in zip(clouds, self.trees, strict=True)]

    def pair(self, i: int, j: int) -> tuple[float, float]:
        d_ij = self.trees[j].query(self.points[i])[0]
        d_ji = self.trees[i].query(self.points[j])[0]
        l1 = 0.5 * (float(d_ij.mean()) + float(d_ji.mean()))
        l2 = 0.5 * (float(np.mean(d_ij * d_ij)) + float(np.mean(d_ji * d_ji)))
        return l1, l2


class _PairCounter:
    """Progress across several matrices computed as one phase; checks for a cancel per pair."""

    def __init__(self, progress, total: int):
        self.progress = progress
        self.total = max(total, 1)
        self.done = 0

    def step(self) -> None:
        self.done += 1
        if self.done == self.total or self.done % 8 == 0:
            self.progress.update(_CHAMFER_PHASE, self.done / self.total,
                                 f"pair {self.done} of {self.total}")
        else:
            self.progress.check()


def _self_block(prep: _Prepared, idx: list[int], counter: _PairCounter) -> Chamfer:
    n = len(idx)
    l1, l2 = np.zeros((n, n)), np.zeros((n, n))
    for a in range(n):
        for b in range(a + 1, n):
            l1[a, b], l2[a, b] = prep.pair(idx[a], idx[b])
            l1[b, a], l2[b, a] = l1[a, b], l2[a, b]
            counter.step()
    return Chamfer(l1, l2)


def _cross_block(prep: _Prepared, rows: list[int], cols: list[int],
                 counter: _PairCounter) -> Chamfer:
    l1, l2 = np.zeros((len(rows), len(cols))), np.zeros((len(rows), len(cols)))
    for a, i in enumerate(rows):
        for b, j in enumerate(cols):
            l1[a, b], l2[a, b] = prep.pair(i, j)
            counter.step()
    return Chamfer(l1, l2)


def chamfer_distance(a, b) -> Chamfer:
    """Chamfer-L1 and Chamfer-L2 between two point clouds ``a`` (n, 3) and ``b`` (m, 3).

    Both are the **mean of the two directions** (see the module docstring); L1 averages
    Euclidean nearest-neighbour distances, L2 their squares.
    """
    prep = _Prepared([_as_cloud(a, "cloud a"), _as_cloud(b, "cloud b")])
    return Chamfer(*prep.pair(0, 1))


def chamfer_matrix(rows, cols=None, progress=None) -> Chamfer:
    """Pairwise Chamfer-L1 and -L2 matrices between two lists of point clouds.

    ``rows`` and ``cols`` are sequences of (n_i, 3) arrays (counts may differ between clouds).
    The result's ``l1[i, j]`` / ``l2[i, j]`` is the distance between ``rows[i]`` and
    ``cols[j]``; pass generated shapes as rows and reference shapes as columns. With ``cols``
    omitted the matrices are ``rows`` against itself: each unordered pair is computed once, so
    they are exactly symmetric with an exactly zero diagonal.

    One KD-tree per cloud, two nearest-neighbour queries per pair. ``progress`` gets phase
    "chamfer distances"; a cancel takes effect within a few pairs (raises ``Cancelled``).
    """
    progress = ensure(progress)
    row_clouds = [_as_cloud(c, f"row cloud {i}") for i, c in enumerate(rows)]
    if cols is None:
        prep = _Prepared(row_clouds)
        n = len(row_clouds)
        counter = _PairCounter(progress, n * (n - 1) // 2)
        return _self_block(prep, list(range(n)), counter)
    col_clouds = [_as_cloud(c, f"column cloud {j}") for j, c in enumerate(cols)]
    prep = _Prepared(row_clouds + col_clouds)
    m, k = len(row_clouds), len(col_clouds)
    counter = _PairCounter(progress, m * k)
    return _cross_block(prep, list(range(m)), list(range(m, m + k)), counter)


# --------------------------------------------------------------------------------------------
# set metrics on distance matrices


def _matrix(d, name: str, square: bool = False) -> np.ndarray:
    try:
        arr = np.asarray(d, dtype=np.float64)
    except (TypeError, ValueError):
        raise SDFReconError(f"{name} is not a matrix of numbers.") from None
    if arr.ndim != 2 or arr.size == 0:
        raise SDFReconError(f"{name} has shape {arr.shape}; a non-empty 2-D distance matrix "
                            "is needed.")
    if square and arr.shape[0] != arr.shape[1]:
        raise SDFReconError(f"{name} has shape {arr.shape}; it must be square (a set against "
                            "itself).")
    if np.isnan(arr).any():
        raise SDFReconError(f"{name} contains NaN; every distance must be a number.")
    return arr


def coverage(d) -> float:
    """COV: the fraction of reference shapes that are the nearest neighbour of at least one
    generated shape.

    ``d`` is (generated, reference): row ``i`` holds generated shape ``i``'s distances to all
    reference shapes. Each generated shape is matched to its nearest reference shape; COV is
    the number of distinct matched reference shapes over the number of reference shapes.

    Ties: when several reference shapes are at exactly the same smallest distance from a
    generated shape, all of them count as matched. (An ``argmin`` would pick the first, making
    COV depend on the order of the reference set; the two rules agree whenever there are no
    exact ties.)
    """
    d = _matrix(d, "the generated x reference matrix")
    nearest = d == d.min(axis=1, keepdims=True)
    return float(nearest.any(axis=0).mean())


def mmd(d) -> float:
    """MMD (minimum matching distance): for each reference shape the distance to its closest
    generated shape, averaged over the reference shapes.

    ``d`` is (generated, reference), so this is the mean over columns of each column's minimum.
    Ties do not matter (only the minimum value is used). Lower is better; it measures fidelity
    (every reference shape has a close generated one), not diversity.
    """
    d = _matrix(d, "the generated x reference matrix")
    return float(d.min(axis=0).mean())


def one_nna(d_gg, d_rr, d_gr) -> float:
    """1-NNA: accuracy of the leave-one-out 1-nearest-neighbour classifier that tells generated
    from reference shapes (Lopez-Paz & Oquab's two-sample test, used by PointFlow and others).

    ``d_gg`` is (generated x generated), ``d_rr`` (reference x reference), ``d_gr``
    (generated x reference, rows generated). Each shape of either set is classified by the
    label of its nearest neighbour among all *other* shapes of both sets (diagonals are
    ignored); the result is the fraction classified correctly over all ``G + R`` shapes.

    0.5 is ideal (the sets cannot be told apart); 1.0 means perfectly separable sets. Values
    well *below* 0.5 mean generated shapes sit closer to reference shapes than to each other,
    the mark of copies: a generated set made of exact copies of distinct reference shapes
    scores 0.

    Ties: when a shape's nearest neighbour in its own set and its nearest neighbour in the
    other set are at exactly the same distance, the classifier cannot decide between the two
    labels and guesses with a fair coin: that shape counts 0.5. So a collection where every
    cloud is the same scores exactly 0.5, whatever the order or the set sizes. The only shape
    of a set of one has no neighbour of its own label, so it always counts as wrong.
    """
    d_gg = _matrix(d_gg, "the generated x generated matrix", square=True)
    d_rr = _matrix(d_rr, "the reference x reference matrix", square=True)
    d_gr = _matrix(d_gr, "the generated x reference matrix")
    if d_gr.shape != (len(d_gg), len(d_rr)):
        raise SDFReconError(f"the generated x reference matrix has shape {d_gr.shape}, but the "
                            f"sets have {len(d_gg)} generated and {len(d_rr)} reference shapes; "
                            f"it must be ({len(d_gg)}, {len(d_rr)}).")

    def score(own: np.ndarray, other: np.ndarray) -> np.ndarray:
        own = own.copy()
        np.fill_diagonal(own, np.inf)  # leave one out
        near_own, near_other = own.min(axis=1), other.min(axis=1)
        return np.where(near_own < near_other, 1.0, np.where(near_own == near_other, 0.5, 0.0))

    correct = score(d_gg, d_gr).sum() + score(d_rr, d_gr.T).sum()
    return float(correct / (len(d_gg) + len(d_rr)))


# --------------------------------------------------------------------------------------------
# sets of shapes


def _check_count(name: str, value, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise SDFReconError(f"{name} is {value!r}; it must be a whole number of at least "
                            f"{least}.")
    return int(value)


def _sample_seed(seed: int, which: int, index: int) -> int:
    """The sampling seed of shape ``index`` of set ``which`` (0 generated, 1 reference): every
    shape gets its own stream, so the same mesh in both sets gets independent samples."""
    return int(np.random.SeedSequence([seed, which, index]).generate_state(1)[0])


def _shape_cloud(item, what: str, samples: int, seed: int) -> np.ndarray:
    if isinstance(item, Mesh):
        if item.num_faces == 0:
            raise SDFReconError(f"{what} has no faces; a mesh with triangles (or an (n, 3) "
                                "point array) is needed.")
        if not item.face_areas().sum() > 0:
            raise SDFReconError(f"{what} has zero area, so no points can be sampled on it.")
        return sample_surface(item, samples, seed)[0]
    return _as_cloud(item, what)


def _evaluate_clouds(gen: list[np.ndarray], ref: list[np.ndarray], samples: int, seed: int,
                     progress) -> dict:
    m, k = len(gen), len(ref)
    prep = _Prepared(gen + ref)
    g_idx, r_idx = list(range(m)), list(range(m, m + k))
    counter = _PairCounter(progress, m * (m - 1) // 2 + k * (k - 1) // 2 + m * k)
    progress.update(_CHAMFER_PHASE, 0.0, f"{counter.total} pairs")
    d_gr = _cross_block(prep, g_idx, r_idx, counter)
    d_gg = _self_block(prep, g_idx, counter)
    d_rr = _self_block(prep, r_idx, counter)
    sizes = [len(c) for c in gen + ref]
    out = {}
    for key in ("l1", "l2"):
        gr, gg, rr = getattr(d_gr, key), getattr(d_gg, key), getattr(d_rr, key)
        out[f"cov_{key}"] = coverage(gr)
        out[f"mmd_{key}"] = mmd(gr)
        out[f"one_nna_{key}"] = one_nna(gg, rr, gr)
    out.update({"generated": m, "reference": k, "samples": samples, "seed": seed,
                "points_min": int(min(sizes)), "points_max": int(max(sizes)),
                "chamfer": "mean of the two directions"})
    return out


def evaluate_sets(generated, reference, samples: int = DEFAULT_SET_SAMPLES, seed: int = 0,
                  progress=None) -> dict:
    """COV, MMD and 1-NNA of a generated set against a reference set, under Chamfer-L1 and -L2.

    Each item of ``generated`` / ``reference`` is a :class:`.Mesh` (sampled with
    :func:`.mesh.sample_surface`, ``samples`` points; shape ``i`` of set ``s`` uses a seed
    derived from ``(seed, s, i)``, so results are reproducible and the two sets' samples are
    independent) or an (n, 3) point array, used exactly as given.

    Returns ``cov_l1, mmd_l1, one_nna_l1, cov_l2, mmd_l2, one_nna_l2`` (see
    :data:`SET_METRIC_KEYS`; conventions in the module docstring and in :func:`coverage`,
    :func:`mmd`, :func:`one_nna`) and the counts used: ``generated`` and ``reference`` (shapes
    per set), ``samples`` (points asked per mesh), ``points_min`` / ``points_max`` (points in
    the smallest and largest cloud actually compared), ``seed``, and ``chamfer`` (the
    direction convention, in words).

    Cost: one KD-tree query pair per pair of shapes, ``(G + R)(G + R - 1) / 2`` pairs in all.
    """
    progress = ensure(progress)
    progress.set_phases({"sampling surfaces": 0.05, _CHAMFER_PHASE: 0.95})
    samples = _check_count("samples", samples, 1)
    seed = _check_count("seed", seed, 0)
    labels = ("generated", "reference")
    sets = [list(generated), list(reference)]
    for label, items in zip(labels, sets, strict=True):
        if not items:
            raise SDFReconError(f"the {label} set is empty; give at least one shape.")
    total, done = len(sets[0]) + len(sets[1]), 0
    clouds: list[list[np.ndarray]] = [[], []]
    for which, items in enumerate(sets):
        for i, item in enumerate(items):
            progress.update("sampling surfaces", done / total)
            clouds[which].append(_shape_cloud(item, f"{labels[which]} shape {i}", samples,
                                              _sample_seed(seed, which, i)))
            done += 1
    return _evaluate_clouds(clouds[0], clouds[1], samples, seed, progress)


# --------------------------------------------------------------------------------------------
# folders


def _listed_names(folder: Path) -> list[str] | None:
    """The names ``collection.json`` lists (its "test" list, else its "names" list), or None when
    there is no such file or it has neither list."""
    path = folder / COLLECTION_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SDFReconError(f"{path}: cannot be read as JSON ({exc}); fix or remove it to use "
                            "every mesh in the folder.") from None
    if not isinstance(data, dict):
        raise SDFReconError(f"{path}: expected a JSON object with a \"test\" or \"names\" list, "
                            f"found a {type(data).__name__}.")
    key = "test" if "test" in data else "names" if "names" in data else None
    if key is None:
        return None
    names = data[key]
    if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
        raise SDFReconError(f"{path}: \"{key}\" must be a list of shape names (strings).")
    if not names:
        raise SDFReconError(f"{path}: the \"{key}\" list is empty; name at least one shape.")
    seen = set()
    for name in names:
        if name in seen:
            raise SDFReconError(f"{path}: \"{key}\" lists '{name}' twice.")
        seen.add(name)
    return names


def _resolve(folder: Path, name: str) -> Path:
    where = folder / COLLECTION_FILE
    if Path(name).suffix.lower() in MESH_SUFFIXES:
        candidates = [folder / name]
    else:
        candidates = [folder / (name + s) for s in (".ply", ".obj", ".PLY", ".OBJ")]
    found = [c for c in candidates if c.is_file()]
    if not found:
        tried = " or ".join(c.name for c in candidates[:2])
        raise SDFReconError(f"{where} lists '{name}', but there is no {tried} in {folder}.")
    if len(found) > 1:
        raise SDFReconError(f"{where} lists '{name}', which matches both "
                            f"{found[0].name} and {found[1].name}; name the file with its "
                            "extension.")
    return found[0]


def mesh_files(folder, label: str = "mesh") -> list[Path]:
    """The mesh files of a folder that :func:`evaluate_dirs` uses: those its ``collection.json``
    names (the "test" list, else "names"; an entry without an extension finds ``name.ply`` or
    ``name.obj``); else, in a folder of results (``space generate``), those its
    ``outputs.json`` lists (refused when that run did not finish); else every ``.ply`` /
    ``.obj`` file, sorted by name."""
    p = Path(folder)
    if not p.exists():
        raise SDFReconError(f"the {label} folder {p} does not exist.")
    if not p.is_dir():
        raise SDFReconError(f"the {label} folder {p} is not a folder.")
    names = _listed_names(p)
    if names is not None:
        return [_resolve(p, n) for n in names]
    from ..io.safeio import read_outputs

    listed = read_outputs(p)  # a folder of results: only what the last run wrote
    if listed is not None:
        files = [p / n for n in listed if Path(n).suffix.lower() in MESH_SUFFIXES]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise SDFReconError(f"{p / 'outputs.json'} lists {', '.join(missing[:3])}, which "
                                f"{'is' if len(missing) == 1 else 'are'} missing; run the "
                                "command that wrote the folder again.")
        if not files:
            raise SDFReconError(f"the {label} folder {p}: its last run wrote no meshes (see "
                                "outputs.json).")
        return files
    files = sorted((f for f in p.iterdir()
                    if f.suffix.lower() in MESH_SUFFIXES and f.is_file()), key=lambda f: f.name)
    if not files:
        raise SDFReconError(f"the {label} folder {p} has no .ply or .obj meshes.")
    return files


#: memory per sampled point per shape of the set metrics (the cloud, its KD-tree and its
#: reordered copy): the measured peaks per point, with headroom (bench/safety_bench.py,
#: docs/benchmarks.md, *Data safety*, memory of the metrics)
SET_BYTES_PER_POINT = 110
SET_SLACK_BYTES = 256 << 20


def check_set_memory(shapes: int, samples: int, limit_gb: float = 8.0) -> int:
    """Refuse ``samples`` points on each of ``shapes`` shapes when the estimate exceeds
    ``limit_gb`` or 90 % of the free memory; returns the estimate in bytes."""
    from ..meshing.grid import available_memory, format_bytes

    samples = _check_count("--samples", samples, 1)
    need = SET_BYTES_PER_POINT * int(shapes) * samples + SET_SLACK_BYTES
    limit = limit_gb * 1024**3
    avail = available_memory()
    if need > limit or (avail is not None and need > 0.9 * avail):
        bound = (f"the limit of {format_bytes(limit)}" if need > limit else
                 f"the {format_bytes(avail)} free")
        raise SDFReconError(f"--samples {samples:,} on each of {shapes:,} shapes needs about "
                            f"{format_bytes(need)} of memory, more than {bound}. Lower "
                            f"--samples (the literature uses {DEFAULT_SET_SAMPLES:,}) or raise "
                            "--max-memory-gb.")
    return need


def evaluate_dirs(gen_dir, ref_dir, samples: int = DEFAULT_SET_SAMPLES, seed: int = 0,
                  progress=None, max_memory_gb: float = 8.0) -> dict:
    """:func:`evaluate_sets` on the meshes of two folders (see :func:`mesh_files` for which).

    Each mesh is read and sampled at once (memory holds the samples, not the meshes); the
    samples equal those :func:`evaluate_sets` draws for the same meshes in the same order, so
    both give the same numbers. The result adds ``generated_dir``, ``reference_dir``,
    ``generated_files`` and ``reference_files`` (file names, in order).

    A missing or empty folder, a bad ``collection.json`` or an unreadable mesh raises
    :class:`.SDFReconError` naming the folder or file.
    """
    from ..io.pointio import read_mesh

    progress = ensure(progress)
    progress.set_phases({"reading meshes": 0.2, _CHAMFER_PHASE: 0.8})
    samples = _check_count("samples", samples, 1)
    seed = _check_count("seed", seed, 0)
    files = [mesh_files(gen_dir, "generated"), mesh_files(ref_dir, "reference")]
    check_set_memory(len(files[0]) + len(files[1]), samples, max_memory_gb)
    total, done = len(files[0]) + len(files[1]), 0
    clouds: list[list[np.ndarray]] = [[], []]
    for which, paths in enumerate(files):
        for i, path in enumerate(paths):
            progress.update("reading meshes", done / total, path.name)
            mesh = read_mesh(path)
            clouds[which].append(_shape_cloud(mesh, f"mesh {path}", samples,
                                              _sample_seed(seed, which, i)))
            done += 1
    out = _evaluate_clouds(clouds[0], clouds[1], samples, seed, progress)
    out.update({"generated_dir": str(gen_dir), "reference_dir": str(ref_dir),
                "generated_files": [f.name for f in files[0]],
                "reference_files": [f.name for f in files[1]]})
    return out


# --------------------------------------------------------------------------------------------
# report


def format_table(result: dict) -> str:
    """A short table of :func:`evaluate_sets`' (or :func:`evaluate_dirs`') result."""
    pts = (f"{result['points_min']}" if result["points_min"] == result["points_max"]
           else f"{result['points_min']}-{result['points_max']}")
    lines = [f"{result['generated']} generated vs {result['reference']} reference shapes, "
             f"{pts} points each, seed {result['seed']}",
             f"{'':<12}{'COV':>9}{'MMD':>13}{'1-NNA':>9}"]
    for key, label in (("l1", "Chamfer-L1"), ("l2", "Chamfer-L2")):
        lines.append(f"{label:<12}{100 * result[f'cov_{key}']:>8.2f}%"
                     f"{_number(result[f'mmd_{key}']):>13}"
                     f"{100 * result[f'one_nna_{key}']:>8.2f}%")
    lines.append("COV: higher is better; MMD: lower; 1-NNA: closest to 50%. Chamfer = mean of "
                 "the two directions.")
    return "\n".join(lines)


def _number(value: float) -> str:
    if value == 0 or not math.isfinite(value):
        return f"{value:g}"
    return f"{value:.4g}" if 1e-3 <= abs(value) < 1e4 else f"{value:.3e}"
