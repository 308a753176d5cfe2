"""Reading triangle meshes from ``.stl`` (ASCII and binary) and ``.off``, and from any mesh file
the package reads (:func:`read_any_mesh`). No bpy.

The rules are pointio's: only regular files are read, never more bytes than the file holds, and
every count a header states is checked against the bytes really present before anything is
allocated. Every problem is an :class:`~.errors.InputFileError` naming the file (and the line,
for text), what was wrong and what to do; bad input never ends in a traceback.

STL stores each triangle with its own three corners; corners with bit-identical coordinates are
merged into one vertex, so a closed STL surface comes back as a closed indexed mesh. Facet
normals in the file are ignored: orientation comes from the corner order (counter-clockwise
seen from outside, as the format prescribes). OFF polygons are fan-triangulated; colours after
the vertex or face numbers are ignored.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputFileError
from ..meshing.mesh import Mesh
from .pointio import UTF16_ADVICE, _check_path, _looks_utf16, _open, finish_line, read_mesh

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
#: bytes of text decoded at a time (whole lines)
_CHUNK = 1 << 22
#: the fewest bytes an OFF vertex line ("0 0 0\n") and triangle line ("3 0 1 2\n") can take
_OFF_VERTEX_BYTES, _OFF_FACE_BYTES = 6, 8
#: most corners one OFF polygon may have
_OFF_MAX_CORNERS = 1 << 16
_BINARY_STL_HEADER = 84
_BINARY_STL_RECORD = 50


def read_any_mesh(path, progress=None) -> Mesh:
    """A triangle mesh from ``.ply``, ``.obj`` (pointio's readers), ``.stl`` or ``.off``."""
    p, _ = _check_path(path)
    suffix = p.suffix.lower()
    if suffix in (".ply", ".obj"):
        return read_mesh(p, progress=progress)
    if suffix == ".stl":
        return read_stl(p)
    if suffix == ".off":
        return read_off(p)
    raise InputFileError(p, f"unsupported mesh type '{suffix or '(none)'}'. Use "
                         f"{', '.join(MESH_SUFFIXES)}.")


def _finish(p: Path, verts: np.ndarray, faces: np.ndarray) -> Mesh:
    if len(faces) == 0:
        raise InputFileError(p, "the file holds no triangles; a mesh with faces is needed.")
    if not np.isfinite(verts).all():
        raise InputFileError(p, "a vertex has a NaN or infinite coordinate; fix or remove it.")
    return Mesh(verts, faces)


# --------------------------------------------------------------------------------------------
# STL


def read_stl(path) -> Mesh:
    """An STL file, binary or ASCII. Binary is recognised by its size (84 bytes of header and
    count, then 50 per triangle), whatever the header says: many binary files begin with
    ``solid`` too. Bytes after the last binary triangle are ignored."""
    p, size = _check_path(path)
    with _open(p) as fh:
        head = fh.read(min(size, 512))
        count = None
        if size >= _BINARY_STL_HEADER:
            fh.seek(80)
            count = int(np.frombuffer(fh.read(4), dtype="<u4")[0])
        needed = None if count is None else _BINARY_STL_HEADER + _BINARY_STL_RECORD * count
        looks_text = head.lstrip().lower().startswith(b"solid") and b"\0" not in head
        if needed is not None and (needed == size or (not looks_text and needed <= size)):
            return _read_stl_binary(p, fh, count)
        if looks_text:
            return _read_stl_ascii(p, fh, size)
    if needed is None:
        raise InputFileError(p, f"is only {size} bytes: too short for a binary STL (84 bytes "
                             "of header before the triangles), and it does not begin with "
                             "'solid' as an ASCII STL does.")
    raise InputFileError(p, f"is a binary STL whose header announces {count} triangles "
                         f"({needed} bytes) but the file has only {size} bytes: it is "
                         "truncated. Export it again.")


def _merge_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, 3) triangle corners -> unique vertices and (T, 3) faces (bit-identical merged)."""
    flat = np.ascontiguousarray(corners.reshape(-1, 3))
    if flat.dtype != np.float64:
        flat = flat.astype(np.float64)
    flat = flat + 0.0  # -0.0 and 0.0 are one position
    rows = flat.view(np.dtype((np.void, flat.dtype.itemsize * 3))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    return flat[first], inverse.reshape(-1, 3).astype(np.int64)


def _read_stl_binary(p: Path, fh, count: int) -> Mesh:
    if count == 0:
        raise InputFileError(p, "the binary STL holds 0 triangles; export the mesh again.")
    record = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    fh.seek(_BINARY_STL_HEADER)
    data = fh.read(_BINARY_STL_RECORD * count)
    tris = np.frombuffer(data, dtype=record, count=count)["corners"]
    if not np.isfinite(tris).all():
        bad = int(np.nonzero(~np.isfinite(tris).all(axis=(1, 2)))[0][0])
        raise InputFileError(p, f"triangle {bad + 1} has a NaN or infinite corner; fix or "
                             "remove it.")
    verts, faces = _merge_corners(tris)
    return _finish(p, verts, faces)


_STL_SKIP = {b"outer", b"endloop", b"endsolid", b"solid"}


def _read_stl_ascii(p: Path, fh, size: int) -> Mesh:
    blocks: list[np.ndarray] = []  # corners, packed into arrays as they come
    corners: list[tuple[float, float, float]] = []
    in_facet = False
    facet_line = 0
    facet_corners = 0
    facets = 0
    for number, words in _lines(p, fh, size):
        key = words[0].lower()
        if key == b"facet":
            if in_facet:
                raise InputFileError(p, "a new 'facet' begins before 'endfacet' closed the last "
                                     "one.", line=number)
            in_facet, facet_line, facet_corners = True, number, 0
        elif key == b"vertex":
            if not in_facet:
                raise InputFileError(p, "a 'vertex' outside 'facet' ... 'endfacet'.",
                                     line=number)
            if len(words) != 4:
                raise InputFileError(p, f"a vertex needs 3 numbers, this line has "
                                     f"{len(words) - 1}.", line=number)
            try:
                corners.append((float(words[1]), float(words[2]), float(words[3])))
            except ValueError:
                raise InputFileError(p, "cannot read the vertex's numbers "
                                     f"'{b' '.join(words[1:]).decode('latin-1')[:60]}'.",
                                     line=number) from None
            facet_corners += 1
            if len(corners) >= 1 << 16:
                blocks.append(np.asarray(corners, dtype=np.float64))
                corners = []
        elif key == b"endfacet":
            if not in_facet:
                raise InputFileError(p, "'endfacet' without a 'facet'.", line=number)
            if facet_corners != 3:
                raise InputFileError(p, f"the facet that begins on line {facet_line} has "
                                     f"{facet_corners} vertices; an STL facet has exactly 3.",
                                     line=number)
            in_facet = False
            facets += 1
        elif key not in _STL_SKIP:
            raise InputFileError(p, f"unexpected '{words[0].decode('latin-1')[:40]}' in an ASCII "
                                 "STL (expected facet, outer loop, vertex, endloop, endfacet).",
                                 line=number)
    if in_facet:
        raise InputFileError(p, f"the facet that begins on line {facet_line} is never closed "
                             "(the file is truncated).", line=facet_line)
    if facets == 0:
        raise InputFileError(p, "the ASCII STL holds no facets; export the mesh again.")
    blocks.append(np.asarray(corners, dtype=np.float64).reshape(-1, 3))
    tris = np.concatenate(blocks).reshape(-1, 3, 3)
    if not np.isfinite(tris).all():
        bad = int(np.nonzero(~np.isfinite(tris).all(axis=(1, 2)))[0][0])
        raise InputFileError(p, f"facet {bad + 1} has a NaN or infinite corner; fix or remove "
                             "it.")
    verts, faces = _merge_corners(tris)
    return _finish(p, verts, faces)


def _lines(p: Path, fh, size: int, start: int = 0, first_line: int = 1):
    """(line number, words as bytes) of every non-blank line, a few MB read at a time; text
    after ``#`` is a comment."""
    fh.seek(start)
    pos, line = start, first_line
    while pos < size:
        data = fh.read(min(_CHUNK, size - pos))
        if not data:
            break
        if b"\0" in data:  # before completing the last line: it may be gigabytes long
            if data.startswith((b"\xff\xfe", b"\xfe\xff")) or _looks_utf16(data):
                raise InputFileError(p, f"this file is UTF-16 text; {UTF16_ADVICE}.")
            raise InputFileError(p, "holds NUL bytes: it is binary, not text (or damaged).",
                                 line=line + data[:data.index(b"\0")].count(b"\n"))
        if pos + len(data) < size and not data.endswith(b"\n"):
            data += finish_line(p, fh, size - pos - len(data), line + data.count(b"\n"))
        pos += len(data)
        for text in data.split(b"\n"):
            words = text.split(b"#", 1)[0].split()
            if words:
                yield line, words
            line += 1
        line -= 1  # the split's last piece is the (empty) rest after the final newline


# --------------------------------------------------------------------------------------------
# OFF

_OFF_HEADER = re.compile(rb"^(ST)?(C)?(N)?(4)?(n)?OFF$")


def read_off(path) -> Mesh:
    """An OFF file: ``OFF`` (or ``COFF``/``NOFF``/``STOFF``...), then ``vertices faces edges``,
    one vertex per line (x y z, extra numbers ignored), one polygon per line (``k i1 .. ik``,
    indices from 0, extra numbers ignored). 4D and ``nOFF`` variants are refused."""
    p, size = _check_path(path)
    with _open(p) as fh:
        lines = _lines(p, fh, size)
        header = next(lines, None)
        if header is None:
            raise InputFileError(p, "is empty; an OFF file begins with the line 'OFF'.")
        number, words = header
        match = _OFF_HEADER.match(words[0])
        if match is None:
            raise InputFileError(p, f"does not begin with 'OFF' (found "
                                 f"'{words[0].decode('latin-1')[:40]}').", line=number)
        if match.group(4) or match.group(5):
            raise InputFileError(p, "is a 4D or nOFF file; only 3D OFF meshes can be read.",
                                 line=number)
        counts = words[1:]
        if not counts:
            entry = next(lines, None)
            if entry is None:
                raise InputFileError(p, "ends after 'OFF'; the vertex and face counts are "
                                     "missing.", line=number)
            number, counts = entry
        try:
            if len(counts) < 2:
                raise ValueError
            nv, nf = int(counts[0]), int(counts[1])
            if len(counts) > 2:
                int(counts[2])
            if nv < 0 or nf < 0:
                raise ValueError
        except ValueError:
            raise InputFileError(p, "expected the counts 'vertices faces edges' (whole "
                                 f"numbers), found '{b' '.join(counts).decode('latin-1')[:60]}'.",
                                 line=number) from None
        if nf == 0:
            raise InputFileError(p, "the OFF file says it has 0 faces; a mesh with faces is "
                                 "needed here.", line=number)
        least = nv * _OFF_VERTEX_BYTES + nf * _OFF_FACE_BYTES
        if least > size:
            raise InputFileError(p, f"the header announces {nv} vertices and {nf} faces, which "
                                 f"take at least {least} bytes, but the file has only {size}: "
                                 "it is truncated or the counts are wrong.", line=number)
        verts = np.empty((nv, 3), dtype=np.float64)
        for i in range(nv):
            entry = next(lines, None)
            if entry is None:
                raise InputFileError(p, f"ends after {i} of the {nv} vertices the header "
                                     "announces (it is truncated).")
            number, words = entry
            if len(words) < 3:
                raise InputFileError(p, f"vertex {i} needs 3 numbers x y z, the line has "
                                     f"{len(words)}.", line=number)
            try:
                verts[i] = (float(words[0]), float(words[1]), float(words[2]))
            except ValueError:
                raise InputFileError(p, f"cannot read vertex {i}: "
                                     f"'{b' '.join(words).decode('latin-1')[:60]}'.",
                                     line=number) from None
        tris: list[tuple[int, int, int]] = []
        for i in range(nf):
            entry = next(lines, None)
            if entry is None:
                raise InputFileError(p, f"ends after {i} of the {nf} faces the header announces "
                                     "(it is truncated).")
            number, words = entry
            try:
                k = int(words[0])
                if not 3 <= k <= min(_OFF_MAX_CORNERS, len(words) - 1):
                    raise InputFileError(p, f"face {i} says it has {words[0].decode()} corners; "
                                         f"a polygon needs 3 or more and the line lists "
                                         f"{len(words) - 1} numbers.", line=number)
                idx = [int(w) for w in words[1:k + 1]]
            except ValueError:
                raise InputFileError(p, f"cannot read face {i}: "
                                     f"'{b' '.join(words).decode('latin-1')[:60]}'.",
                                     line=number) from None
            bad = [j for j in idx if not 0 <= j < nv]
            if bad:
                raise InputFileError(p, f"face {i} refers to vertex {bad[0]}, but there are "
                                     f"only {nv} vertices (numbered from 0).", line=number)
            for j in range(1, k - 1):
                tris.append((idx[0], idx[j], idx[j + 1]))
        extra = next(lines, None)
        if extra is not None:
            raise InputFileError(p, f"has more lines than the {nv} vertices and {nf} faces its "
                                 "header announces; the counts are wrong.", line=extra[0])
    return _finish(p, verts, np.asarray(tris, dtype=np.int64).reshape(-1, 3))
