"""The streaming point readers (core, no bpy): chunk by chunk they give exactly what one
straightforward read of the whole file gives, name the same lines in their errors, honour a
cancel between chunks, and hold little more than the arrays they return."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import core
from blender_sdf_recon.core.errors import Cancelled, InputFileError
from blender_sdf_recon.core.io import pointio
from blender_sdf_recon.core.progress import Progress

# whole file at once, a few lines, a line cut in the middle, and less than one number
CHUNKS = [1 << 20, 4096, 61, 7]


@pytest.fixture(params=CHUNKS, ids=lambda c: f"chunk{c}")
def chunk(request, monkeypatch):
    monkeypatch.setattr(pointio, "CHUNK_BYTES", request.param)
    # validation blocks smaller than the cloud too, so that they have boundaries as well
    monkeypatch.setattr(pointio, "VALIDATE_ROWS", 1 << 16 if request.param > 4096 else 5)
    return request.param


def cloud(n=257, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * scale
    p[::7] *= 1e5  # georeferenced magnitudes beside small ones
    normals = rng.normal(size=(n, 3))
    normals[::11] *= 1e-200  # tiny but not zero: normalised without underflow
    return p, normals


def unit(normals):
    """The documented normalisation: by the largest component first, then by the length."""
    n = normals / np.abs(normals).max(axis=1)[:, None]
    return n / np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]


def text_lines(rows, fmt="%.17g"):
    return [" ".join(fmt % v for v in row) for row in rows]


def assert_identical(got, expected):
    assert got.dtype == np.float64 and got.shape == expected.shape
    assert np.array_equal(got, expected), np.abs(got - expected).max()


# ---------------------------------------------------------------------------------------------
# text


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_text_equals_one_loadtxt_of_the_whole_file(tmp_path, chunk, newline, with_normals):
    p, n = cloud()
    rows = np.hstack([p, n]) if with_normals else p
    lines = text_lines(rows)
    # comments, blank lines, tabs and trailing comments among the data, no final newline
    lines.insert(0, "# x y z nx ny nz")
    lines[10] = "\t" + lines[10].replace(" ", " \t ") + "   # trailing comment"
    lines[40:40] = ["", "   ", "# a comment in the middle"]
    path = tmp_path / ("a.pts" if with_normals else "a.xyz")
    path.write_bytes(newline.join(lines).encode())
    reference = np.loadtxt(path, comments="#")
    got = core.read_points(path, require_normals=with_normals)
    assert_identical(got.points, reference[:, :3])
    if with_normals:
        assert_identical(got.normals, unit(reference[:, 3:]))
    else:
        assert got.normals is None


def test_many_blank_lines_are_dropped_without_a_copy(tmp_path, chunk):
    """Blank lines make the line count a loose bound; the arrays are shrunk in place."""
    p, n = cloud(100)
    path = tmp_path / "gappy.pts"
    path.write_text("\n\n\n".join(text_lines(np.hstack([p, n]))) + "\n\n\n")
    got = core.read_points(path)
    reference = np.loadtxt(path)
    assert_identical(got.points, reference[:, :3])
    assert_identical(got.normals, unit(reference[:, 3:]))
    for array in (got.points, got.normals):  # the memory behind them is exactly N rows
        root = array
        while isinstance(root.base, np.ndarray):
            root = root.base
        assert root.nbytes == array.nbytes == 100 * 3 * 8


def test_leica_pts_without_normals_is_read_across_chunks(tmp_path, chunk):
    p, _ = cloud(50)
    body = [f"{x:.6f} {y:.6f} {z:.6f} -1200 10 20 30" for x, y, z in p]
    path = tmp_path / "leica.pts"
    path.write_text(f"{len(p)}\n" + "\n".join(body) + "\n")
    got = core.read_points(path, require_normals=False)
    assert_identical(got.points, np.loadtxt(path, skiprows=1)[:, :3])


def test_a_bad_line_far_into_the_file_is_named(tmp_path, chunk):
    p, n = cloud(300)
    lines = text_lines(np.hstack([p, n]), fmt="%.6g")
    lines[266] = lines[266].rsplit(" ", 1)[0] + " 1O"  # a letter O, not a zero
    path = tmp_path / "bad.pts"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFileError) as info:
        core.read_points(path)
    assert info.value.line == 267 and "'1O' (column 6)" in str(info.value)


def test_nan_and_zero_normals_are_named_across_validation_blocks(tmp_path, chunk):
    p, n = cloud(300)
    rows = np.hstack([p, n])
    rows[[3, 150, 299], 4] = np.nan
    path = tmp_path / "nan.pts"
    path.write_text("# header\n" + "\n".join(text_lines(rows)) + "\n")
    with pytest.raises(InputFileError) as info:
        core.read_points(path)
    assert "3 point(s) contain NaN" in str(info.value) and "lines 5, 152, 301" in str(info.value)
    rows[[3, 150, 299], 4] = 1.0
    rows[[8, 200], 3:] = 0.0
    path.write_text("# header\n" + "\n".join(text_lines(rows)) + "\n")
    with pytest.raises(InputFileError) as info:
        core.read_points(path)
    assert "2 normal(s) have zero length" in str(info.value)
    assert "lines 10, 202" in str(info.value) and info.value.line == 10


def test_validate_leaves_the_callers_arrays_alone(monkeypatch):
    monkeypatch.setattr(pointio, "VALIDATE_ROWS", 3)
    p, n = cloud(20)
    given = n.copy()
    out = pointio.validate_cloud(p, n)
    assert np.array_equal(n, given) and not np.shares_memory(out.normals, n)
    assert_identical(out.normals, unit(given))
    n32 = np.random.default_rng(2).normal(size=n.shape).astype(np.float32)
    out32 = pointio.validate_cloud(p, n32)
    assert_identical(out32.normals, unit(n32.astype(np.float64)))


# ---------------------------------------------------------------------------------------------
# PLY

def ply_bytes(fmt, fields, records, before="", after=""):
    """A PLY file: ``fields`` [(name, ply type, numpy type)], ``records`` a structured array."""
    header = ["ply", f"format {fmt} 1.0", "comment streamed"] + ([before] if before else [])
    header += [f"element vertex {len(records)}"]
    header += [f"property {ply} {name}" for name, ply, _ in fields]
    header += ([after] if after else []) + ["end_header"]
    head = ("\n".join(header) + "\n").encode()
    if fmt == "ascii":
        body = "".join(" ".join(repr(v.item()) if isinstance(v, np.floating) else str(v)
                                for v in rec) + "\n" for rec in records)
        return head + body.encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, order + t) for name, _, t in fields])
    return head + records.astype(dtype).tobytes()


FIELDS = {
    "float32, extras": [("x", "float", "f4"), ("red", "uchar", "u1"), ("y", "float", "f4"),
                        ("z", "float", "f4"), ("intensity", "float", "f4"),
                        ("nx", "float", "f4"), ("ny", "float", "f4"), ("nz", "float", "f4"),
                        ("flags", "int", "i4")],
    "float64, normal_x": [("flags", "ushort", "u2"), ("x", "double", "f8"),
                          ("y", "double", "f8"), ("z", "double", "f8"),
                          ("normal_x", "double", "f8"), ("normal_y", "double", "f8"),
                          ("normal_z", "double", "f8")],
    "mixed, no normals": [("x", "double", "f8"), ("y", "float", "f4"), ("z", "int", "i4"),
                          ("alpha", "uchar", "u1")],
}


def records(fields, n=203, seed=1):
    rng = np.random.default_rng(seed)
    dtype = np.dtype([(name, t) for name, _, t in fields])
    rec = np.zeros(n, dtype=dtype)
    for name, _, t in fields:
        if np.dtype(t).kind == "f":
            rec[name] = rng.normal(size=n) * (1e5 if name in "xyz" else 1.0)
        else:
            rec[name] = rng.integers(0, 100, size=n)
    return rec


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("kind", list(FIELDS))
def test_ply_equals_its_records(tmp_path, chunk, fmt, kind):
    fields = FIELDS[kind]
    rec = records(fields)
    path = tmp_path / "c.ply"
    # an element before the vertices (passed over) and faces after them (not read)
    data = ply_bytes(fmt, fields, rec, before="element camera 1\nproperty float fov",
                     after="element face 0\nproperty list uchar int vertex_indices")
    camera = b"1.5\n" if fmt == "ascii" else np.array([1.5], dtype="<f4" if "little" in fmt
                                                      else ">f4").tobytes()
    head, body = data.split(b"end_header\n")
    path.write_bytes(head + b"end_header\n" + camera + body)
    names = [name for name, _, _ in fields]
    normal_names = [k for k in ("nx", "ny", "nz", "normal_x", "normal_y", "normal_z")
                    if k in names]
    got = core.read_points(path, require_normals=bool(normal_names))
    expected = np.column_stack([rec[k].astype(np.float64) for k in "xyz"])
    assert_identical(got.points, expected)
    if normal_names:
        assert_identical(got.normals, unit(np.column_stack(
            [rec[k].astype(np.float64) for k in normal_names])))
    else:
        assert got.normals is None


def test_binary_ply_reads_the_same_without_a_memory_map(tmp_path, chunk, monkeypatch):
    """Where the file system cannot map the file, a plain read gives the same arrays."""
    fields = FIELDS["float32, extras"]
    path = tmp_path / "c.ply"
    path.write_bytes(ply_bytes("binary_big_endian", fields, records(fields)))
    mapped = core.read_points(path)

    def refuse(*args, **kwargs):
        raise OSError("no mmap here")

    monkeypatch.setattr(pointio.mmap, "mmap", refuse)
    plain = core.read_points(path)
    assert_identical(plain.points, mapped.points)
    assert_identical(plain.normals, mapped.normals)


def test_ascii_ply_count_beyond_what_the_bytes_hold_is_truncated_not_allocated(tmp_path):
    """A count the bytes cannot hold (12+ bytes a record) sizes nothing; the message is the
    usual one, with the records really there."""
    fields = FIELDS["float64, normal_x"]
    data = ply_bytes("ascii", fields, records(fields, n=40))
    path = tmp_path / "c.ply"
    path.write_bytes(data.replace(b"element vertex 40", b"element vertex 900"))
    assert 900 <= len(data)  # within the old "one line each" bound: not refused up front
    with pytest.raises(InputFileError, match="says 900 records, the file has 40"):
        core.read_points(path)


def test_mesh_vertices_are_read_into_one_array(tmp_path):
    from blender_sdf_recon.core.data import shapes

    mesh = shapes.reference_mesh("sphere", resolution=16)
    path = tmp_path / "m.ply"
    core.write_mesh(path, mesh)
    back = core.read_mesh(path)
    assert_identical(back.vertices, mesh.vertices.astype(np.float64))
    assert back.vertices.flags.c_contiguous and back.vertices.shape[1] == 3


# ---------------------------------------------------------------------------------------------
# progress and cancel


class CancelAfter(Progress):
    """Cancels itself at its ``after``-th update, as a user's click between two would."""

    def __init__(self, after):
        super().__init__()
        self.after, self.fractions = after, []

    def update(self, phase=None, fraction=0.0, detail=None, **losses):
        self.fractions.append(fraction)
        if len(self.fractions) == self.after:
            self.cancel()
        super().update(phase, fraction, detail, **losses)


def big_files(tmp_path):
    p, _ = cloud(4000)
    n = np.random.default_rng(3).normal(size=p.shape)  # no tiny ones: PLY normals are float32
    text = tmp_path / "big.pts"
    core.write_points_text(text, p, n)
    ply = tmp_path / "big.ply"
    core.write_points_ply(ply, p, n, binary=True)
    ascii_ply = tmp_path / "big_ascii.ply"
    core.write_points_ply(ascii_ply, p, n, binary=False)
    return text, ply, ascii_ply


@pytest.mark.parametrize("which", [0, 1, 2], ids=["pts", "binary ply", "ascii ply"])
def test_progress_is_reported_chunk_by_chunk_and_a_cancel_stops_the_next(tmp_path,
                                                                          monkeypatch, which):
    monkeypatch.setattr(pointio, "CHUNK_BYTES", 4096)
    path = big_files(tmp_path)[which]
    whole = CancelAfter(after=None)
    core.read_points(path, progress=whole)
    chunks = path.stat().st_size / 4096
    assert len(whole.fractions) >= 0.5 * chunks  # one update a chunk
    assert whole.fractions == sorted(whole.fractions) and whole.fractions[-1] > 0.95

    stopping = CancelAfter(after=3)
    with pytest.raises(Cancelled):
        core.read_points(path, progress=stopping)
    assert len(stopping.fractions) == 3  # not one chunk more after the cancel


def test_a_cancel_before_the_count_pass_ends_it(tmp_path):
    path = big_files(tmp_path)[0]
    progress = Progress()
    progress.cancel()
    with pytest.raises(Cancelled):
        core.read_points(path, progress=progress)


# ---------------------------------------------------------------------------------------------
# memory

PEAK = """
import json, sys
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
from blender_sdf_recon import core
before = hwm()
cloud = core.read_points(sys.argv[1])
print(json.dumps({"peak": hwm() - before, "arrays": cloud.points.nbytes + cloud.normals.nbytes,
                  "n": len(cloud)}))
"""


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
@pytest.mark.parametrize("suffix", [".pts", ".ply"])
def test_reading_a_million_points_peaks_below_twice_the_arrays(tmp_path, suffix):
    """VmHWM in a fresh process (ru_maxrss would carry pytest's peak over through exec)."""
    count = 1_000_000
    rng = np.random.default_rng(0)
    p = rng.normal(size=(count, 3))
    path = tmp_path / f"m{suffix}"
    if suffix == ".ply":
        core.write_points_ply(path, p, p, binary=True)
    else:
        np.savetxt(path, np.hstack([p, p]), fmt="%.9g")
    proc = subprocess.run([sys.executable, "-c", PEAK, str(path)], capture_output=True,
                          text=True, check=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["n"] == count
    # 2x the arrays is the bound; the reader's own constant (a chunk, its parse) is a few MB
    assert got["peak"] <= 2 * got["arrays"] + (8 << 20), got
    assert got["peak"] <= 1.25 * got["arrays"] + (8 << 20), got  # what it achieves


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_elements_after_the_vertices_must_fit_the_bytes_left(tmp_path, fmt):
    """The faces are passed over, not read, but a header that declares 10^12 of them after 4
    vertices, with one face present, is a wrong or truncated file: it was read as 4 points and
    meshed with exit 0 (issue 33). The true count, or one the bytes could hold, still reads."""
    header = ("ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
              "element face {n}\nproperty list uchar int vertex_indices\nend_header\n")
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    normals = np.tile(np.float32([0, 0, 1]), (4, 1))
    if fmt == "ascii":
        body = "".join(" ".join(f"{v:g}" for v in (*p, *q)) + "\n"
                       for p, q in zip(points, normals, strict=True)).encode() + b"3 0 1 2\n"
    else:
        body = np.hstack([points, normals]).astype("<f4").tobytes() + \
            bytes([3]) + np.array([0, 1, 2], "<i4").tobytes()
    for n, ok in [(1, True), (10**12, False), (2, True)]:
        path = tmp_path / f"{fmt}-{n}.ply"
        path.write_bytes(header.format(fmt=fmt, n=n).encode() + body)
        if ok:
            assert len(core.read_points(path).points) == 4
            continue
        with pytest.raises(InputFileError) as err:
            core.read_points(path)
        text = str(err.value)
        assert f"says {n:,} 'face' records" in text and "line 10" in text
        assert "count is wrong or the file is truncated" in text
