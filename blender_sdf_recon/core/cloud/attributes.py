"""Per-point attributes (colour, intensity) read with a cloud and carried onto its mesh. No bpy.

**Colour** is held in memory as *linear* RGB, float32 in [0, 1], whatever the file stored:
files store sRGB-encoded values (8-bit, 16-bit or float), which :func:`colours_from_file`
scales to [0, 1] and decodes with the sRGB transfer curve. Everything that mixes colours
(duplicates merged by cleaning, the transfer onto the mesh) mixes these linear values, so an
average of red and green is the physical mix, not a darker sRGB one; writers encode back to
sRGB (:func:`to_srgb8`), and Blender's float colour attributes take the linear values as they
are.

**Intensity** is kept as the file stored it (float32; LAS: 0-65535, Leica ``.pts``: -2048 to
2047, E57: within the file's declared limits).

**Transfer onto the mesh** (:func:`transfer`): each mesh vertex gets the weighted mean of its
:data:`TRANSFER_K` nearest input points, weights ``1 / (d**2 + s**2)`` where ``d`` is the
distance to the point and ``s`` the cloud's typical spacing: nearer points count more, a
vertex exactly on a point still blends with its neighbours (no division by zero, no speckle
from one noisy point), and far points fade quadratically. The search is approximate within
:data:`TRANSFER_EPS` and looks :data:`TRANSFER_REACH` spacings far (what the step costs at
1 M points: docs/benchmarks.md, *Colour*).
"""

from __future__ import annotations

import numpy as np

#: names of the attributes a cloud can carry, in the order reports list them
NAMES = ("color", "intensity")
#: nearest input points blended into each mesh vertex
TRANSFER_K = 6
#: mesh vertices queried at a time (bounds the (block, K) temporaries)
TRANSFER_BLOCK = 1 << 18
#: the neighbour search of the transfer is approximate: each neighbour found is within
#: (1 + TRANSFER_EPS) of the true k-th nearest distance, and points farther than
#: TRANSFER_REACH typical spacings are not looked for (a vertex with none that near gets its
#: k nearest wherever they are). bench/colour_bench.py chooses k and then this tolerance on
#: its validation shape (the fewest neighbours, then the loosest search, whose error stays
#: within a tenth of an 8-bit step of the best exact search) and measures the step's cost
TRANSFER_EPS = 1.0
TRANSFER_REACH = 4.0


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1), float32."""
    v = np.asarray(values, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB-encoded, float32."""
    v = np.clip(np.asarray(values, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92,
                    1.055 * v ** (1.0 / 2.4) - 0.055).astype(np.float32)


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear colours -> sRGB 8-bit (uint8), as PLY ``uchar red green blue`` stores them."""
    return np.round(linear_to_srgb(linear) * 255.0).astype(np.uint8)


def colour_scale(dtype, values: np.ndarray | None = None) -> float:
    """The value of full intensity for colours stored as ``dtype``: 255 for 8-bit, 65535 for
    16-bit, 1 for floats. A 16-bit field whose values all fit 8 bits is 8-bit data in a wide
    field (LAS writers often do this), judged from ``values`` when given."""
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return 1.0
    if dt.itemsize == 1:
        return 255.0
    if values is not None and len(values) and int(np.max(values)) <= 255:
        return 255.0
    return float(np.iinfo(dt).max) if dt.kind in "iu" else 1.0


_LUTS: dict = {}


def _lut(scale: int) -> np.ndarray:
    """Linear values of the sRGB codes 0..scale (8- or 16-bit), computed once."""
    if scale not in _LUTS:
        _LUTS[scale] = srgb_to_linear(np.arange(scale + 1, dtype=np.float32) / np.float32(scale))
    return _LUTS[scale]


def colours_from_file(raw: np.ndarray, scale: float, path=None, line_of=None,
                      unit: str = "line", integer: bool = False) -> np.ndarray:
    """(N, 3) stored sRGB values with full intensity ``scale`` -> (N, 3) linear float32.
    ``integer``: the values are whole numbers (a file's 8- or 16-bit fields), decoded by a
    lookup table (much quicker than the curve on 10 M points in a scratch run).

    Raises :class:`~..errors.InputFileError` naming the first bad rows for values that are
    not finite or outside ``[0, scale]`` (a float colour of 3.7, an 8-bit field holding -1)."""
    from ..errors import InputFileError

    raw = np.asarray(raw)
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise InputFileError(path, f"colours have shape {raw.shape}; expected one red, green "
                             "and blue value per point.")
    values = raw.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(values).all(axis=1) & (values >= 0).all(axis=1)
                & (values <= scale * (1 + 1e-6)).all(axis=1))
    if bad.any():
        rows = np.nonzero(bad)[0]
        lines = line_of(rows) if line_of is not None else rows + 1
        shown = ", ".join(str(int(x)) for x in lines[:5]) + (", ..." if len(lines) > 5 else "")
        what = {"line": "lines", "vertex": "vertices"}.get(unit, "points")
        limit = f"{scale:g}"
        raise InputFileError(path, f"{len(rows):,} colour(s) are outside 0 to {limit} or not "
                             f"numbers ({what} {shown}). Fix those values, or read the file "
                             "without colours (--no-colour).",
                             line=int(lines[0]) if unit == "line" and path is not None else None)
    if integer and scale in (255.0, 65535.0):
        return _lut(int(scale))[values.astype(np.uint16)]
    return srgb_to_linear(values / np.float32(scale))


def check(attributes: dict | None, n: int, path=None) -> dict:
    """The attributes of an ``n``-point cloud, checked: known names, one value per point,
    finite, colours within [0, 1]. Returns a new dict of float32 arrays."""
    from ..errors import InputFileError

    out = {}
    for name, value in (attributes or {}).items():
        if value is None:
            continue
        if name not in NAMES:
            raise InputFileError(path, f"unknown point attribute {name!r}; known: "
                                 f"{', '.join(NAMES)}.")
        arr = np.asarray(value, dtype=np.float32)
        want = (n, 3) if name == "color" else (n,)
        if arr.shape != want:
            raise InputFileError(path, f"the {name} attribute has {len(arr):,} values for "
                                 f"{n:,} points (shape {arr.shape}, expected {want}); give "
                                 "one value per point.")
        finite = np.isfinite(arr)
        if not finite.all():
            row = int(np.nonzero(~finite.reshape(n, -1).all(axis=1))[0][0])
            raise InputFileError(path, f"the {name} attribute is not a number at point "
                                 f"{row + 1:,}; fix or drop it.")
        if name == "color" and (arr.min(initial=0) < 0 or arr.max(initial=0) > 1):
            row = int(np.nonzero(((arr < 0) | (arr > 1)).any(axis=1))[0][0])
            raise InputFileError(path, f"colour values must lie in 0 to 1 (linear); point "
                                 f"{row + 1:,} has {arr[row].tolist()}.")
        out[name] = arr
    return out


def subset(attributes: dict, rows) -> dict:
    """The attributes of the points ``rows`` (a mask or indices)."""
    return {k: v[rows] for k, v in attributes.items()}


def merge(attributes: dict, labels: np.ndarray, count: int) -> dict:
    """Each group's mean (``labels``: every point's group, ``count`` groups): merged
    duplicates average their colours (linear, so the mean is the physical mix)."""
    sizes = np.bincount(labels, minlength=count).astype(np.float64)
    out = {}
    for name, value in attributes.items():
        cols = value.reshape(len(value), -1)
        mean = np.empty((count, cols.shape[1]), dtype=np.float32)
        for c in range(cols.shape[1]):
            mean[:, c] = np.bincount(labels, weights=cols[:, c], minlength=count) / sizes
        out[name] = mean.reshape((count,) + value.shape[1:])
    return out


def transfer(points: np.ndarray, attributes: dict, vertices: np.ndarray, spacing: float,
             k: int = TRANSFER_K, tree=None, progress=None, eps: float = TRANSFER_EPS) -> dict:
    """The attributes at ``vertices``: the ``1/(d**2 + spacing**2)``-weighted mean of the
    ``k`` nearest of ``points`` (same frame; see the module docstring), found within
    ``(1 + eps)`` of the true distances (0: exact). ``tree``: a ``scipy.spatial.cKDTree`` of
    ``points`` already built."""
    from scipy.spatial import cKDTree

    if not attributes or len(vertices) == 0:
        return {}
    k = int(min(k, len(points)))
    if tree is None:  # built once, for queries only: the quicker build
        tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    s = max(float(spacing), 1e-12 * float(np.max(tree.maxes - tree.mins) or 1.0))
    s2 = s * s
    out = {name: np.empty((len(vertices),) + v.shape[1:], dtype=np.float32)
           for name, v in attributes.items()}
    for start in range(0, len(vertices), TRANSFER_BLOCK):
        if progress is not None:
            progress.check()
        block = vertices[start:start + TRANSFER_BLOCK]
        d, idx = tree.query(block, k=k, workers=-1, eps=eps,
                            distance_upper_bound=TRANSFER_REACH * s)
        if k == 1:
            d, idx = d[:, None], idx[:, None]
        far = ~np.isfinite(d[:, 0])
        if far.any():  # nothing within reach (a surface the method made far from the points)
            d_far, i_far = tree.query(block[far], k=k, workers=-1)
            d[far], idx[far] = d_far.reshape(-1, k), i_far.reshape(-1, k)
        missing = ~np.isfinite(d)  # fewer than k within reach: those slots weigh nothing
        if missing.any():
            idx[missing] = 0
        w = 1.0 / (d * d + s2)
        w /= w.sum(axis=1, keepdims=True)
        w = w.astype(np.float32)
        for name, value in attributes.items():
            target = out[name][start:start + len(block)]
            for j in range(k):  # slot by slot: no (block, k, 3) temporary
                # np.take gathers whole rows; value[idx[:, j]] took over twice as long
                part = np.take(value, idx[:, j], axis=0, out=target if j == 0 else None)
                part *= w[:, j, None] if part.ndim == 2 else w[:, j]
                if j:
                    target += part
    if "color" in out:
        np.clip(out["color"], 0.0, 1.0, out=out["color"])
    return out


def describe(attributes: dict | None) -> str:
    """'colour and intensity', 'colour', or '' for the report."""
    names = [{"color": "colour"}.get(n, n) for n in NAMES if attributes and n in attributes]
    return " and ".join(names)
