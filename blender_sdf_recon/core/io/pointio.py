"""Reading and writing point clouds (.pts, .xyz, .ply) and meshes (.ply, .obj). No bpy.

Text point files hold one point per line, ``x y z nx ny nz`` (or ``x y z`` without normals),
numbers separated by any whitespace; blank lines and ``#`` comments are skipped and CRLF line ends
are accepted. Every problem is reported as an :class:`~.errors.InputFileError` naming the file and
line, what was wrong and how to fix it.

Hostile files are bounded by what they hold: only regular files are read (a FIFO or a device
such as ``/dev/zero`` is refused, symlinks are followed first), never more bytes than the file's
size, and every count in a PLY header or a face list is checked against the bytes that are really
there before anything is allocated. Large files stream: text is parsed a chunk of whole lines
at a time (``CHUNK_BYTES``) into arrays allocated once, sized from a first pass that counts the
lines; PLY vertices go straight into the (N, 3) arrays returned, binary ones copied column by
column from a memory map of one block of records at a time; validation and the normalising of
normals go block by block in place. Reading peaks at about the arrays returned plus a few
chunks (bench/io_bench.py, "Peak memory of reading").

Writers keep full precision (positions as PLY ``double``, 17 significant digits in text), so
georeferenced coordinates (x ~ 5e5, y ~ 4e6 and beyond) survive a round trip, and a file appears
complete or not at all (written to a temporary of its own in the same folder, then renamed over
the output; see :mod:`.safeio`).
"""

from __future__ import annotations

import io
import mmap
import os
import re
import stat
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputFileError, MissingNormalsError
from ..meshing.mesh import Mesh
from .safeio import atomic_write, check_name_length, check_writable

POINT_SUFFIXES = (".pts", ".xyz", ".txt", ".ply", ".las", ".laz", ".e57")
MESH_SUFFIXES = (".ply", ".obj")
#: shown in messages about files without normals
ESTIMATE_HINT = ("estimate them with --estimate-normals (CLI) or 'Estimate Normals' in the "
                 "SDF Recon panel")
#: bytes of text parsed at a time (whole lines)
CHUNK_BYTES = 1 << 20
#: rows checked and normalised at a time by validate_cloud
VALIDATE_ROWS = 1 << 16


@dataclass
class PointCloud:
    """Points (N, 3) float64 with unit normals (N, 3) float64, or ``normals=None``."""

    points: np.ndarray
    normals: np.ndarray | None
    path: str | None = None
    #: what the reader noticed without refusing the file (a Leica count line that disagrees
    #: with the points present), for the user to read
    warnings: list = field(default_factory=list)
    #: per-point attributes read with the points: ``"color"`` (N, 3) linear RGB float32 in
    #: [0, 1] and ``"intensity"`` (N,) float32 as stored (see :mod:`..cloud.attributes`)
    attributes: dict = field(default_factory=dict)
    #: facts about the file for the report (E57: scans merged; LAS: classes kept...)
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def has_normals(self) -> bool:
        return self.normals is not None

    @property
    def colors(self) -> np.ndarray | None:
        """(N, 3) linear RGB in [0, 1], or None."""
        return self.attributes.get("color")

    @property
    def intensity(self) -> np.ndarray | None:
        return self.attributes.get("intensity")


# --------------------------------------------------------------------------------------------
# validation shared by every reader


def _describe_lines(numbers: np.ndarray, limit: int = 5) -> str:
    shown = ", ".join(str(int(n)) for n in numbers[:limit])
    if len(numbers) > limit:
        shown += f" and {len(numbers) - limit} more"
    return shown


def validate_cloud(points: np.ndarray, normals: np.ndarray | None, path=None,
                   line_of=None, require_normals: bool = True, min_points: int = 4,
                   unit: str = "line", own: bool = False) -> PointCloud:
    """Check a cloud for the problems that would make a reconstruction fail or lie.

    ``line_of(rows)`` maps row indices to the file's line numbers for messages (identity+1 when
    not given). ``unit`` names what those numbers count: "line" (a text line of the file) or,
    for a binary file, "vertex". Normals come back normalised (in place when ``own``: the
    caller's arrays are never changed otherwise).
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
    if normals is not None:
        given = normals
        normals = np.ascontiguousarray(normals, dtype=np.float64).reshape(-1, 3)
        if len(normals) != len(points):
            raise InputFileError(path, f"{len(points)} points but {len(normals)} normals; give "
                                 "one normal per point.")
        if not own and np.may_share_memory(given, normals):
            normals = normals.copy()
    # one pass, block by block: temporaries of the whole cloud (isfinite, abs) would cost more
    # than the normals themselves, and a second pass more time (bench/io_bench.py, "Peak
    # memory of reading"). Normals are normalised in place as the pass goes; a file with a
    # problem raises before they are returned, and the caller's arrays are copies unless `own`.
    bad_rows, zero_rows = [], []
    for start in range(0, len(points), VALIDATE_ROWS):
        stop = start + VALIDATE_ROWS
        bad = None
        if not np.isfinite(points[start:stop]).all():
            bad = ~np.isfinite(points[start:stop]).all(axis=1)
        if normals is not None:
            block = normals[start:stop]
            if not np.isfinite(block).all():
                bad_normals = ~np.isfinite(block).all(axis=1)
                bad = bad_normals if bad is None else bad | bad_normals
            size = np.abs(block)
            # the largest component (exactly what .max(axis=1) gives, several times faster)
            scale = np.maximum(np.maximum(size[:, 0], size[:, 1]), size[:, 2])
            zero = ~(scale > 0)
            if zero.any():
                zero_rows.append(np.nonzero(zero)[0] + start)
            elif bad is None and not bad_rows and not zero_rows:
                # divide by the largest component first, so that no square overflows
                # (or underflows)
                block /= scale[:, None]
                block /= np.sqrt(np.einsum("ij,ij->i", block, block))[:, None]
        if bad is not None:
            bad_rows.append(np.nonzero(bad)[0] + start)
    if bad_rows:
        rows = np.concatenate(bad_rows)
        lines = line_of(rows)
        raise InputFileError(path, f"{len(rows)} point(s) contain NaN or infinite values "
                             f"({what_line} {_describe_lines(lines)}). Remove or fix those "
                             f"{what_line}.", line=int(lines[0]) if at_line else None)
    if normals is None:
        if require_normals:
            raise MissingNormalsError(path, "the points have no normals (3 numbers per line: x y z)"
                                      f". This method needs oriented normals: {ESTIMATE_HINT}.")
    elif zero_rows:
        rows = np.concatenate(zero_rows)
        lines = line_of(rows)
        raise InputFileError(path, f"{len(rows)} normal(s) have zero length ({what_line} "
                             f"{_describe_lines(lines)}). Give those points a direction, "
                             "remove them, or estimate normals instead.",
                             line=int(lines[0]) if at_line else None)
    if len(points) < min_points:
        raise InputFileError(path, f"only {len(points)} point(s); at least {min_points} are "
                             "needed to reconstruct a surface.")
    return PointCloud(points, normals, None if path is None else str(path))


# --------------------------------------------------------------------------------------------
# files


def _check_path(path) -> tuple[Path, int]:
    """The path and its size in bytes, if it is a regular file we can read."""
    p = Path(path)
    try:
        st = os.stat(p)  # follows symlinks: a link to /dev/zero is a device
    except FileNotFoundError:
        hint = "" if p.is_absolute() else f" (a relative path is resolved from {os.getcwd()})"
        raise InputFileError(p, f"file not found: {p}. Check the path{hint}.") from None
    except OSError as exc:
        raise InputFileError(p, f"cannot be read: {exc.strerror or exc}.") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputFileError(p, "is a folder, not a file. Choose a file inside it.")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a named pipe (FIFO)" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise InputFileError(p, f"is {kind}, not a regular file; only files on disk can be "
                             "read (save the data to a file first).")
    return p, st.st_size


@contextmanager
def _open(p: Path):
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise InputFileError(p, f"cannot be opened: {exc.strerror or exc}.") from None
    with fh:
        yield fh


_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")
#: how to convert a UTF-16 file, for the messages
UTF16_ADVICE = ("convert it to UTF-8, e.g. 'iconv -f UTF-16 -t UTF-8 IN > OUT', or in "
                "PowerShell 'Get-Content IN | Set-Content -Encoding utf8 OUT'")


def _looks_utf16(data: bytes) -> bool:
    """UTF-16 text without a byte-order mark: ASCII characters with a NUL beside each."""
    head = data[:4096]
    if len(head) < 8:
        return False
    even, odd = head[0::2], head[1::2]
    return (odd.count(0) > 0.9 * len(odd) and even.count(0) < 0.1 * len(even)) or \
        (even.count(0) > 0.9 * len(even) and odd.count(0) < 0.1 * len(odd))


def nul_error(p: Path, data: bytes, line: int) -> InputFileError:
    """The error for text holding NUL bytes: UTF-16 said as such, with the conversion."""
    if data.startswith(_UTF16_BOMS) or _looks_utf16(data):
        return InputFileError(p, f"this file is UTF-16 text, which cannot be read here; "
                              f"{UTF16_ADVICE}.")
    return InputFileError(p, "looks like a binary file, not text (it holds NUL bytes). "
                          "Expected lines of numbers x y z nx ny nz.",
                          line=line + data[:data.index(b"\0")].count(b"\n"))


@contextmanager
def _open_text(p: Path, size: int):
    """(binary file, size) of a text file for the line readers: UTF-16 with a byte-order mark
    (what PowerShell's ``>`` writes) is converted to UTF-8 in a temporary file first, in
    blocks (line numbers stay the same); UTF-16 without a mark is refused with the advice."""
    with _open(p) as fh:
        head = fh.read(4096)
        fh.seek(0)
        if not head.startswith(_UTF16_BOMS):
            if _looks_utf16(head):
                raise nul_error(p, head, 1)
            yield fh, size
            return
        import codecs
        import tempfile

        decoder = codecs.getincrementaldecoder("utf-16")(errors="strict")
        with tempfile.TemporaryFile() as out:
            try:
                while True:
                    block = fh.read(CHUNK_BYTES)
                    text = decoder.decode(block, final=not block)
                    out.write(text.encode("utf-8"))
                    if not block:
                        break
            except UnicodeDecodeError as exc:
                raise InputFileError(p, f"starts like UTF-16 text but is not ({exc.reason}); "
                                     f"{UTF16_ADVICE}.") from None
            out.flush()
            converted = out.tell()
            out.seek(0)
            yield out, converted


def check_output(path, suffixes=None) -> Path:
    """Refuse an output path before any work is done: a folder, a missing folder, a wrong
    suffix, a name that cannot be created there (too long, a read-only folder; the temporary
    the write will use is tried too). Returns it as a Path."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise InputFileError(p, f"the output must end in {' or '.join(suffixes)}.")
    check_name_length(p)
    if p.is_dir():
        raise InputFileError(p, "is a folder; give a file name for the output.")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputFileError(p, f"the output folder '{parent}' does not exist.")
    if not os.access(parent, os.W_OK):
        raise InputFileError(p, f"the output folder '{parent}' is not writable.")
    return check_writable(p)


# --------------------------------------------------------------------------------------------
# text formats

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$",
                     re.IGNORECASE)


def _tokens(line: str) -> list[str]:
    return line.split("#", 1)[0].split()


def _check_line(p: Path, number: int, tokens: list[str], columns: int | None,
                first_line: int | None) -> None:
    """Raise the error for one bad text line (a non-number, or a wrong column count)."""
    for col, token in enumerate(tokens, start=1):
        if not _NUMBER.match(token):
            raise InputFileError(p, f"'{token[:40]}' (column {col}) is not a number. Each line "
                                 "must hold only numbers: x y z nx ny nz.", line=number)
    if columns is not None and len(tokens) != columns:
        if columns == 1 and len(tokens) in (4, 7):
            raise InputFileError(p, "looks like a Leica/scanner .pts file (a point count on "
                                 f"line {first_line}, then x y z intensity [r g b]); it has no "
                                 f"normals. Export x y z nx ny nz instead, or {ESTIMATE_HINT}.",
                                 line=first_line)
        raise InputFileError(p, f"has {len(tokens)} numbers but line {first_line} has "
                             f"{columns}. Every line must have the same columns: "
                             "x y z nx ny nz.", line=number)


def _column_error(p: Path, columns: int, line: int, require_normals: bool):
    if columns == 1:
        return InputFileError(p, "holds one number per line; expected 6 per line: "
                              "x y z nx ny nz.", line=line)
    if columns == 3:
        return MissingNormalsError(p, "has 3 numbers per line (x y z): no normals. This method "
                                   f"needs oriented normals: {ESTIMATE_HINT}.", line=line)
    if columns in (4, 7):
        if not require_normals:  # cannot happen: read as x y z; kept for a clear message
            return InputFileError(p, f"has {columns} numbers per line.", line=line)
        return MissingNormalsError(p, f"has {columns} numbers per line; that looks like scanner "
                                   "data (x y z intensity [r g b]) without normals. Expected "
                                   f"6: x y z nx ny nz, or {ESTIMATE_HINT}.", line=line)
    return InputFileError(p, f"has {columns} number(s) per line; expected 6 (x y z nx ny nz) or 3 "
                          "(x y z, no normals).", line=line)


#: the longest text line read (a line of six numbers takes well under 200 bytes)
MAX_LINE_BYTES = 1 << 20


def finish_line(p: Path, fh, left: int, line: int) -> bytes:
    """The rest of the current line (up to ``left`` bytes of the file), read in blocks and
    checked for NUL bytes as it comes: a line longer than :data:`MAX_LINE_BYTES` is refused,
    never read whole."""
    parts, got = [], 0
    while got < left:
        piece = fh.readline(min(1 << 16, left - got))
        if not piece:
            break
        if b"\0" in piece:
            raise nul_error(p, piece, line)
        parts.append(piece)
        got += len(piece)
        if piece.endswith(b"\n"):
            break
        if got > MAX_LINE_BYTES:
            raise InputFileError(p, f"has a line longer than {MAX_LINE_BYTES >> 20} MB; this is "
                                 "not a text file of points (one point per line).", line=line)
    return b"".join(parts)


class _TextChunks:
    """Whole lines of a text file, a few MB at a time: (first line number, bytes)."""

    def __init__(self, p: Path, fh, size: int, start: int = 0, first_line: int = 1,
                 chunk: int | None = None):
        self.p, self.fh, self.size = p, fh, size
        self.chunk = CHUNK_BYTES if chunk is None else chunk
        self.pos, self.line = start, first_line

    def __iter__(self):
        fh = self.fh
        fh.seek(self.pos)
        while self.pos < self.size:
            data = fh.read(min(self.chunk, self.size - self.pos))
            if not data:
                break
            if b"\0" in data:  # before completing the last line: it may be gigabytes long
                raise nul_error(self.p, data, self.line)
            if self.pos + len(data) < self.size and not data.endswith(b"\n"):
                data += finish_line(self.p, fh, self.size - self.pos - len(data),
                                    self.line + data.count(b"\n"))
            start_line, start_pos = self.line, self.pos
            self.pos += len(data)
            self.line += data.count(b"\n")
            yield start_line, start_pos, data


def _count_lines(fh, size: int, start: int = 0, progress=None) -> int:
    """An upper bound of the lines from ``start``: a cheap first pass over the bytes, so that
    the arrays are allocated once at their final size (bench/io_bench.py, "Sizing the
    arrays")."""
    fh.seek(start)
    count, left = 0, size - start
    buffer = bytearray(min(CHUNK_BYTES, max(left, 1)))
    view = memoryview(buffer)
    while left > 0:
        got = fh.readinto(view[:min(len(buffer), left)])
        if not got:
            break
        count += buffer.count(b"\n", 0, got)
        left -= got
        if progress is not None:
            progress.check()
    return count + 1


def _parse_lines(p: Path, data: bytes, first_line: int, columns: int | None) -> np.ndarray:
    """The numbers of a chunk of whole text lines, one row per data line (blank lines and
    comments skipped); any problem raises the line-precise error."""
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data", numpy 1.x deprecations
            rows = np.loadtxt(io.BytesIO(data), comments="#", ndmin=2, dtype=np.float64,
                              encoding="latin-1")
    except ValueError:
        rows = None
    if rows is None or (rows.size and columns is not None and rows.shape[1] != columns):
        _diagnose(p, data, first_line, columns)
        raise InputFileError(p, "cannot be read as lines of numbers.", line=first_line)
    return rows


def _diagnose(p: Path, data: bytes, first_line: int, columns: int | None,
              first_data_line: int | None = None) -> None:
    text = data.decode("utf-8", errors="replace")
    for number, line in enumerate(text.splitlines(), start=first_line):
        tokens = _tokens(line)
        if not tokens:
            continue
        _check_line(p, number, tokens, columns, first_data_line or number)
        if columns is None:
            columns, first_data_line = len(tokens), number


def _data_line_numbers(p: Path, data: bytes, first_line: int) -> np.ndarray:
    text = data.decode("utf-8", errors="replace")
    return np.asarray([n for n, line in enumerate(text.splitlines(), start=first_line)
                       if _tokens(line)], dtype=np.int64)


def read_points_text(path, require_normals: bool = True, progress=None,
                     attributes: bool = True) -> PointCloud:
    """Read a ``.pts`` / ``.xyz`` text file: 6 columns (x y z nx ny nz), or without normals 3
    (x y z), or a scanner's 4 or 7 (x y z intensity [r g b], with or without a first line
    holding the point count), whose positions are read when normals will be estimated, with
    their intensity and 8-bit sRGB colour when ``attributes``."""
    p, size = _check_path(path)
    with _open_text(p, size) as (fh, size):
        head = fh.read(min(size, CHUNK_BYTES))
        if b"\0" in head:  # refused before a pass over the whole file
            raise nul_error(p, head, 1)
        lines_upper = _count_lines(fh, size, progress=progress)
        chunks = iter(_TextChunks(p, fh, size))
        points = normals = extra = None
        filled = 0
        columns = first_line = None
        skip_first_row = False
        spans = []  # (first row, first line, file offset, bytes): to name lines in messages
        for start_line, offset, data in chunks:
            if start_line == 1 and data.startswith(b"\xef\xbb\xbf"):
                data = b"   " + data[3:]  # a Windows BOM is not a number
            if columns is None:
                first = _first_data_lines(data, 2, start_line)
                if not first:
                    continue
                columns, skip_first_row = _text_columns(p, first, require_normals)
                first_line = first[0][0]
                declared = first[0][1][0] if skip_first_row else None
                if columns == 6 or (columns in (3, 4, 7) and not require_normals):
                    # a data line holds at least `columns` one-digit numbers and separators
                    rows_upper = min(lines_upper, (size - offset + 1) // (2 * columns) + 1)
                    points = np.empty((rows_upper, 3), dtype=np.float64)
                    if columns == 6:
                        normals = np.empty((rows_upper, 3), dtype=np.float64)
                    elif columns in (4, 7) and attributes:
                        extra = np.empty((rows_upper, columns - 3), dtype=np.float32)
                else:
                    _diagnose(p, data, start_line, None)  # a bad line comes first
                    raise _column_error(p, columns, first_line, require_normals)
            if skip_first_row:
                # drop the count line from this chunk only; it is not a point
                cut = _line_start(data, first_line - start_line + 1)
                data, start_line, offset = data[cut:], first_line + 1, offset + cut
                skip_first_row = False
            rows = _parse_lines(p, data, start_line, columns)
            if not rows.size:
                continue
            m = len(rows)
            spans.append((filled, start_line, offset, len(data)))
            points[filled:filled + m] = rows[:, :3]
            if normals is not None:
                normals[filled:filled + m] = rows[:, 3:6]
            if extra is not None:
                extra[filled:filled + m] = rows[:, 3:columns]
            filled += m
            if progress is not None:
                progress.update("reading", offset / max(size, 1))

        if points is None or filled == 0:
            raise InputFileError(p, "no points found (the file is empty or holds only "
                                 "comments). Expected one point per line: x y z nx ny nz.")

        def line_of(rows_wanted):
            rows_wanted = np.asarray(rows_wanted)
            out = np.empty(len(rows_wanted), dtype=np.int64)
            starts = np.asarray([s[0] for s in spans])
            which = np.searchsorted(starts, rows_wanted, side="right") - 1
            for span in np.unique(which):
                row0, line0, off, length = spans[span]
                fh.seek(off)
                numbers = _data_line_numbers(p, fh.read(length), line0)
                mask = which == span
                out[mask] = numbers[rows_wanted[mask] - row0]
            return out

        points = _shrink(points, filled)
        normals = None if normals is None else _shrink(normals, filled)
        cloud = validate_cloud(points, normals, p, line_of, require_normals=require_normals,
                               own=True)
        if extra is not None:
            from ..cloud import attributes as attrs

            extra = _shrink(extra, filled)
            cloud.attributes["intensity"] = np.ascontiguousarray(extra[:, 0])
            if columns == 7:
                cloud.attributes["color"] = attrs.colours_from_file(extra[:, 1:4], 255.0, p,
                                                                    line_of)
        if declared is not None:
            note = _count_line_note(p, declared, first_line, filled)
            if note:
                cloud.warnings.append(note)
        return cloud


def _count_line_note(p: Path, declared: str, line: int, present: int) -> str | None:
    """A warning when a Leica file's count line disagrees with the points it holds. Not an
    error: the points present are read and checked line by line; a count that disagrees
    usually means an edited or merged export, which the user should hear about."""
    try:
        value = float(declared)
    except ValueError:
        value = float("nan")
    if value == present:
        return None
    said = f"{int(value):,}" if value.is_integer() else declared[:40]
    return (f"{p.name}, line {line}: the count line says {said} points but the file holds "
            f"{present:,}; the {present:,} present were read (check the export if points are "
            "missing).")


def _shrink(array: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` rows, without a copy: a copy would double the peak for a file with many
    comment or blank lines (the rows never written were never touched, so cost no memory)."""
    if n == len(array):
        return array
    if array.flags.owndata and array.flags.c_contiguous:
        # in place (realloc): the reader holds the only reference, no view of it is alive
        array.resize((n,) + array.shape[1:], refcheck=False)
        return array
    return array[:n].copy()


def _text_columns(p: Path, first: list, require_normals: bool) -> tuple[int, bool]:
    """(columns, whether the first data line is a point count) from the first two data lines
    of a text file; raises for a bad first line or a Leica file that needs normals."""
    (line1, tokens1), rest = first[0], first[1:]
    _check_line(p, line1, tokens1, None, None)
    if len(tokens1) == 1 and rest:
        line2, tokens2 = rest[0]
        _check_line(p, line2, tokens2, None, None)
        if len(tokens2) in (4, 7) and not require_normals:
            return len(tokens2), True  # a Leica .pts: the count, then x y z intensity [r g b]
        _check_line(p, line2, tokens2, 1, line1)  # the Leica message, or mixed columns
    return len(tokens1), False


def _first_data_lines(data: bytes, count: int, first_line: int = 1
                      ) -> list[tuple[int, list[str]]]:
    """Up to ``count`` (line number, tokens) of the data lines of a chunk starting at line
    ``first_line``."""
    found = []
    for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(),
                                  start=first_line):
        tokens = _tokens(line)
        if tokens:
            found.append((number, tokens))
            if len(found) == count:
                break
    return found


def _line_start(data: bytes, line: int) -> int:
    """Byte offset where the ``line``-th line (1-based) after the first of ``data`` begins."""
    pos = 0
    for _ in range(line):
        nl = data.find(b"\n", pos)
        if nl < 0:
            return len(data)
        pos = nl + 1
    return pos


def write_points_text(path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write ``x y z nx ny nz`` lines (or ``x y z`` when normals is None); positions with 17
    significant digits (float64 exactly), normals with 9."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    with atomic_write(path, "w", newline="\n") as fh:
        fh.write("# " + ("x y z nx ny nz" if normals is not None else "x y z") +
                 " (written by blender_sdf_recon)\n")
        if normals is None:
            np.savetxt(fh, points, fmt="%.17g")
        else:
            data = np.hstack([points, np.asarray(normals, dtype=np.float64).reshape(-1, 3)])
            np.savetxt(fh, data, fmt=["%.17g"] * 3 + ["%.9g"] * 3)


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_INT_TYPES = {"i1", "u1", "i2", "u2", "i4", "u4"}
#: the most properties one PLY element may declare (real files have a handful)
_MAX_PROPERTIES = 256


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list  # (name, dtype) or (name, ("list", count_dtype, item_dtype))
    line: int = 0

    @property
    def has_lists(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.properties)


@dataclass
class _PlyHeader:
    format: str
    elements: list
    body_start: int
    header_lines: int


def _parse_ply_header(p: Path, fh, size: int) -> _PlyHeader:
    magic = fh.readline(16)
    if magic.strip() != b"ply":
        raise InputFileError(p, "is not a PLY file (it must start with the line 'ply').", line=1)
    fmt = None
    elements: list[_PlyElement] = []
    number = 1
    while True:
        raw = fh.readline(4096)
        number += 1
        if not raw or fh.tell() > min(size, 1 << 20):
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
                raise InputFileError(p, f"unknown PLY format '{fmt[:40]}'.", line=number)
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise InputFileError(p, f"bad PLY element line '{text_line[:80]}': the count "
                                     "must be a whole number.", line=number) from None
            if count < 0:
                raise InputFileError(p, f"the PLY header gives element '{words[1]}' a negative "
                                     f"count ({count}).", line=number)
            if any(e.name == words[1] for e in elements):
                raise InputFileError(p, f"the PLY header declares element '{words[1]}' twice.",
                                     line=number)
            elements.append(_PlyElement(words[1], count, [], number))
        elif words[0] == "property" and elements:
            try:
                if words[1] == "list":
                    item = (words[4], ("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
                    if item[1][1] not in _INT_TYPES or item[1][2] not in _INT_TYPES:
                        raise KeyError(words[2])
                else:
                    if len(words) != 3:
                        raise IndexError
                    item = (words[2], _PLY_TYPES[words[1]])
            except (KeyError, IndexError):
                raise InputFileError(p, f"cannot read PLY property '{text_line[:80]}'.",
                                     line=number) from None
            props = elements[-1].properties
            if any(name == item[0] for name, _ in props) or len(props) >= _MAX_PROPERTIES:
                raise InputFileError(p, f"PLY property '{item[0]}' repeats, or element "
                                     f"'{elements[-1].name}' has too many properties.",
                                     line=number)
            props.append(item)
        else:
            raise InputFileError(p, f"unexpected PLY header line '{text_line[:80]}'.",
                                 line=number)
    if fmt is None:
        raise InputFileError(p, "the PLY header has no 'format' line.")
    if not elements:
        raise InputFileError(p, "the PLY header declares no elements (no 'element vertex N').")
    body_start = fh.tell()
    for el in elements:
        if not el.properties and el.count:
            raise InputFileError(p, f"PLY element '{el.name}' has {el.count} records but no "
                                 "properties.", line=el.line)
    return _PlyHeader(fmt, elements, body_start, number)


def _min_record_bytes(el: _PlyElement, fmt: str) -> int:
    """The fewest bytes one record of ``el`` can take: in binary every fixed property's size
    and each list's count; in ASCII one character per value and a separator or newline after
    it (an empty list is still its count, "0")."""
    if fmt == "ascii":
        return 2 * len(el.properties)
    return sum(np.dtype(t[1] if isinstance(t, tuple) else t).itemsize for _, t in el.properties)


def _fixed_dtype(el: _PlyElement, endian: str) -> np.dtype:
    return np.dtype([(name, endian + t) for name, t in el.properties])


def _too_many(p: Path, el: _PlyElement, most: int, what: str):
    return InputFileError(p, f"the PLY header says {el.count:,} '{el.name}' records, but the "
                          f"file holds at most {most:,} ({what}); the count is wrong or the file "
                          "is truncated.", line=el.line)


class _PlyReader:
    """The elements of one PLY file, in order, each read only as far as it is needed."""

    def __init__(self, p: Path, progress=None, phase: str | None = None):
        self.p = p
        self.progress = progress
        self.phase = phase
        self.path, self.size = _check_path(p)

    def read(self, want: dict[str, tuple]) -> dict:
        """``want``: {element: properties to keep ('*' for all)}; returns {element: {property:
        array}} for the wanted elements (lists as (F, k) arrays when every record has the same
        length, else a list of arrays)."""
        p = self.p
        out = {}
        with _open(p) as fh:
            header = _parse_ply_header(p, fh, self.size)
            self.header = header
            pos = header.body_start
            line = header.header_lines + 1
            last = max((i for i, el in enumerate(header.elements) if el.name in want),
                       default=-1)
            for el in header.elements[:last + 1]:
                keep = want.get(el.name)
                if header.format == "ascii":
                    cols, pos, line = self._ascii(fh, el, pos, line, keep)
                else:
                    cols, pos = self._binary(fh, el, pos, header.format, keep)
                if keep is not None:
                    out[el.name] = cols
            self._check_the_rest_fits(header, last, pos)
            if last == len(header.elements) - 1 and pos < self.size:
                fh.seek(pos)
                extra = fh.read(min(self.size - pos, 1 << 16))
                if header.format != "ascii" or extra.strip():
                    raise InputFileError(p, f"{self.size - pos:,} bytes follow the last PLY "
                                         "element; the header's counts do not match the data "
                                         f"(element '{header.elements[-1].name}' says "
                                         f"{header.elements[-1].count:,}).",
                                         line=header.elements[-1].line)
        return out

    def _check_the_rest_fits(self, header: _PlyHeader, last: int, pos: int) -> None:
        """The elements after the last one read are passed over, but their counts must still
        fit the bytes that follow: a header that declares 10^12 faces after 4 vertices, with one
        face line present, is a wrong or truncated file, not 4 points."""
        left = self.size - pos
        need = 0
        for el in header.elements[last + 1:]:
            per = _min_record_bytes(el, header.format)
            need += el.count * per
            if need > left + (1 if header.format == "ascii" else 0):  # a last line without \n
                most = max(0, left - (need - el.count * per)) // max(per, 1)
                raise _too_many(self.p, el, most, f"each record needs at least {per} bytes, "
                                f"{left:,} bytes follow the elements before it")

    # -- binary ------------------------------------------------------------------------------
    def _binary(self, fh, el: _PlyElement, pos: int, fmt: str, keep):
        p, endian = self.p, "<" if fmt == "binary_little_endian" else ">"
        left = self.size - pos
        if not el.has_lists:
            dtype = _fixed_dtype(el, endian)
            if el.count * dtype.itemsize > left:
                raise _too_many(p, el, left // max(dtype.itemsize, 1),
                                f"{dtype.itemsize}-byte records in {left:,} bytes")
            end = pos + el.count * dtype.itemsize
            if keep is None:  # not wanted: its size is known, skip it
                return {}, end
            cols = _destinations(keep, el, el.count)
            per_block = max(1, CHUNK_BYTES // max(dtype.itemsize, 1))
            done = 0
            while done < el.count:
                n = min(per_block, el.count - done)
                self._copy_records(fh, el, pos + done * dtype.itemsize, dtype, n, cols, done)
                done += n
                self._report(pos + done * dtype.itemsize)
            return cols, end
        return self._binary_lists(fh, el, pos, endian, keep)

    def _copy_records(self, fh, el, start: int, dtype, n: int, cols: dict, done: int):
        """Copy the wanted columns of ``n`` records at byte ``start`` into ``cols`` from rows
        ``done`` on: from a memory map of just those bytes (nothing read twice, and the pages
        leave the process with the map), or by a plain read where the file cannot be mapped."""
        base = start - start % mmap.ALLOCATIONGRANULARITY
        try:
            mapped = mmap.mmap(fh.fileno(), start + n * dtype.itemsize - base, offset=base,
                               access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # a file system without mmap, or the file shrank
            fh.seek(start)
            raw = fh.read(n * dtype.itemsize)
            if len(raw) != n * dtype.itemsize:
                raise InputFileError(self.p, f"the '{el.name}' data is truncated.") from None
            _copy_columns(np.frombuffer(raw, dtype=dtype, count=n), cols, done)
            return
        block = np.frombuffer(mapped, dtype=dtype, count=n, offset=start - base)
        _copy_columns(block, cols, done)
        del block  # the map cannot close while a view of it lives
        mapped.close()

    def _binary_lists(self, fh, el, pos, endian, keep):
        p = self.p
        fh.seek(pos)
        left = self.size - pos
        cols = {name: [] for name, _ in el.properties}
        single = len(el.properties) == 1
        if single:  # the usual face element: try "every face has the same k" in one go
            name, (_, cdt, idt) = el.properties[0]
            cdt, idt = np.dtype(endian + cdt), np.dtype(endian + idt)
            if el.count * cdt.itemsize > left:
                raise _too_many(p, el, left // cdt.itemsize, "each needs a count")
            if el.count:
                k = int(np.frombuffer(fh.read(cdt.itemsize), dtype=cdt)[0])
                fh.seek(pos)
                if 0 <= k and el.count * (cdt.itemsize + k * idt.itemsize) <= left:
                    rec = np.dtype([("n", cdt), ("v", idt, (k,))])
                    arr = np.fromfile(fh, dtype=rec, count=el.count)
                    if len(arr) == el.count and (arr["n"] == k).all():
                        return {name: arr["v"].astype(np.int64)}, pos + el.count * rec.itemsize
                    fh.seek(pos)
        # general: record by record, every list length checked against the bytes left
        body = fh.read(left)  # bounded by the file's size
        at = 0
        for index in range(el.count):
            for name, t in el.properties:
                if isinstance(t, tuple):
                    cdt, idt = np.dtype(endian + t[1]), np.dtype(endian + t[2])
                    if at + cdt.itemsize > len(body):
                        raise InputFileError(p, f"the '{el.name}' data is truncated (record "
                                             f"{index + 1} of {el.count:,}).")
                    k = int(np.frombuffer(body, dtype=cdt, count=1, offset=at)[0])
                    at += cdt.itemsize
                    if k < 0 or at + k * idt.itemsize > len(body):
                        raise InputFileError(p, f"'{el.name}' record {index + 1} has a list of "
                                             f"{k:,} values, more than the file holds (or a "
                                             "negative count).")
                    cols[name].append(np.frombuffer(body, dtype=idt, count=k, offset=at)
                                      .astype(np.int64))
                    at += idt.itemsize * k
                else:
                    dt = np.dtype(endian + t)
                    if at + dt.itemsize > len(body):
                        raise InputFileError(p, f"the '{el.name}' data is truncated.")
                    cols[name].append(float(np.frombuffer(body, dtype=dt, count=1,
                                                          offset=at)[0]))
                    at += dt.itemsize
            if index % 65536 == 0:
                self._check()
        return _lists_to_arrays(cols), pos + at

    # -- ascii -------------------------------------------------------------------------------
    def _ascii(self, fh, el: _PlyElement, pos: int, line: int, keep):
        """One record per line (every PLY writer does this); lines counted, never guessed."""
        p = self.p
        if el.count > self.size - pos:
            raise _too_many(p, el, self.size - pos, "one line each")
        n_props = len(el.properties)
        fixed = not el.has_lists
        if fixed:
            # a record is one line of n_props numbers and separators, at least 2 bytes each:
            # no more records fit, so the columns are allocated once, not concatenated
            room = min(el.count, (self.size - pos + 1) // max(2 * n_props, 1))
            cols = _destinations(keep, el, room)
        else:
            cols = {name: [] for name, _ in el.properties}
        got = 0
        fh.seek(pos)
        for start_line, offset, data in _TextChunks(p, fh, self.size, pos, line):
            if got == el.count:
                break
            data = data[:_line_start(data, el.count - got)]
            lines_here = data.count(b"\n") + (0 if data.endswith(b"\n") or not data else 1)
            if fixed:
                rows = self._ascii_rows(data, start_line, n_props, el)
                if got + len(rows) > room:
                    break  # cannot happen (see room); reported as truncated below
                for i, (name, _) in enumerate(el.properties):
                    if name in cols:
                        cols[name][got:got + len(rows)] = rows[:, i]
            else:
                self._ascii_lists(data, start_line, el, cols)
            got += lines_here
            pos, line = offset + len(data), start_line + lines_here
            self._report(pos)
        if got < el.count:
            raise InputFileError(p, f"the '{el.name}' data is truncated: the header says "
                                 f"{el.count:,} records, the file has {got:,}.")
        if not fixed:
            cols = _lists_to_arrays(cols)
        return cols, pos, line

    def _ascii_rows(self, data, first_line, n_props, el):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rows = np.loadtxt(io.BytesIO(data), ndmin=2, dtype=np.float64,
                                  encoding="latin-1", comments=None)
        except ValueError:
            rows = None
        if rows is None or rows.shape[0] != data.count(b"\n") + (not data.endswith(b"\n")) or \
                (rows.size and rows.shape[1] != n_props):
            text = data.decode("utf-8", errors="replace").splitlines()
            for number, text_line in enumerate(text, start=first_line):
                tokens = text_line.split()
                for col, token in enumerate(tokens, start=1):
                    if not _NUMBER.match(token):
                        raise InputFileError(self.p, f"'{token[:40]}' (column {col}) is not a "
                                             "number.", line=number)
                if len(tokens) != n_props:
                    raise InputFileError(self.p, f"has {len(tokens)} values; the PLY element "
                                         f"'{el.name}' has {n_props} properties per record.",
                                         line=number)
            raise InputFileError(self.p, f"the '{el.name}' data cannot be read.",
                                 line=first_line)
        return rows.reshape(-1, n_props)

    def _ascii_lists(self, data, first_line, el, cols):
        text = data.decode("utf-8", errors="replace").splitlines()
        for number, text_line in enumerate(text, start=first_line):
            tokens = text_line.split()
            at = 0
            try:
                for name, t in el.properties:
                    if isinstance(t, tuple):
                        k = int(tokens[at])
                        if k < 0 or at + 1 + k > len(tokens):
                            raise InputFileError(self.p, f"the list of '{el.name}' says {k} "
                                                 f"values but the line holds "
                                                 f"{len(tokens) - at - 1}.", line=number)
                        cols[name].append(np.array([int(v) for v in tokens[at + 1:at + 1 + k]],
                                                   dtype=np.int64))
                        at += 1 + k
                    else:
                        cols[name].append(float(tokens[at]))
                        at += 1
            except (IndexError, ValueError, OverflowError):
                raise InputFileError(self.p, f"the '{el.name}' record is truncated or not "
                                     "a number that fits.", line=number) from None
            if at != len(tokens):
                raise InputFileError(self.p, f"has {len(tokens) - at} more value(s) than the "
                                     f"'{el.name}' element declares.", line=number)

    def _check(self):
        if self.progress is not None:
            self.progress.check()

    def _report(self, pos: int):
        """Between blocks: the fraction of the file read when reading points (a mesh's caller
        keeps its own phase), and a cancel honoured either way."""
        if self.progress is None:
            return
        if self.phase is not None:
            self.progress.update(self.phase, pos / max(self.size, 1))
        else:
            self.progress.check()


class _VertexArrays:
    """Where a PLY vertex element goes: x y z straight into one (N, 3) float64 array and the
    normals (nx ny nz, else normal_x normal_y normal_z) into another, allocated once when the
    count is known, so that no column is held twice (the reader's ``want`` for 'vertex')."""

    def __init__(self, normals: bool = True, attributes: bool = True):
        self.want_normals = normals
        self.want_attributes = attributes
        self.points = self.normals = None
        #: raw colour columns (N, 3) float32 with the stored type's full value, and intensity
        self.colours = self.intensity = None
        self.colour_dtype = None

    def columns(self, el: _PlyElement, rows: int) -> dict | None:
        """{property: a writable float64 column of ``rows``}, or None (lists, or no x y z:
        read the general way, which raises the right error)."""
        names = {name for name, _ in el.properties}
        if el.has_lists or not names >= {"x", "y", "z"}:
            return None
        self.points = np.empty((rows, 3), dtype=np.float64)
        cols = {axis: self.points[:, i] for i, axis in enumerate("xyz")}
        for triple in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
            if self.want_normals and names >= set(triple):
                self.normals = np.empty((rows, 3), dtype=np.float64)
                cols.update({name: self.normals[:, i] for i, name in enumerate(triple)})
                break
        if self.want_attributes:
            types = dict(el.properties)
            for triple in COLOUR_PROPS:
                if names >= set(triple):
                    self.colours = np.empty((rows, 3), dtype=np.float32)
                    self.colour_dtype = types[triple[0]]
                    cols.update({name: self.colours[:, i] for i, name in enumerate(triple)})
                    break
            for name in INTENSITY_PROPS:
                if name in names:
                    self.intensity = np.empty(rows, dtype=np.float32)
                    cols[name] = self.intensity
                    break
        return cols

    def attributes(self, p: Path, line_of, unit: str) -> dict:
        """The colour (decoded to linear) and intensity read, checked."""
        from ..cloud import attributes as attrs

        out = {}
        if self.colours is not None:
            scale = attrs.colour_scale(self.colour_dtype, self.colours)
            out["color"] = attrs.colours_from_file(
                self.colours, scale, p, line_of, unit,
                integer=np.dtype(self.colour_dtype).kind in "iu")
        if self.intensity is not None:
            out["intensity"] = self.intensity
        return out


def _destinations(keep, el: _PlyElement, rows: int) -> dict:
    """{property: float64 column of ``rows``} for the wanted properties of a fixed-size
    element (none when the element is not wanted, only passed over): views into a
    :class:`_VertexArrays` when that is what is wanted."""
    if keep is None:
        return {}
    if isinstance(keep, _VertexArrays):
        cols = keep.columns(el, rows)
        if cols is not None:
            return cols
        keep = _VERTEX_PROPS
    return {name: np.empty(rows, dtype=np.float64) for name, _ in el.properties
            if keep == "*" or name in keep}


def _copy_columns(block: np.ndarray, cols: dict, done: int) -> None:
    with np.errstate(invalid="ignore", over="ignore"):
        for name, column in cols.items():
            column[done:done + len(block)] = block[name]


def _lists_to_arrays(cols: dict) -> dict:
    out = {}
    for name, values in cols.items():
        if values and isinstance(values[0], np.ndarray):
            lengths = {len(v) for v in values}
            out[name] = np.stack(values) if len(lengths) == 1 else values
        else:
            out[name] = np.asarray(values, dtype=np.float64)
    return out


def _ply_vertices(p: Path, data: dict):
    vert = data.get("vertex")
    if vert is None or not all(k in vert for k in "xyz"):
        raise InputFileError(p, "the PLY file has no 'vertex' element with x, y and z.")
    pts = np.column_stack([np.asarray(vert.pop(k), dtype=np.float64) for k in "xyz"])
    normals = None
    for names in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(k in vert for k in names):
            normals = np.column_stack([np.asarray(vert.pop(k), dtype=np.float64) for k in names])
            break
    return pts, normals


_VERTEX_PROPS = ("x", "y", "z", "nx", "ny", "nz", "normal_x", "normal_y", "normal_z")
#: PLY vertex colour spellings (first match wins): the common one, the short one, MeshLab's
#: and Open3D's material names
COLOUR_PROPS = (("red", "green", "blue"), ("r", "g", "b"),
                ("diffuse_red", "diffuse_green", "diffuse_blue"))
#: PLY vertex intensity spellings (CloudCompare writes scalar_Intensity)
INTENSITY_PROPS = ("intensity", "scalar_intensity", "scalar_Intensity", "Intensity")


def _triangulate(polys) -> np.ndarray:
    """Faces as a list of index arrays or an (F, k) array -> (T, 3) triangles (fan)."""
    if isinstance(polys, np.ndarray):
        if polys.ndim == 2 and polys.shape[1] == 3:
            return polys
        if polys.ndim == 2 and polys.shape[1] >= 3:
            k = polys.shape[1]
            return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)])
        if polys.ndim == 2:
            return np.empty((0, 3), dtype=np.int64)
    tris = []
    for poly in polys:
        poly = list(poly)
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def read_points_ply(path, require_normals: bool = True, progress=None,
                    attributes: bool = True) -> PointCloud:
    """Vertices of a PLY file (ASCII or binary) as a point cloud, with their colour
    (``red green blue`` and the spellings in :data:`COLOUR_PROPS`; 8-bit, 16-bit or float)
    and intensity when ``attributes``; faces and other properties ignored."""
    reader = _PlyReader(Path(path), progress, phase="reading")
    vertices = _VertexArrays(normals=True, attributes=attributes)
    data = reader.read({"vertex": vertices})
    p = reader.path
    if vertices.points is not None:
        pts, normals = vertices.points, vertices.normals
    else:
        pts, normals = _ply_vertices(p, data)
    if normals is None and require_normals:
        raise MissingNormalsError(p, "the PLY vertices have no normals (nx ny nz). This method "
                                  f"needs oriented normals: {ESTIMATE_HINT}.")
    header = reader.header
    if header.format == "ascii" and header.elements[0].name == "vertex":
        # one vertex per text line right after the header: name the file's real line
        offset = header.header_lines + 1
        line_of, unit = (lambda rows: np.asarray(rows) + offset), "line"
    else:
        line_of, unit = (lambda rows: np.asarray(rows) + 1), "vertex"
    cloud = validate_cloud(pts, normals, p, line_of=line_of, require_normals=require_normals,
                           unit=unit, own=True)
    if vertices.points is not None:
        cloud.attributes = vertices.attributes(p, line_of, unit)
    return cloud


def _vertex_record(points, normals, attributes) -> tuple[np.ndarray, list[str]]:
    """A PLY vertex record array and its property lines: positions as ``double`` (exact),
    normals as ``float``, colour as sRGB ``uchar red green blue`` (from the linear values),
    intensity as ``float``."""
    from ..cloud.attributes import to_srgb8

    attributes = attributes or {}
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if attributes.get("color") is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if attributes.get("intensity") is not None:
        fields += [("intensity", "f4")]
    rec = np.empty(len(points), dtype=np.dtype(fields).newbyteorder("="))
    for i, axis in enumerate("xyz"):
        rec[axis] = points[:, i]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        for i, axis in enumerate(("nx", "ny", "nz")):
            rec[axis] = normals[:, i]
    if attributes.get("color") is not None:
        rgb = to_srgb8(np.asarray(attributes["color"]).reshape(-1, 3))
        for i, name in enumerate(("red", "green", "blue")):
            rec[name] = rgb[:, i]
    if attributes.get("intensity") is not None:
        rec["intensity"] = np.asarray(attributes["intensity"], dtype=np.float32)
    ply_type = {"f8": "double", "f4": "float", "u1": "uchar"}
    return rec, [f"property {ply_type[t]} {n}" for n, t in fields]


def write_points_ply(path, points: np.ndarray, normals: np.ndarray | None = None,
                     binary: bool = True, attributes: dict | None = None) -> None:
    """Write a PLY point cloud: positions as ``double`` (exact), normals as ``float``, and the
    ``attributes`` given (a cloud's: colour as sRGB ``uchar red green blue``, intensity as
    ``float``)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rec, properties = _vertex_record(points, normals, attributes)
    fmt = f"binary_{sys.byteorder}_endian" if binary else "ascii"
    header = ["ply", f"format {fmt} 1.0", "comment written by blender_sdf_recon",
              f"element vertex {len(points)}", *properties, "end_header"]
    with atomic_write(path) as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            fh.write(rec.tobytes())
        else:
            formats = {"f8": "%.17g", "f4": "%.9g", "u1": "%d"}
            np.savetxt(fh, np.column_stack([rec[n] for n in rec.dtype.names]),
                       fmt=[formats[rec.dtype[n].str[1:]] for n in rec.dtype.names])


def write_points(path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write a point cloud by extension: .ply (binary), else text (.pts/.xyz)."""
    if Path(path).suffix.lower() == ".ply":
        write_points_ply(path, points, normals)
    else:
        write_points_text(path, points, normals)


# --------------------------------------------------------------------------------------------
# meshes


def read_mesh(path, progress=None) -> Mesh:
    """Read a triangle mesh from ``.ply`` or ``.obj`` (polygons are fan-triangulated)."""
    p, _ = _check_path(path)
    suffix = p.suffix.lower()
    if suffix == ".ply":
        reader = _PlyReader(p, progress)
        vertices = _VertexArrays(normals=False)
        data = reader.read({"vertex": vertices, "face": "*"})
        verts = vertices.points if vertices.points is not None else _ply_vertices(p, data)[0]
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
    if not np.isfinite(verts).all():
        raise InputFileError(p, "a vertex has a NaN or infinite coordinate.")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise InputFileError(p, "a face refers to a vertex that does not exist.")
    return Mesh(verts, faces)


def _read_obj(p: Path):
    _, size = _check_path(p)
    verts, polys = [], []
    with _open_text(p, size) as (fh, size):
        for start_line, _, data in _TextChunks(p, fh, size):
            text = data.decode("utf-8", errors="replace")
            for number, line in enumerate(text.splitlines(), start=start_line):
                words = line.split("#", 1)[0].split()
                if not words:
                    continue
                try:
                    if words[0] == "v":
                        if len(words) < 4:
                            raise ValueError
                        verts.append([float(w) for w in words[1:4]])
                    elif words[0] == "f":
                        if len(words) < 4:
                            raise ValueError
                        idx = [int(w.split("/")[0]) for w in words[1:]]
                        polys.append([i - 1 if i > 0 else len(verts) + i for i in idx])
                except ValueError:
                    raise InputFileError(p, f"cannot read '{line.strip()[:80]}'.",
                                         line=number) from None
    if not polys:
        raise InputFileError(p, "the OBJ file has no faces.")
    if any(not -(2**62) < i < 2**62 for poly in polys for i in poly):
        raise InputFileError(p, "a face refers to a vertex that does not exist.")
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), _triangulate(polys)


def write_mesh(path, mesh: Mesh, normals: np.ndarray | None = None,
               attributes: bool = True) -> None:
    """Write ``.ply`` (binary, native byte order, vertex positions as ``double`` so that
    georeferenced coordinates keep every digit) or ``.obj`` (17 significant digits).

    With ``attributes``, the mesh's vertex attributes go too: in PLY colour as sRGB ``uchar
    red green blue`` and intensity as ``float``; in OBJ colour as the widely read extension
    ``v x y z r g b`` (sRGB, 0 to 1: MeshLab, CloudCompare, Blender's importer), intensity
    not at all (OBJ has no place for it).

    The file appears complete or not at all (:func:`.safeio.atomic_write`)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".ply", ".obj"):
        raise InputFileError(p, f"unsupported output type '{suffix}'. Use .ply or .obj.")
    carried = mesh.attributes if attributes else {}
    if suffix == ".ply":
        with atomic_write(p) as fh:
            v, properties = _vertex_record(mesh.vertices, normals, carried)
            header = ["ply", f"format binary_{sys.byteorder}_endian 1.0",
                      "comment written by blender_sdf_recon",
                      f"element vertex {mesh.num_vertices}", *properties,
                      f"element face {mesh.num_faces}", "property list uchar int vertex_indices",
                      "end_header"]
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(v.tobytes())
            rec = np.empty(mesh.num_faces, dtype=[("n", "u1"), ("v", "i4", (3,))])
            rec["n"] = 3
            rec["v"] = mesh.faces
            fh.write(rec.tobytes())
    else:
        with atomic_write(p, "w", newline="\n") as fh:
            fh.write("# written by blender_sdf_recon\n")
            if carried.get("color") is not None:
                from ..cloud.attributes import linear_to_srgb

                np.savetxt(fh, np.column_stack([mesh.vertices, linear_to_srgb(
                    carried["color"]).astype(np.float64)]),
                           fmt="v %.17g %.17g %.17g %.4f %.4f %.4f")
            else:
                np.savetxt(fh, mesh.vertices, fmt="v %.17g %.17g %.17g")
            if normals is not None:
                np.savetxt(fh, normals, fmt="vn %.6g %.6g %.6g")
                np.savetxt(fh, np.repeat(mesh.faces + 1, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
            else:
                np.savetxt(fh, mesh.faces + 1, fmt="f %d %d %d")
