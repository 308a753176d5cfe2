"""Reading and writing point clouds (.pts, .xyz, .ply) and meshes (.ply, .obj). No bpy.

Text point files hold one point per line, ``x y z nx ny nz`` (or ``x y z`` without normals),
numbers separated by any whitespace; blank lines and ``#`` comments are skipped and CRLF line ends
are accepted. Every problem is reported as an :class:`~.errors.InputFileError` naming the file and
line, what was wrong and how to fix it.
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputFileError, MissingNormalsError
from .mesh import Mesh

POINT_SUFFIXES = (".pts", ".xyz", ".txt", ".ply")
MESH_SUFFIXES = (".ply", ".obj")
#: shown in messages about files without normals
ESTIMATE_HINT = ("estimate them with --estimate-normals (CLI) or 'Estimate Normals' in the "
                 "SDF Recon panel")


@dataclass
class PointCloud:
    """Points (N, 3) float64 with unit normals (N, 3) float64, or ``normals=None``."""

    points: np.ndarray
    normals: np.ndarray | None
    path: str | None = None

    def __len__(self) -> int:
        return len(self.points)

    @property
    def has_normals(self) -> bool:
        return self.normals is not None


# --------------------------------------------------------------------------------------------
# validation shared by every reader


def _line_numbers(lines: list[str]) -> np.ndarray:
    """1-based line numbers of the data lines (not blank, not only a comment)."""
    out = []
    for number, line in enumerate(lines, start=1):
        body = line.split("#", 1)[0]
        if body.strip():
            out.append(number)
    return np.asarray(out, dtype=np.int64)


def _describe_lines(numbers: np.ndarray, limit: int = 5) -> str:
    shown = ", ".join(str(int(n)) for n in numbers[:limit])
    if len(numbers) > limit:
        shown += f" and {len(numbers) - limit} more"
    return shown


def validate_cloud(points: np.ndarray, normals: np.ndarray | None, path=None,
                   line_of=None, require_normals: bool = True, min_points: int = 4,
                   unit: str = "line") -> PointCloud:
    """Check a cloud for the problems that would make a reconstruction fail or lie.

    ``line_of(rows)`` maps row indices to the file's line numbers for messages (identity+1 when
    not given). ``unit`` names what those numbers count: "line" (a text line of the file) or,
    for a binary file, "vertex". Normals come back normalised.
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if line_of is None:
        def line_of(rows):
            return np.asarray(rows) + 1
    what_line = {"line": "lines", "vertex": "vertices"}.get(unit, "points") \
        if path is not None else "points"
    at_line = path is not None and unit == "line"

    if len(points) == 0:
        raise InputFileError(path, "no points found (the file is empty or holds only comments). "
                             "Expected one point per line: x y z nx ny nz.")
    bad = ~np.isfinite(points).all(axis=1)
    if normals is not None:
        normals = np.ascontiguousarray(normals, dtype=np.float64).reshape(-1, 3)
        bad |= ~np.isfinite(normals).all(axis=1)
    if bad.any():
        rows = np.nonzero(bad)[0]
        lines = line_of(rows)
        raise InputFileError(path, f"{len(rows)} point(s) contain NaN or infinite values "
                             f"({what_line} {_describe_lines(lines)}). Remove or fix those "
                             f"{what_line}.", line=int(lines[0]) if at_line else None)
    if normals is None:
        if require_normals:
            raise MissingNormalsError(path, "the points have no normals (3 numbers per line: x y z)"
                                      f". This method needs oriented normals: {ESTIMATE_HINT}.")
    else:
        length = np.linalg.norm(normals, axis=1)
        zero = length < 1e-12
        if zero.any():
            rows = np.nonzero(zero)[0]
            lines = line_of(rows)
            raise InputFileError(path, f"{len(rows)} normal(s) have zero length ({what_line} "
                                 f"{_describe_lines(lines)}). Give those points a direction, "
                                 "remove them, or estimate normals instead.",
                                 line=int(lines[0]) if at_line else None)
        normals = normals / length[:, None]
    if len(points) < min_points:
        raise InputFileError(path, f"only {len(points)} point(s); at least {min_points} are "
                             "needed to reconstruct a surface.")
    return PointCloud(points, normals, None if path is None else str(path))


# --------------------------------------------------------------------------------------------
# text formats


def _check_path(path) -> Path:
    p = Path(path)
    if not p.exists():
        hint = "" if p.is_absolute() else f" (a relative path is resolved from {os.getcwd()})"
        raise InputFileError(p, f"file not found: {p}. Check the path{hint}.")
    if p.is_dir():
        raise InputFileError(p, "is a directory, not a file. Choose a point cloud file inside it.")
    return p


def _read_text(p: Path) -> str:
    data = p.read_bytes()
    if b"\0" in data[:4096]:
        raise InputFileError(p, "looks like a binary file, not text. Expected lines of numbers "
                             "x y z nx ny nz.")
    return data.decode("utf-8-sig", errors="replace")  # -sig: a Windows BOM is not a number


_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$",
                     re.IGNORECASE)


def _diagnose_text(p: Path, lines: list[str]) -> None:
    """Find the first line that breaks the format and raise an error naming it."""
    columns = None
    first_line = None
    for number, line in enumerate(lines, start=1):
        tokens = line.split("#", 1)[0].split()
        if not tokens:
            continue
        for col, token in enumerate(tokens, start=1):
            if not _NUMBER.match(token):
                raise InputFileError(p, f"'{token}' (column {col}) is not a number. Each line "
                                     "must hold only numbers: x y z nx ny nz.", line=number)
        if columns is None:
            columns, first_line = len(tokens), number
            continue
        if len(tokens) != columns:
            if columns == 1 and len(tokens) in (4, 7):
                raise InputFileError(p, "looks like a Leica/scanner .pts file (a point count on "
                                     f"line {first_line}, then x y z intensity [r g b]); it has no "
                                     f"normals. Export x y z nx ny nz instead, or {ESTIMATE_HINT}.",
                                     line=first_line)
            raise InputFileError(p, f"has {len(tokens)} numbers but line {first_line} has "
                                 f"{columns}. Every line must have the same columns: "
                                 "x y z nx ny nz.", line=number)


def _column_error(p: Path, columns: int, line: int):
    if columns == 1:
        return InputFileError(p, "holds one number per line; expected 6 per line: "
                              "x y z nx ny nz.", line=line)
    if columns == 3:
        return MissingNormalsError(p, "has 3 numbers per line (x y z): no normals. This method "
                                   f"needs oriented normals: {ESTIMATE_HINT}.", line=line)
    if columns in (4, 7):
        return InputFileError(p, f"has {columns} numbers per line; that looks like scanner data "
                              "(x y z intensity [r g b]) without normals. Expected 6: "
                              f"x y z nx ny nz, or {ESTIMATE_HINT}.", line=line)
    return InputFileError(p, f"has {columns} number(s) per line; expected 6 (x y z nx ny nz) or 3 "
                          "(x y z, no normals).", line=line)


def read_points_text(path, require_normals: bool = True) -> PointCloud:
    """Read a ``.pts`` / ``.xyz`` text file (6 columns, or 3 without normals)."""
    p = _check_path(path)
    text = _read_text(p)
    lines = text.splitlines()
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            data = np.loadtxt(lines, comments="#", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        _diagnose_text(p, lines)
        # loadtxt refused something the line-by-line check accepts (should not happen)
        raise InputFileError(p, f"cannot be read as lines of numbers ({exc}).") from None
    if data.size == 0:
        raise InputFileError(p, "no points found (the file is empty or holds only comments). "
                             "Expected one point per line: x y z nx ny nz.")
    columns = data.shape[1]
    numbers = None

    def line_of(rows):
        nonlocal numbers
        if numbers is None:
            numbers = _line_numbers(lines)
        return numbers[np.asarray(rows)]

    if columns == 3 and not require_normals:
        return validate_cloud(data, None, p, line_of, require_normals=False)
    if columns != 6:
        raise _column_error(p, columns, int(line_of([0])[0]))
    return validate_cloud(data[:, :3], data[:, 3:6], p, line_of, require_normals)


def write_points_text(path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write ``x y z nx ny nz`` lines (or ``x y z`` when normals is None); 9 significant digits."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    data = points if normals is None else np.hstack([points, np.asarray(normals).reshape(-1, 3)])
    fmt = " ".join(["%.9g"] * data.shape[1])
    tmp = Path(str(path) + ".part")
    with open(tmp, "w", newline="\n") as fh:
        fh.write("# " + ("x y z nx ny nz" if normals is not None else "x y z") +
                 " (written by blender_sdf_recon)\n")
        np.savetxt(fh, data, fmt=fmt)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list  # (name, dtype) or (name, ("list", count_dtype, item_dtype))


def _parse_ply_header(p: Path, fh):
    magic = fh.readline()
    if magic.strip() != b"ply":
        raise InputFileError(p, "is not a PLY file (it must start with the line 'ply').", line=1)
    fmt = None
    elements: list[_PlyElement] = []
    number = 1
    while True:
        raw = fh.readline()
        number += 1
        if not raw:
            raise InputFileError(p, "the PLY header has no 'end_header' line; the file is "
                                 "truncated or not a PLY file.")
        text_line = raw.decode("ascii", errors="replace").strip()
        words = text_line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputFileError(p, f"unknown PLY format '{fmt}'.", line=number)
        elif words[0] == "element" and len(words) == 3:
            try:
                elements.append(_PlyElement(words[1], int(words[2]), []))
            except ValueError:
                raise InputFileError(p, f"bad PLY element line '{text_line}'.",
                                     line=number) from None
        elif words[0] == "property" and elements:
            try:
                if words[1] == "list":
                    elements[-1].properties.append(
                        (words[4], ("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])))
                else:
                    elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            except (KeyError, IndexError):
                raise InputFileError(p, f"cannot read PLY property '{text_line}'.",
                                     line=number) from None
        else:
            raise InputFileError(p, f"unexpected PLY header line '{text_line}'.", line=number)
    if fmt is None:
        raise InputFileError(p, "the PLY header has no 'format' line.")
    return fmt, elements


class _PlyData(dict):
    """{element name: {property: array}} plus where the data sits in the file."""

    format: str = "ascii"
    header_lines: int = 0
    first_element: str = ""


def _read_ply(p: Path):
    """Return {element name: {property: array}}; face lists as an (F, k) array or list."""
    with open(p, "rb") as fh:
        fmt, elements = _parse_ply_header(p, fh)
        body_start = fh.tell()
        fh.seek(0)
        header_lines = fh.read(body_start).count(b"\n")
        body = fh.read()
    out = _PlyData()
    out.format, out.header_lines = fmt, header_lines
    out.first_element = elements[0].name if elements else ""
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for el in elements:
            cols = {}
            if all(not isinstance(t, tuple) for _, t in el.properties):
                n = len(el.properties)
                need = el.count * n
                if pos + need > len(tokens):
                    raise InputFileError(p, f"the '{el.name}' data is truncated: expected "
                                         f"{el.count} rows of {n} values.")
                try:
                    arr = np.array(tokens[pos:pos + need], dtype=np.float64).reshape(el.count, n)
                except ValueError:
                    raise InputFileError(p, f"non-numeric value in the '{el.name}' data.") from None
                pos += need
                for i, (name, _) in enumerate(el.properties):
                    cols[name] = arr[:, i]
            else:
                rows = {name: [] for name, _ in el.properties}
                try:
                    for _ in range(el.count):
                        for name, t in el.properties:
                            if isinstance(t, tuple):
                                k = int(tokens[pos])
                                rows[name].append([int(v) for v in tokens[pos + 1:pos + 1 + k]])
                                pos += 1 + k
                            else:
                                rows[name].append(float(tokens[pos]))
                                pos += 1
                except (IndexError, ValueError):
                    raise InputFileError(p, f"the '{el.name}' data is truncated or not "
                                         "numeric.") from None
                cols = rows
            out[el.name] = cols
        return out

    endian = "<" if fmt == "binary_little_endian" else ">"
    pos = 0
    for el in elements:
        if all(not isinstance(t, tuple) for _, t in el.properties):
            dtype = np.dtype([(name, endian + t) for name, t in el.properties])
            need = dtype.itemsize * el.count
            if pos + need > len(body):
                raise InputFileError(p, f"the '{el.name}' data is truncated: expected {el.count} "
                                     f"records of {dtype.itemsize} bytes.")
            arr = np.frombuffer(body, dtype=dtype, count=el.count, offset=pos)
            pos += need
            out[el.name] = {name: arr[name].astype(np.float64) for name, _ in el.properties}
            continue
        # an element with a list property: try the all-triangles fast path first
        if len(el.properties) == 1:
            name, (_, cdt, idt) = el.properties[0]
            cdt, idt = np.dtype(endian + cdt), np.dtype(endian + idt)
            if el.count and pos + cdt.itemsize <= len(body):
                k = int(np.frombuffer(body, dtype=cdt, count=1, offset=pos)[0])
                rec = np.dtype([("n", cdt), ("v", idt, (k,))])
                need = rec.itemsize * el.count
                if k >= 3 and pos + need <= len(body):
                    arr = np.frombuffer(body, dtype=rec, count=el.count, offset=pos)
                    if (arr["n"] == k).all():
                        out[el.name] = {name: arr["v"].astype(np.int64)}
                        pos += need
                        continue
        cols = {name: [] for name, _ in el.properties}
        try:
            for _ in range(el.count):
                for name, t in el.properties:
                    if isinstance(t, tuple):
                        cdt, idt = np.dtype(endian + t[1]), np.dtype(endian + t[2])
                        k = int(np.frombuffer(body, dtype=cdt, count=1, offset=pos)[0])
                        pos += cdt.itemsize
                        cols[name].append(np.frombuffer(body, dtype=idt, count=k,
                                                        offset=pos).astype(np.int64))
                        pos += idt.itemsize * k
                    else:
                        dt = np.dtype(endian + t)
                        cols[name].append(float(np.frombuffer(body, dtype=dt, count=1,
                                                              offset=pos)[0]))
                        pos += dt.itemsize
        except ValueError:
            raise InputFileError(p, f"the '{el.name}' data is truncated.") from None
        out[el.name] = cols
    return out


def _ply_vertices(p: Path, data: dict):
    vert = data.get("vertex")
    if vert is None or not all(k in vert for k in "xyz"):
        raise InputFileError(p, "the PLY file has no 'vertex' element with x, y and z.")
    pts = np.column_stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"])
    normals = None
    for names in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(k in vert for k in names):
            normals = np.column_stack([np.asarray(vert[k], dtype=np.float64) for k in names])
            break
    return pts, normals


def _triangulate(polys) -> np.ndarray:
    """Faces as a list of index arrays or an (F, k) array -> (T, 3) triangles (fan)."""
    if isinstance(polys, np.ndarray):
        if polys.ndim == 2 and polys.shape[1] == 3:
            return polys
        if polys.ndim == 2:
            k = polys.shape[1]
            return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)])
    tris = []
    for poly in polys:
        poly = list(poly)
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def read_points_ply(path, require_normals: bool = True) -> PointCloud:
    """Vertices of a PLY file (ASCII or binary) as a point cloud; faces and extras ignored."""
    p = _check_path(path)
    data = _read_ply(p)
    pts, normals = _ply_vertices(p, data)
    if normals is None and require_normals:
        raise MissingNormalsError(p, "the PLY vertices have no normals (nx ny nz). This method "
                                  f"needs oriented normals: {ESTIMATE_HINT}.")
    if data.format == "ascii" and data.first_element == "vertex":
        # one vertex per text line right after the header: name the file's real line
        offset = data.header_lines + 1
        return validate_cloud(pts, normals, p, line_of=lambda rows: np.asarray(rows) + offset,
                              require_normals=require_normals)
    return validate_cloud(pts, normals, p, line_of=lambda rows: np.asarray(rows) + 1,
                          require_normals=require_normals, unit="vertex")


def read_points(path, require_normals: bool = True) -> PointCloud:
    """Read a point cloud from ``.pts``, ``.xyz``, ``.txt`` or ``.ply``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return read_points_ply(path, require_normals)
    if suffix in (".pts", ".xyz", ".txt"):
        return read_points_text(path, require_normals)
    raise InputFileError(path, f"unsupported file type '{suffix}'. Use .pts, .xyz or .ply.")


def write_points_ply(path, points: np.ndarray, normals: np.ndarray | None = None,
                     binary: bool = True) -> None:
    """Write a PLY point cloud (vertices only; with nx ny nz when normals are given)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    data = points if normals is None else np.hstack(
        [points, np.asarray(normals, dtype=np.float32).reshape(-1, 3)])
    props = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
    fmt = f"binary_{sys.byteorder}_endian" if binary else "ascii"
    header = ["ply", f"format {fmt} 1.0", "comment written by blender_sdf_recon",
              f"element vertex {len(points)}"] + [f"property float {p}" for p in props] + \
        ["end_header"]
    p = Path(path)
    tmp = p.with_name(p.name + ".part")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            fh.write(np.ascontiguousarray(data).tobytes())
        else:
            np.savetxt(fh, data, fmt="%.9g")
    os.replace(tmp, p)


def write_points(path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write a point cloud by extension: .ply (binary), else text (.pts/.xyz)."""
    if Path(path).suffix.lower() == ".ply":
        write_points_ply(path, points, normals)
    else:
        write_points_text(path, points, normals)


# --------------------------------------------------------------------------------------------
# meshes


def read_mesh(path) -> Mesh:
    """Read a triangle mesh from ``.ply`` or ``.obj`` (polygons are fan-triangulated)."""
    p = _check_path(path)
    suffix = p.suffix.lower()
    if suffix == ".ply":
        data = _read_ply(p)
        verts, _ = _ply_vertices(p, data)
        face = data.get("face", {})
        polys = face.get("vertex_indices", face.get("vertex_index"))
        if polys is None or len(polys) == 0:
            raise InputFileError(p, "the PLY file has no faces; a mesh is needed here (for a "
                                 "point cloud use the point import).")
        faces = _triangulate(polys)
    elif suffix == ".obj":
        verts, faces = _read_obj(p)
    else:
        raise InputFileError(p, f"unsupported mesh type '{suffix}'. Use .ply or .obj.")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise InputFileError(p, "a face refers to a vertex that does not exist.")
    return Mesh(verts, faces)


def _read_obj(p: Path):
    verts, polys = [], []
    for number, line in enumerate(_read_text(p).splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        try:
            if words[0] == "v":
                if len(words) < 4:
                    raise ValueError
                verts.append([float(w) for w in words[1:4]])
            elif words[0] == "f":
                idx = [int(w.split("/")[0]) for w in words[1:]]
                polys.append([i - 1 if i > 0 else len(verts) + i for i in idx])
        except ValueError:
            raise InputFileError(p, f"cannot read '{line.strip()}'.", line=number) from None
    if not polys:
        raise InputFileError(p, "the OBJ file has no faces.")
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), _triangulate(polys)


def write_mesh(path, mesh: Mesh, normals: np.ndarray | None = None) -> None:
    """Write ``.ply`` (binary, native byte order, declared in the header) or ``.obj``.

    The file appears complete or not at all (written to ``.part``, then renamed)."""
    p = Path(path)
    suffix = p.suffix.lower()
    tmp = p.with_name(p.name + ".part")
    if suffix == ".ply":
        with open(tmp, "wb") as fh:
            header = ["ply", f"format binary_{sys.byteorder}_endian 1.0",
                      "comment written by blender_sdf_recon",
                      f"element vertex {mesh.num_vertices}",
                      "property float x", "property float y", "property float z"]
            if normals is not None:
                header += ["property float nx", "property float ny", "property float nz"]
            header += [f"element face {mesh.num_faces}", "property list uchar int vertex_indices",
                       "end_header"]
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            v = mesh.vertices.astype(np.float32)
            if normals is not None:
                v = np.hstack([v, np.asarray(normals, dtype=np.float32)])
            fh.write(np.ascontiguousarray(v).tobytes())
            rec = np.empty(mesh.num_faces, dtype=[("n", "u1"), ("v", "i4", (3,))])
            rec["n"] = 3
            rec["v"] = mesh.faces
            fh.write(rec.tobytes())
    elif suffix == ".obj":
        with open(tmp, "w", newline="\n") as fh:
            fh.write("# written by blender_sdf_recon\n")
            np.savetxt(fh, mesh.vertices, fmt="v %.9g %.9g %.9g")
            if normals is not None:
                np.savetxt(fh, normals, fmt="vn %.6g %.6g %.6g")
                np.savetxt(fh, np.repeat(mesh.faces + 1, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
            else:
                np.savetxt(fh, mesh.faces + 1, fmt="f %d %d %d")
    else:
        raise InputFileError(p, f"unsupported output type '{suffix}'. Use .ply or .obj.")
    os.replace(tmp, p)
