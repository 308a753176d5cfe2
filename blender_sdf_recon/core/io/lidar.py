"""Reading scanner point files: LAS/LAZ (laspy, LAZ through lazrs) and E57 (pye57's libE57). No bpy.

Both readers stream like the text and PLY readers of :mod:`.pointio`: the (N, 3) float64
positions (and normals, colour, intensity) are allocated once, from the file's point count
checked against the bytes really present, and filled a block of :data:`CHUNK_POINTS` points at
a time, so that reading peaks at about the arrays returned plus one block
(bench/lidar_bench.py, "Peak memory of reading LAZ").

**LAS/LAZ**: positions are ``X * scale + offset`` in float64, so a UTM-sized file (offsets of
5e5 and 4e6, millimetre scale) keeps every digit. Colour comes from the RGB point formats
(16-bit fields; 8-bit values in them are recognised as such), intensity always (LAS stores
it for every point); normals from extra-bytes dimensions named like ``NormalX``/``normal_x``/
``nx`` (else none: the import estimates them). ``classes`` keeps only those classification
codes. An uncompressed file must hold every point its header promises; a compressed one is
allocated for what its bytes can plausibly hold (:data:`LAZ_POINTS_PER_BYTE`) and grown up to
the header's count, so that a lying count costs nothing, and ends early with an error.

**E57**: every scan (``data3D`` entry) is read, its pose (quaternion w, x, y, z and a
translation) applied in float64, and the scans merged into one frame; cartesian or spherical
coordinates, points flagged invalid skipped, colour scaled by the scan's ``colorLimits``,
intensity, and normals of the ``nor:`` extension. libE57 checks every page's checksum, so a
damaged or truncated file is refused before its data are used.

Every problem is an :class:`~..errors.InputFileError` naming the file, what was wrong and how
to fix it; the libraries' own exceptions are turned into one such sentence.
"""

from __future__ import annotations

import logging
import math
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import Cancelled, InputFileError, MissingNormalsError, SDFReconError
from .pointio import ESTIMATE_HINT, PointCloud, _check_path, _open, _shrink, validate_cloud

#: points decoded at a time (one laspy chunk, one fill of the E57 buffers)
CHUNK_POINTS = 1 << 19
#: rows of colour decoded to linear at a time (bounds colours_from_file's temporaries)
COLOUR_ROWS = 1 << 18
#: a compressed LAS is allocated for at most this many points per byte of point data (real
#: scans take several bytes per point) and grown towards the header's count only as points
#: really arrive: a header that lies costs no allocation
LAZ_POINTS_PER_BYTE = 4
#: LAS point formats with red, green, blue
RGB_FORMATS = (2, 3, 5, 7, 8, 10)
#: extra-bytes spellings of a normal (lower case, without "_" and spaces), first match wins
NORMAL_TRIPLES = (("normalx", "normaly", "normalz"), ("nx", "ny", "nz"),
                  ("normal0", "normal1", "normal2"))
#: the ASPRS standard classes, for messages
LAS_CLASSES = {0: "never classified", 1: "unclassified", 2: "ground", 3: "low vegetation",
               4: "medium vegetation", 5: "high vegetation", 6: "building", 7: "low point",
               8: "model key point", 9: "water", 10: "rail", 11: "road surface",
               12: "overlap", 13: "wire guard", 14: "wire conductor", 15: "transmission tower",
               16: "wire connector", 17: "bridge deck", 18: "high noise"}
#: E57 surface normals (libE57's extension)
E57_NORMALS = ("nor:normalX", "nor:normalY", "nor:normalZ")
#: errors passed through untouched when a library's own are turned into an InputFileError:
#: the project's errors, a cancel, and a MemoryError (an unbounded allocation is a bug here,
#: never the user's file)
_PASS = (SDFReconError, Cancelled, MemoryError)


def _is_panic(exc: BaseException) -> bool:
    """A Rust panic inside lazrs (an index out of bounds on damaged data): pyo3 raises it as
    ``pyo3_runtime.PanicException``, a BaseException, so ``except Exception`` misses it."""
    return type(exc).__name__ == "PanicException"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0].strip() if text else type(exc).__name__
    return line[:160].rstrip(".")


@contextmanager
def _quiet(name: str):
    """The library's own log lines held back while reading (laspy logs a failed LAZ backend or
    a short read as an error before raising or returning): the reader's one sentence says it."""
    logger = logging.getLogger(name)

    def drop(record):
        return record.levelno >= logging.CRITICAL

    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def _grow(arrays: list, rows: int) -> list:
    """Each array (or None) grown in place (realloc) to ``rows`` rows."""
    for a in arrays:
        if a is not None:
            a.resize((rows,) + a.shape[1:], refcheck=False)
    return arrays


def _decode_colours(colours: np.ndarray, scale: float, p: Path,
                    integer: bool = False) -> np.ndarray:
    """Stored sRGB values (float32, full intensity ``scale``) decoded to linear in place, a
    block at a time; a value out of range is refused with colours_from_file's message about
    the whole cloud."""
    from ..cloud import attributes as attrs

    for start in range(0, len(colours), COLOUR_ROWS):
        block = colours[start:start + COLOUR_ROWS]
        with np.errstate(invalid="ignore"):
            ok = bool(np.isfinite(block).all() and block.min(initial=0) >= 0
                      and block.max(initial=0) <= scale * (1 + 1e-6))
        if not ok:  # the message counts every bad value: decode the whole cloud to raise it
            attrs.colours_from_file(colours, scale, p, unit="point")
        block[...] = attrs.colours_from_file(block, scale, p, unit="point", integer=integer)
    return colours


def _finish(p: Path, points, normals, require_normals: bool, attributes: dict,
            info: dict) -> PointCloud:
    cloud = validate_cloud(points, normals, p, require_normals=require_normals, unit="point",
                           own=True)
    cloud.attributes = attributes
    cloud.info = info
    return cloud


# --------------------------------------------------------------------------------------------
# LAS / LAZ


def _keep_table(p: Path, classes) -> np.ndarray | None:
    """A 256-entry lookup of the classification codes to keep, or None to keep all."""
    if classes is None:
        return None
    table = np.zeros(256, dtype=bool)
    try:
        codes = [int(c) for c in classes]
    except (TypeError, ValueError):
        raise InputFileError(p, f"classes must be whole numbers (LAS classification codes), "
                             f"not {classes!r}.") from None
    for code in codes:
        if not 0 <= code <= 255:
            raise InputFileError(p, f"LAS classification codes run from 0 to 255; {code} is "
                                 "not one.")
        table[code] = True
    if not codes:
        raise InputFileError(p, "no classes chosen; give at least one LAS classification "
                             "code (e.g. 2 for ground), or keep all.")
    return table


def _describe_classes(counts: np.ndarray) -> str:
    present = np.nonzero(counts)[0]
    parts = [f"{c} ({LAS_CLASSES[c]}, {counts[c]:,})" if c in LAS_CLASSES else
             f"{c} ({counts[c]:,})" for c in present[:12]]
    if len(present) > 12:
        parts.append(f"and {len(present) - 12} more")
    return ", ".join(parts)


def _normal_dims(point_format) -> tuple | None:
    """The extra-bytes dimension names holding a normal: three names, or one 3-element one."""
    extra = list(point_format.extra_dimension_names)
    plain = {name.lower().replace("_", "").replace(" ", ""): name for name in extra}
    for triple in NORMAL_TRIPLES:
        if all(t in plain for t in triple):
            return tuple(plain[t] for t in triple)
    for key in ("normal", "normals"):
        name = plain.get(key)
        if name is not None and point_format.dimension_by_name(name).num_elements == 3:
            return (name,)
    return None


def _check_las_header(p: Path, size: int) -> None:
    """The counts of the LAS header that laspy trusts, bounded by the file's bytes before it
    reads them: a VLR count of billions would have it loop over VLR headers for minutes."""
    import struct

    with _open(p) as fh:
        head = fh.read(375)
    if head[:4] != b"LASF":
        raise InputFileError(p, "is not a LAS/LAZ file (it does not start with 'LASF'). "
                             "Check the file, or export it as LAS or LAZ again.")
    if len(head) < 227:
        raise InputFileError(p, f"is only {size:,} bytes, too short for a LAS header: it is "
                             "truncated. Export it again.")
    header_size, data_start, vlrs = struct.unpack_from("<HII", head, 94)
    if not 227 <= header_size <= data_start <= size:
        raise InputFileError(p, f"its header says the points start at byte {data_start:,} "
                             f"(after a header of {header_size:,} bytes), which the file "
                             f"({size:,} bytes) cannot be: the header is damaged. Export the "
                             "file again.")
    if vlrs * 54 > max(size - header_size, 0):  # a VLR header alone takes 54 bytes
        raise InputFileError(p, f"its header counts {vlrs:,} variable-length records, more "
                             f"than the file's {size:,} bytes can hold: the header is "
                             "damaged. Export the file again.")
    if head[24:26] >= b"\x01\x04" and header_size >= 247 and len(head) >= 247:
        first, evlrs = struct.unpack_from("<QI", head, 235)
        if evlrs and (first > size or evlrs * 60 > size - first):
            raise InputFileError(p, f"its header counts {evlrs:,} extended variable-length "
                                 f"records from byte {first:,}, more than the file's "
                                 f"{size:,} bytes hold: the header is damaged. Export the "
                                 "file again.")


def _open_las(p: Path, selection, size: int):
    import laspy

    _check_las_header(p, size)
    try:
        return laspy.open(str(p), decompression_selection=selection)
    except _PASS:
        raise
    except BaseException as exc:  # noqa: BLE001 - laspy's and the LAZ backends' errors, said once
        if not isinstance(exc, Exception) and not _is_panic(exc):
            raise
        raise InputFileError(p, f"is not a readable LAS/LAZ file ({_first_line(exc)}). Check "
                             "that it is a complete LAS or LAZ export.") from None


def _check_laz_tables(p: Path, header, size: int) -> None:
    """The LASzip description and chunk table, checked against the file's bytes before lazrs
    reads them: lazrs allocates what they say and aborts the whole process (a Rust
    allocation failure, not an exception) when that cannot be had."""
    import struct

    start = int(header.offset_to_point_data)
    laszip = next((v for v in header.vlrs if getattr(v, "user_id", "") == "laszip encoded"
                   and getattr(v, "record_id", None) == 22204), None)
    data = getattr(laszip, "record_data", None) if laszip is not None else None
    if data is None or len(data) < 34:
        raise InputFileError(p, "is marked compressed (LAZ) but has no usable LASzip "
                             "description; the file is damaged. Export it again.")
    chunk_size, = struct.unpack_from("<I", data, 12)
    if chunk_size == 0:
        raise InputFileError(p, "its LASzip description gives chunks of 0 points; the file "
                             "is damaged. Export it again.")
    with _open(p) as fh:
        fh.seek(start)
        raw = fh.read(8)
        if len(raw) < 8:
            raise InputFileError(p, "ends before its compressed points begin: it is "
                                 "truncated. Export it again.")
        table, = struct.unpack("<q", raw)
        if table == -1 and size >= 8:  # written by a stream: the offset is the file's last 8
            fh.seek(size - 8)
            table, = struct.unpack("<q", fh.read(8))
        if not start + 8 <= table <= size - 8:
            raise InputFileError(p, f"its chunk table is said to start at byte {table:,}, "
                                 f"outside the file ({size:,} bytes): it is truncated or "
                                 "damaged. Export it again.")
        fh.seek(table)
        _version, chunks = struct.unpack("<II", fh.read(8))
    # every chunk holds at least one compressed byte between the points' start and the table
    if chunks > table - start - 8:
        raise InputFileError(p, f"its chunk table lists {chunks:,} chunks, more than the "
                             f"{table - start - 8:,} bytes of compressed points can hold: the "
                             "file is damaged. Export it again.")


def _las_chunks(p: Path, reader, count: int, compressed: bool):
    """laspy's chunks of :data:`CHUNK_POINTS`, each checked to be whole: a short one (the
    file ends early) or a decompression error is one sentence."""
    chunks = reader.chunk_iterator(CHUNK_POINTS)
    seen = 0
    while seen < count:
        try:
            chunk = next(chunks)
        except StopIteration:
            chunk = None
        except _PASS:
            raise
        except BaseException as exc:  # noqa: BLE001 - lazrs/laspy errors on damaged data
            if not isinstance(exc, Exception) and not _is_panic(exc):
                raise
            what = "compressed points cannot be decompressed" if compressed else \
                "points cannot be read"
            raise InputFileError(p, f"the {what} after point {seen:,} of the {count:,} its "
                                 f"header promises ({_first_line(exc)}): the file is truncated "
                                 "or damaged. Export it again.") from None
        want = min(CHUNK_POINTS, count - seen)
        if chunk is None or len(chunk) < want:
            got = seen + (0 if chunk is None else len(chunk))
            raise InputFileError(p, f"the file ends after point {got:,} of the {count:,} its "
                                 "header promises: it is truncated or damaged. Export it "
                                 "again.")
        seen += len(chunk)
        yield seen, chunk


def read_las(path, require_normals: bool = True, progress=None, attributes: bool = True,
             classes=None) -> PointCloud:
    """Points of a ``.las`` or ``.laz`` file (any version, point formats 0-10), with colour
    and intensity when ``attributes``; ``classes``: classification codes to keep (None: all).
    ``cloud.info`` says the format, point format, points in the file and classes kept."""
    from laspy import DecompressionSelection as Sel

    p, size = _check_path(path)
    keep = _keep_table(p, classes)
    selection = Sel.XY_RETURNS_CHANNEL | Sel.Z | Sel.ALL_EXTRA_BYTES
    if keep is not None:
        selection |= Sel.CLASSIFICATION
    if attributes:
        selection |= Sel.INTENSITY | Sel.RGB
    with _quiet("laspy"), _open_las(p, selection, size) as reader:
        header = reader.header
        try:
            count = int(header.point_count)
            fmt = header.point_format
            compressed = bool(header.are_points_compressed)
            start, record = int(header.offset_to_point_data), int(fmt.size)
            scales = np.asarray(header.scales, dtype=np.float64)
            offsets = np.asarray(header.offsets, dtype=np.float64)
            version = f"{header.version.major}.{header.version.minor}"
            names = set(fmt.dimension_names)
            normal_dims = _normal_dims(fmt)
        except _PASS:
            raise
        except Exception as exc:  # noqa: BLE001 - a header laspy accepted but cannot describe
            raise InputFileError(p, f"has a LAS header that cannot be read ({_first_line(exc)})"
                                 ". Export the file again.") from None
        kind = f"{'LAZ' if compressed else 'LAS'} {version}"
        if count <= 0:
            raise InputFileError(p, f"holds no points (its {kind} header counts 0).")
        if not (np.isfinite(scales).all() and (scales != 0).all() and
                np.isfinite(offsets).all()):
            raise InputFileError(p, f"the header's scale factors {scales.tolist()} or offsets "
                                 f"{offsets.tolist()} are not usable numbers; the header is "
                                 "damaged. Export the file again.")
        if compressed:
            _check_laz_tables(p, header, size)
        if not compressed and start + count * record > size:
            present = max(size - start, 0) // record
            raise InputFileError(p, f"the header promises {count:,} points of {record} bytes "
                                 f"from byte {start:,}, but the file ({size:,} bytes) holds "
                                 f"only {present:,}: it is truncated or its header is wrong. "
                                 "Export it again.")
        if normal_dims is None and require_normals:
            raise MissingNormalsError(p, f"the {kind} points have no normals (no NormalX, "
                                      "NormalY, NormalZ extra bytes). This method needs "
                                      f"oriented normals: {ESTIMATE_HINT}.")
        want_colour = attributes and fmt.id in RGB_FORMATS and {"red", "green", "blue"} <= names
        want_intensity = attributes and "intensity" in names
        capacity = count if not compressed else \
            min(count, max(CHUNK_POINTS, max(size - start, 0) * LAZ_POINTS_PER_BYTE))
        points = np.empty((capacity, 3), dtype=np.float64)
        normals = np.empty((capacity, 3), dtype=np.float64) if normal_dims else None
        colours = np.empty((capacity, 3), dtype=np.float32) if want_colour else None
        intensity = np.empty(capacity, dtype=np.float32) if want_intensity else None
        class_counts = np.zeros(256, dtype=np.int64) if keep is not None else None
        filled = 0
        for seen, chunk in _las_chunks(p, reader, count, compressed):
            rec = chunk.array
            rows = None
            if keep is not None:
                codes = np.asarray(chunk.classification, dtype=np.uint8)
                class_counts += np.bincount(codes, minlength=256)
                rows = keep[codes]
                if rows.all():
                    rows = None
            k = len(rec) if rows is None else int(np.count_nonzero(rows))

            def take(values, rows=rows):
                return values if rows is None else values[rows]

            if filled + k > capacity:  # a compressed file holding more than first allocated
                capacity = min(count, max(2 * capacity, filled + k))
                _grow([points, normals, colours, intensity], capacity)
            end = filled + k
            for i, axis in enumerate("XYZ"):
                column = points[filled:end, i]
                column[...] = take(rec[axis])
                column *= scales[i]
                column += offsets[i]
            if normals is not None:
                if len(normal_dims) == 1:
                    normals[filled:end] = take(np.asarray(chunk[normal_dims[0]]))
                else:
                    for i, name in enumerate(normal_dims):
                        normals[filled:end, i] = take(np.asarray(chunk[name]))
            if colours is not None:
                for i, name in enumerate(("red", "green", "blue")):
                    colours[filled:end, i] = take(rec[name])
            if intensity is not None:
                intensity[filled:end] = take(rec["intensity"])
            filled = end
            if progress is not None:
                progress.update("reading", seen / count)
    if filled == 0:
        chosen = ", ".join(str(c) for c in np.nonzero(keep)[0])
        raise InputFileError(p, f"none of its {count:,} points is of class {chosen}; the file "
                             f"holds classes {_describe_classes(class_counts)}. Choose among "
                             "those.")
    points = _shrink(points, filled)
    normals = None if normals is None else _shrink(normals, filled)
    info = {"format": kind, "point_format": int(fmt.id), "points_in_file": count,
            "classes_kept": None if keep is None else [int(c) for c in np.nonzero(keep)[0]],
            "points_kept": filled}
    if class_counts is not None:
        info["classes_in_file"] = {int(c): int(class_counts[c])
                                   for c in np.nonzero(class_counts)[0]}
    if normal_dims is not None:
        info["normals_from"] = list(normal_dims)
    out = {}
    if colours is not None:
        from ..cloud import attributes as attrs

        colours = _shrink(colours, filled)
        scale = attrs.colour_scale(np.uint16, colours)
        info["colour_bits"] = 8 if scale == 255 else 16
        out["color"] = _decode_colours(colours, scale, p, integer=True)  # LAS: 16-bit fields
    if intensity is not None:
        out["intensity"] = _shrink(intensity, filled)
    return _finish(p, points, normals, require_normals, out, info)


# --------------------------------------------------------------------------------------------
# E57

CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
COLOURS = ("colorRed", "colorGreen", "colorBlue")


class _E57Scan:
    """What one data3D entry holds, read from its XML before any point is."""

    def __init__(self, index: int, node, points, count: int, fields: dict, coords: tuple,
                 invalid: str | None, rotation: np.ndarray, translation: np.ndarray,
                 colour_limits, has_intensity: bool, has_normals: bool):
        self.index, self.node, self.points, self.count = index, node, points, count
        self.fields, self.coords, self.invalid = fields, coords, invalid
        self.rotation, self.translation = rotation, translation
        self.colour_limits = colour_limits  # ((lo, hi) per channel) or None
        self.has_intensity, self.has_normals = has_intensity, has_normals


def _e57_error(p: Path, exc: BaseException, what: str = "") -> InputFileError:
    line = _first_line(exc)
    if "ErrorBadChecksum" in line:
        said = "is damaged: a page fails its checksum (the file was truncated, cut short in " \
               "transfer or changed)"
    elif "ErrorBadFileSignature" in line:
        said = "is not an E57 file (it does not start with the E57 signature)"
    elif "ErrorBadFileLength" in line:
        said = "is truncated or damaged (its length is not the one its header gives)"
    elif "XML" in line or "Xml" in line:
        said = f"has a broken XML section ({line})"
    else:
        said = f"cannot be read as E57{what} ({line})"
    return InputFileError(p, f"{said}. Export it again.")


def _e57_number(lib, node, default: float | None = None) -> float:
    kind = node.type()
    if kind == lib.NodeType.E57_FLOAT:
        return float(lib.FloatNode(node).value())
    if kind == lib.NodeType.E57_INTEGER:
        return float(lib.IntegerNode(node).value())
    if kind == lib.NodeType.E57_SCALED_INTEGER:
        return float(lib.ScaledIntegerNode(node).scaledValue())
    if default is not None:
        return default
    raise ValueError(f"{node.pathName()} is not a number")


def _child_number(lib, struct, name: str, default: float) -> float:
    return _e57_number(lib, struct.get(name), default) if struct.isDefined(name) else default


def _field_bits(lib, node) -> int:
    """The fewest bits one value of a prototype field takes in the file."""
    kind = node.type()
    if kind == lib.NodeType.E57_FLOAT:
        return 32 if lib.FloatNode(node).precision() == lib.FloatPrecision.E57_SINGLE else 64
    if kind in (lib.NodeType.E57_INTEGER, lib.NodeType.E57_SCALED_INTEGER):
        cast = lib.IntegerNode if kind == lib.NodeType.E57_INTEGER else lib.ScaledIntegerNode
        typed = cast(node)
        span = int(typed.maximum()) - int(typed.minimum())
        return max(span, 0).bit_length()
    return 0


def _rotation(p: Path, index: int, w: float, x: float, y: float, z: float) -> np.ndarray:
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.sqrt(q @ q))
    if not math.isfinite(norm) or norm == 0:
        raise InputFileError(p, f"scan {index + 1}'s pose has the rotation quaternion "
                             f"{q.tolist()}, which is not a rotation. Fix the scan's pose.")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _e57_scan(p: Path, lib, data3d, index: int, size: int, attributes: bool) -> _E57Scan:
    node = lib.StructureNode(data3d.get(index))
    points = lib.CompressedVectorNode(node.get("points"))
    count = int(points.childCount())
    proto = lib.StructureNode(points.prototype())
    fields = {}
    for i in range(proto.childCount()):
        child = proto.get(i)
        fields[child.elementName()] = child
    if all(f in fields for f in CARTESIAN):
        coords, invalid = CARTESIAN, "cartesianInvalidState"
    elif all(f in fields for f in SPHERICAL):
        coords, invalid = SPHERICAL, "sphericalInvalidState"
    else:
        raise InputFileError(p, f"scan {index + 1} has neither cartesian (cartesianX, Y, Z) "
                             f"nor spherical coordinates (its fields: "
                             f"{', '.join(list(fields)[:12])}). Export the positions.")
    bits = sum(_field_bits(lib, child) for child in fields.values())
    if count < 0:  # libE57 passes a negative recordCount through
        raise InputFileError(p, f"scan {index + 1} says it holds {count:,} points: its XML is "
                             "wrong. Export it again.")
    if count and (bits == 0 or count * bits > 8 * size):
        raise InputFileError(p, f"scan {index + 1} says it holds {count:,} points of at least "
                             f"{bits} bits each, more than the file's {size:,} bytes can: the "
                             "file is truncated or its XML is wrong. Export it again.")
    rotation, translation = np.eye(3), np.zeros(3)
    if node.isDefined("pose"):
        pose = lib.StructureNode(node.get("pose"))
        if pose.isDefined("rotation"):
            rot = lib.StructureNode(pose.get("rotation"))
            rotation = _rotation(p, index, *(_child_number(lib, rot, k, d) for k, d in
                                             (("w", 1.0), ("x", 0.0), ("y", 0.0), ("z", 0.0))))
        if pose.isDefined("translation"):
            tr = lib.StructureNode(pose.get("translation"))
            translation = np.array([_child_number(lib, tr, k, 0.0) for k in "xyz"])
            if not np.isfinite(translation).all():
                raise InputFileError(p, f"scan {index + 1}'s pose has the translation "
                                     f"{translation.tolist()}. Fix the scan's pose.")
    limits = None
    if attributes and all(c in fields for c in COLOURS):
        limits = []
        box = lib.StructureNode(node.get("colorLimits")) if node.isDefined("colorLimits") \
            else None
        for name in COLOURS:
            channel = name[len("color"):]
            lo_hi = None
            if box is not None and box.isDefined(f"color{channel}Minimum") and \
                    box.isDefined(f"color{channel}Maximum"):
                lo_hi = (_e57_number(lib, box.get(f"color{channel}Minimum")),
                         _e57_number(lib, box.get(f"color{channel}Maximum")))
            elif fields[name].type() == lib.NodeType.E57_INTEGER:
                typed = lib.IntegerNode(fields[name])
                lo_hi = (float(typed.minimum()), float(typed.maximum()))
            lo_hi = lo_hi or (0.0, 255.0)
            if not (math.isfinite(lo_hi[0]) and math.isfinite(lo_hi[1]) and
                    lo_hi[1] > lo_hi[0]):
                raise InputFileError(p, f"scan {index + 1}'s colour limits for {channel.lower()}"
                                     f" are {lo_hi[0]:g} to {lo_hi[1]:g}, an empty range. Fix "
                                     "them, or read the file without colours (--no-colour).")
            limits.append(lo_hi)
    return _E57Scan(index, node, points, count, fields, coords,
                    invalid if invalid in fields else None, rotation, translation,
                    None if limits is None else tuple(limits),
                    attributes and "intensity" in fields,
                    all(n in fields for n in E57_NORMALS))


@contextmanager
def _e57_file(p: Path, lib):
    with _open(p) as fh:
        signature = fh.read(8)
    if signature != b"ASTM-E57":
        raise InputFileError(p, "is not an E57 file (it does not start with the E57 signature "
                             "'ASTM-E57'). Check the file, or export it as E57 again.")
    try:
        imf = lib.ImageFile(str(p), "r")
    except _PASS:
        raise
    except Exception as exc:  # noqa: BLE001 - libE57's errors, said once
        raise _e57_error(p, exc) from None
    try:
        yield imf
    finally:
        try:
            imf.close()
        except Exception:  # noqa: BLE001 - closing a file being refused: its error is told
            logging.getLogger(__name__).debug("closing %s failed", p, exc_info=True)


def _e57_read_scan(p: Path, lib, imf, scan: _E57Scan, out: dict, filled: int, done: int,
                   total: int, progress) -> tuple[int, int]:
    """Read one scan's points a block at a time into ``out``'s arrays from row ``filled``;
    returns (rows filled, points seen so far)."""
    cap = max(1, min(CHUNK_POINTS, scan.count))
    wanted = [(name, np.float64) for name in scan.coords]
    if scan.invalid:
        wanted.append((scan.invalid, np.float64))  # any integer range converts
    if out["normals"] is not None:
        wanted += [(name, np.float64) for name in E57_NORMALS]
    if out["color"] is not None:
        wanted += [(name, np.float32) for name in COLOURS]
    if out["intensity"] is not None:
        wanted.append(("intensity", np.float32))
    buffers = {name: np.empty(cap, dtype=dtype) for name, dtype in wanted}
    vector = lib.VectorSourceDestBuffer()
    for name, array in buffers.items():
        vector.append(lib.SourceDestBuffer(imf, name, array, cap, True, True))
    try:
        reader = scan.points.reader(vector)
    except _PASS:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged binary section
        raise _e57_error(p, exc, f" (scan {scan.index + 1})") from None
    local = np.empty((cap, 3), dtype=np.float64)
    seen = 0
    try:
        while seen < scan.count:
            try:
                got = int(reader.read())
            except _PASS:
                raise
            except Exception as exc:  # noqa: BLE001 - a damaged binary section
                raise _e57_error(p, exc, f" (scan {scan.index + 1}, after point {seen:,})") \
                    from None
            if got <= 0 or got > cap:
                raise InputFileError(p, f"scan {scan.index + 1} ends after {seen:,} of the "
                                     f"{scan.count:,} points it declares: the file is damaged."
                                     " Export it again.")
            if seen + got > scan.count:  # libE57 read past the count the header declares
                raise InputFileError(p, f"scan {scan.index + 1} holds more points than the "
                                     f"{scan.count:,} it declares: the file is damaged. "
                                     "Export it again.")
            seen += got
            a, b, c = (buffers[name][:got] for name in scan.coords)
            xyz = local[:got]
            if scan.coords is CARTESIAN:
                xyz[:, 0], xyz[:, 1], xyz[:, 2] = a, b, c
            else:  # range, azimuth, elevation (radians)
                flat = a * np.cos(c)
                xyz[:, 0] = flat * np.cos(b)
                xyz[:, 1] = flat * np.sin(b)
                xyz[:, 2] = a * np.sin(c)
            rows = None
            if scan.invalid:
                rows = buffers[scan.invalid][:got] == 0
                if rows.all():
                    rows = None
            k = got if rows is None else int(np.count_nonzero(rows))

            def take(values, rows=rows):
                return values if rows is None else values[rows]

            end = filled + k
            target = out["points"][filled:end]
            np.matmul(take(xyz), scan.rotation.T, out=target)
            target += scan.translation
            if out["normals"] is not None:
                nrm = np.column_stack([take(buffers[n][:got]) for n in E57_NORMALS])
                np.matmul(nrm, scan.rotation.T, out=out["normals"][filled:end])
            if out["color"] is not None:
                for i, (name, (lo, hi)) in enumerate(zip(COLOURS, scan.colour_limits,
                                                                  strict=True)):
                    column = out["color"][filled:end, i]
                    column[...] = take(buffers[name][:got])
                    column -= np.float32(lo)
                    if out["colour_scale"] is None:  # limits differ: each to 0-1 here
                        column /= np.float32(hi - lo)
            if out["intensity"] is not None:
                out["intensity"][filled:end] = take(buffers["intensity"][:got])
            filled = end
            if progress is not None:
                progress.update("reading", (done + seen) / max(total, 1))
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001 - a reader of a file being refused
            logging.getLogger(__name__).debug("closing a reader of %s failed", p,
                                              exc_info=True)
    return filled, done + seen


def read_e57(path, require_normals: bool = True, progress=None,
             attributes: bool = True) -> PointCloud:
    """Points of every scan of an ``.e57`` file, each moved by its pose into one frame, with
    colour and intensity when ``attributes`` (when every scan has them), and normals when
    every scan has ``nor:normalX/Y/Z``. ``cloud.info`` says the scans and their points."""
    from pye57 import libe57 as lib

    p, size = _check_path(path)
    with _e57_file(p, lib) as imf:
        try:
            root = imf.root()
            if not root.isDefined("data3D"):
                raise InputFileError(p, "holds no scans (no data3D section): there are no "
                                     "points to read. Export the point cloud itself.")
            data3d = lib.VectorNode(root.get("data3D"))
            scans = [_e57_scan(p, lib, data3d, i, size, attributes)
                     for i in range(data3d.childCount())]
        except _PASS:
            raise
        except Exception as exc:  # noqa: BLE001 - a structure libE57 parsed but we cannot use
            raise _e57_error(p, exc, " (its scan descriptions)") from None
        total = sum(s.count for s in scans)
        if not scans or total == 0:
            raise InputFileError(p, f"holds no points (it has {len(scans)} scan(s), all "
                                 "empty). Export the point cloud itself.")
        with_normals = all(s.has_normals for s in scans)
        if not with_normals and require_normals:
            raise MissingNormalsError(p, "the E57 points have no normals (no nor:normalX, "
                                      "normalY, normalZ fields). This method needs oriented "
                                      f"normals: {ESTIMATE_HINT}.")
        warnings = []
        with_colour = attributes and all(s.colour_limits is not None for s in scans)
        with_intensity = attributes and all(s.has_intensity for s in scans)
        for what, has, every in (("colour", [s.colour_limits is not None for s in scans],
                                  with_colour),
                                 ("intensity", [s.has_intensity for s in scans],
                                  with_intensity)):
            if attributes and any(has) and not every:
                warnings.append(f"{p.name}: only {sum(has)} of the {len(scans)} scans have "
                                f"{what}; the merged cloud is read without {what}.")
        limits = {s.colour_limits for s in scans if s.colour_limits is not None}
        same = with_colour and len({lim for s in limits for lim in s}) == 1
        out = {"points": np.empty((total, 3), dtype=np.float64),
               "normals": np.empty((total, 3), dtype=np.float64) if with_normals else None,
               "color": np.empty((total, 3), dtype=np.float32) if with_colour else None,
               "intensity": np.empty(total, dtype=np.float32) if with_intensity else None,
               # one range shared by every channel of every scan: checked and decoded against
               # it (the message says "0 to 255"); else each channel is mapped to 0-1 as read
               "colour_scale": (lambda lo_hi: lo_hi[1] - lo_hi[0])(next(iter(limits))[0])
               if same else None}
        filled = done = 0
        per_scan = []
        for scan in scans:
            if scan.count == 0:
                per_scan.append(0)
                continue
            before = filled
            filled, done = _e57_read_scan(p, lib, imf, scan, out, filled, done, total,
                                          progress)
            per_scan.append(filled - before)
    if filled == 0:
        raise InputFileError(p, f"holds no valid points (all {total:,} are flagged invalid). "
                             "Export the point cloud itself.")
    points = _shrink(out["points"], filled)
    normals = None if out["normals"] is None else _shrink(out["normals"], filled)
    info = {"format": "E57", "scans": len(scans), "points_per_scan": per_scan,
            "points_in_file": total, "invalid_skipped": total - filled,
            "coordinates": sorted({"spherical" if s.coords is SPHERICAL else "cartesian"
                                   for s in scans}),
            "note": (f"{len(scans)} scans merged into one frame, each moved by its pose"
                     if len(scans) > 1 else "1 scan, moved by its pose")
            + (f"; {total - filled:,} points flagged invalid were skipped"
               if total > filled else "")}
    attrs_out = {}
    if out["color"] is not None:
        scale = out["colour_scale"] if out["colour_scale"] is not None else 1.0
        attrs_out["color"] = _decode_colours(_shrink(out["color"], filled), scale, p)
    if out["intensity"] is not None:
        attrs_out["intensity"] = _shrink(out["intensity"], filled)
    cloud = _finish(p, points, normals, require_normals, attrs_out, info)
    cloud.warnings.extend(warnings)
    return cloud
