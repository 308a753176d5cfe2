"""The LAS/LAZ and E57 readers (core/io/lidar.py): exact positions, colours decoded to linear,
intensity, classes, normals, merged posed scans, and one-sentence errors for damaged files.
Files are written by laspy and libE57 from known clouds (tests/core/io/lidar_files.py)."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from lidar_files import UTM_OFFSETS, UTM_SCALES, E57Pages, write_e57, write_las

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import attributes as attrs
from blender_sdf_recon.core.errors import InputFileError, MissingNormalsError
from blender_sdf_recon.core.io import lidar


def known_ints(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.integers(-2_000_000, 2_000_000, n),
                            rng.integers(-2_000_000, 2_000_000, n),
                            rng.integers(-50_000, 50_000, n)])


def world(ints):
    """What the file's points are: ints * scale + offset, in float64."""
    return ints * np.asarray(UTM_SCALES) + np.asarray(UTM_OFFSETS)


@pytest.fixture
def small_chunks(monkeypatch):
    """Blocks of 64 points, so that every test file is read in several."""
    monkeypatch.setattr(lidar, "CHUNK_POINTS", 64)
    monkeypatch.setattr(lidar, "COLOUR_ROWS", 50)


class Steps:
    def __init__(self):
        self.fractions = []

    def update(self, phase, fraction=0.0, **_):
        assert phase == "reading"
        self.fractions.append(fraction)


# --------------------------------------------------------------------------------------------
# LAS / LAZ


@pytest.mark.parametrize("version, point_format, suffix", [
    ("1.2", 0, ".las"), ("1.2", 2, ".las"), ("1.4", 6, ".las"), ("1.4", 7, ".las"),
    ("1.2", 3, ".laz"), ("1.4", 7, ".laz")])
def test_las_positions_exact_with_utm_offsets_and_intensity(tmp_path, small_chunks, version,
                                                            point_format, suffix):
    ints = known_ints()
    rng = np.random.default_rng(1)
    intensity = rng.integers(0, 65536, len(ints))
    rgb = rng.integers(0, 256, (len(ints), 3)) if point_format in (2, 3, 7) else None
    path = write_las(tmp_path / f"scan{suffix}", ints, version=version,
                     point_format=point_format, rgb=rgb, intensity=intensity)
    steps = Steps()
    cloud = core.read_points(path, require_normals=False, progress=steps)
    assert np.array_equal(cloud.points, world(ints))  # every digit of 512345.678 + k/1000
    assert cloud.points[:, 0].min() > 5e5 and cloud.points[:, 1].min() > 4e6
    assert cloud.normals is None
    assert np.array_equal(cloud.intensity, intensity.astype(np.float32))
    assert cloud.info["format"] == f"{'LAZ' if suffix == '.laz' else 'LAS'} {version}"
    assert cloud.info["point_format"] == point_format
    assert cloud.info["points_in_file"] == len(ints)
    if rgb is None:
        assert cloud.colors is None
    else:  # 8-bit values in the 16-bit fields: read as 8-bit, decoded to linear
        assert cloud.info["colour_bits"] == 8
        np.testing.assert_allclose(cloud.colors, attrs.srgb_to_linear(rgb / 255.0), atol=1e-6)
    assert len(steps.fractions) >= len(ints) // 64 and steps.fractions[-1] == 1.0
    assert steps.fractions == sorted(steps.fractions)


def test_true_16_bit_colours_decode_to_linear(tmp_path):
    ints = known_ints(200)
    rgb = np.random.default_rng(2).integers(0, 65536, (200, 3))
    rgb[0] = [65535, 0, 32768]
    path = write_las(tmp_path / "c.laz", ints, version="1.4", point_format=7, rgb=rgb)
    cloud = core.read_points(path, require_normals=False)
    assert cloud.info["colour_bits"] == 16
    assert cloud.colors.dtype == np.float32 and cloud.colors.shape == (200, 3)
    np.testing.assert_allclose(cloud.colors, attrs.srgb_to_linear(rgb / 65535.0), atol=1e-6)
    np.testing.assert_allclose(cloud.colors[0], [1.0, 0.0, 0.21404], atol=2e-5)


def test_no_attributes_reads_no_colour_or_intensity(tmp_path):
    ints = known_ints(50)
    path = write_las(tmp_path / "c.las", ints, point_format=2, rgb=np.ones((50, 3)) * 9,
                     intensity=np.arange(50))
    cloud = core.read_points(path, require_normals=False, attributes=False)
    assert cloud.attributes == {} and np.array_equal(cloud.points, world(ints))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_classification_filter(tmp_path, small_chunks, suffix):
    ints = known_ints(400)
    classes = np.random.default_rng(3).choice([1, 2, 6, 9], size=400)
    intensity = np.arange(400)
    path = write_las(tmp_path / f"c{suffix}", ints, version="1.4", point_format=6,
                     classification=classes, intensity=intensity)
    cloud = core.read_points(path, require_normals=False, classes=[2, 6])
    keep = np.isin(classes, [2, 6])
    assert np.array_equal(cloud.points, world(ints)[keep])
    assert np.array_equal(cloud.intensity, intensity[keep].astype(np.float32))
    assert cloud.info["classes_kept"] == [2, 6] and cloud.info["points_kept"] == keep.sum()
    assert cloud.info["classes_in_file"] == {c: int((classes == c).sum()) for c in (1, 2, 6, 9)}
    assert len(core.read_points(path, require_normals=False)) == 400  # None keeps all
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False, classes=[3, 4])
    text = str(err.value)
    assert f"c{suffix}" in text and "3, 4" in text
    assert "2 (ground" in text and "6 (building" in text and "9 (water" in text


def test_classification_filter_of_a_format_0_file(tmp_path):
    ints = known_ints(100)
    classes = np.arange(100) % 3  # 5-bit classification in the legacy formats
    path = write_las(tmp_path / "old.las", ints, classification=classes)
    cloud = core.read_points(path, require_normals=False, classes=[1])
    assert np.array_equal(cloud.points, world(ints)[classes == 1])


@pytest.mark.parametrize("names", [("NormalX", "NormalY", "NormalZ"), ("nx", "ny", "nz"),
                                   ("normal_x", "normal_y", "normal_z")])
def test_extra_bytes_normals_are_used(tmp_path, small_chunks, names):
    ints = known_ints(150)
    normals = np.random.default_rng(4).normal(size=(150, 3)) * 3
    path = write_las(tmp_path / "n.laz", ints, version="1.4", point_format=6, normals=normals,
                     normal_names=names)
    cloud = core.read_points(path)  # normals required: these are enough
    unit = normals.astype(np.float32).astype(np.float64)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    np.testing.assert_allclose(cloud.normals, unit, atol=1e-12)
    assert cloud.info["normals_from"] == list(names)


def test_las_without_normals_says_to_estimate_them(tmp_path):
    path = write_las(tmp_path / "plain.las", known_ints(20))
    with pytest.raises(MissingNormalsError) as err:
        core.read_points(path)
    assert "plain.las" in str(err.value) and "--estimate-normals" in str(err.value)


def test_lying_las_header_count_is_one_sentence(tmp_path):
    path = write_las(tmp_path / "lie.las", known_ints(40))
    data = bytearray(path.read_bytes())
    data[107:111] = struct.pack("<I", 4_000_000_000)  # the legacy point count of LAS 1.2
    path.write_bytes(bytes(data))
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False)
    text = str(err.value)
    assert text.startswith("lie.las: ") and "4,000,000,000" in text and "holds only 40" in text
    assert "\n" not in text


def test_truncated_las_and_laz_are_one_sentence(tmp_path, small_chunks):
    ints = known_ints(3000)
    for suffix in (".las", ".laz"):
        path = write_las(tmp_path / f"cut{suffix}", ints, version="1.4", point_format=7,
                         rgb=np.zeros((3000, 3)))
        data = path.read_bytes()
        path.write_bytes(data[:len(data) * 2 // 3])
        with pytest.raises(InputFileError) as err:
            core.read_points(path, require_normals=False)
        text = str(err.value)
        assert text.startswith(f"cut{suffix}: ") and "\n" not in text
        assert "truncated" in text or "damaged" in text


def test_lying_laz_count_allocates_only_what_the_bytes_can_hold(tmp_path, monkeypatch,
                                                                small_chunks):
    """A compressed file's count cannot be checked against its bytes: it is allocated for what
    they can plausibly hold and grown as points arrive (here from 64 rows), up to the count."""
    ints = known_ints(1000)
    path = write_las(tmp_path / "grow.laz", ints, version="1.4", point_format=6)
    monkeypatch.setattr(lidar, "LAZ_POINTS_PER_BYTE", 0)
    cloud = core.read_points(path, require_normals=False)
    assert np.array_equal(cloud.points, world(ints))
    data = bytearray(path.read_bytes())
    data[247:255] = struct.pack("<Q", 2**62)  # the LAS 1.4 64-bit point count
    data[107:111] = struct.pack("<I", 0)
    path.write_bytes(bytes(data))
    monkeypatch.setattr(lidar, "LAZ_POINTS_PER_BYTE", 4)
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False)
    assert str(err.value).startswith("grow.laz: ") and "4,611,686,018,427,387,904" in str(err.value)


@pytest.mark.parametrize("content", [b"", b"LASF" + b"\0" * 50, b"not a las file at all" * 20])
def test_garbage_las_is_refused(tmp_path, content):
    path = tmp_path / "bad.las"
    path.write_bytes(content)
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False)
    assert str(err.value).startswith("bad.las: ") and "\n" not in str(err.value)


def test_classes_for_a_ply_are_refused(tmp_path):
    path = tmp_path / "a.ply"
    core.write_points_ply(path, np.eye(4, 3), None)
    with pytest.raises(InputFileError, match="--classes"):
        core.read_points(path, require_normals=False, classes=[2])


# --------------------------------------------------------------------------------------------
# E57


def rotation_matrix(q):
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_e57_one_scan_with_colour_intensity_and_normals(tmp_path, small_chunks):
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(300, 3)) * 100 + [512345.678, 4123456.789, 10.0]
    normals = rng.normal(size=(300, 3))
    rgb = rng.integers(0, 256, (300, 3))
    intensity = rng.random(300).astype(np.float32)
    path = write_e57(tmp_path / "one.e57", [dict(xyz=xyz, rgb=rgb, intensity=intensity,
                                                 normals=normals)])
    steps = Steps()
    cloud = core.read_points(path, progress=steps)
    assert np.array_equal(cloud.points, xyz)  # doubles, no pose: exact
    unit = normals.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(cloud.normals, unit / np.linalg.norm(unit, axis=1)[:, None],
                               atol=1e-12)
    np.testing.assert_allclose(cloud.colors, attrs.srgb_to_linear(rgb / 255.0), atol=1e-6)
    assert np.array_equal(cloud.intensity, intensity)
    assert cloud.info["scans"] == 1 and cloud.info["points_per_scan"] == [300]
    assert cloud.info["format"] == "E57" and isinstance(cloud.info["note"], str)
    assert cloud.warnings == [] and steps.fractions[-1] == 1.0 and len(steps.fractions) >= 4


def test_two_posed_scans_written_by_pye57_meet_in_one_frame(tmp_path, small_chunks):
    """One sphere (radius 5 around a georeferenced centre), its two halves scanned from two
    stations: each scan holds its half in its own frame, with the pose that places it."""
    import pye57

    from blender_sdf_recon.core.data import shapes

    p, _ = shapes.sample("sphere", 400, seed=0)
    centre = np.array([512345.678, 4123456.789, 250.0])
    sphere = p / np.linalg.norm(p, axis=1, keepdims=True) * 5.0 + centre
    halves = [sphere[p[:, 0] < 0], sphere[p[:, 0] >= 0]]
    poses = [((np.cos(0.3), 0.0, 0.0, np.sin(0.3)), centre + [-20.0, 3.0, 1.5]),
             ((0.5, 0.5, -0.5, 0.5), centre + [18.0, -7.0, -2.0])]
    path = tmp_path / "two.e57"
    expected = []
    with pye57.E57(str(path), mode="w") as e57:
        for half, (q, t) in zip(halves, poses, strict=True):
            R = rotation_matrix(q)
            local = ((half - t) @ R).astype(np.float32)  # pye57 stores single precision
            e57.write_scan_raw({f"cartesian{a}": local[:, i].astype(np.float64)
                                for i, a in enumerate("XYZ")},
                               rotation=np.array(q), translation=np.array(t))
            expected.append(local.astype(np.float64) @ R.T + t)
    cloud = core.read_points(path, require_normals=False)
    expected = np.vstack(expected)
    np.testing.assert_allclose(cloud.points, expected, rtol=1e-9, atol=0)
    # the halves meet: every merged point is on the one sphere (float32 local rounding aside)
    np.testing.assert_allclose(np.linalg.norm(cloud.points - centre, axis=1), 5.0, atol=1e-4)
    assert cloud.info["scans"] == 2
    assert cloud.info["points_per_scan"] == [len(halves[0]), len(halves[1])]


def test_spherical_scan_with_invalid_points(tmp_path, small_chunks):
    rng = np.random.default_rng(6)
    rae = np.column_stack([rng.uniform(1, 30, 200), rng.uniform(-np.pi, np.pi, 200),
                           rng.uniform(-1.2, 1.2, 200)])
    invalid = np.where(np.arange(200) % 7 == 0, 2, 0)
    q, t = (0.9, 0.1, -0.3, 0.2), (100.0, 200.0, 5.0)
    path = write_e57(tmp_path / "sph.e57", [dict(rae=rae, invalid=invalid, rotation=q,
                                                 translation=t)])
    cloud = core.read_points(path, require_normals=False)
    r, az, el = rae[invalid == 0].T
    local = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                             r * np.sin(el)])
    np.testing.assert_allclose(cloud.points, local @ rotation_matrix(q).T + t, rtol=1e-12)
    assert cloud.info["invalid_skipped"] == (invalid != 0).sum()
    assert cloud.info["points_per_scan"] == [int((invalid == 0).sum())]


def test_e57_colour_limits_and_mixed_scans(tmp_path):
    rng = np.random.default_rng(7)
    xyz = rng.normal(size=(100, 3))
    rgb16 = rng.integers(0, 65536, (100, 3))
    path = write_e57(tmp_path / "wide.e57", [dict(xyz=xyz, rgb=rgb16, color_limits=(0, 65535))])
    cloud = core.read_points(path, require_normals=False)
    np.testing.assert_allclose(cloud.colors, attrs.srgb_to_linear(rgb16 / 65535.0), atol=1e-6)
    path = write_e57(tmp_path / "mixed.e57", [dict(xyz=xyz, rgb=rgb16 % 256),
                                              dict(xyz=xyz + 1)])
    cloud = core.read_points(path, require_normals=False)
    assert cloud.colors is None and len(cloud) == 200
    assert "1 of the 2 scans have colour" in cloud.warnings[0]


def test_e57_without_normals_says_to_estimate_them(tmp_path):
    path = write_e57(tmp_path / "plain.e57", [dict(xyz=np.eye(5, 3))])
    with pytest.raises(MissingNormalsError) as err:
        core.read_points(path)
    assert "plain.e57" in str(err.value) and "--estimate-normals" in str(err.value)


def test_e57_out_of_range_colours_are_refused(tmp_path):
    rgb = np.full((20, 3), 100)
    rgb[[3, 11]] = 300  # the prototype allows 0-1000, the scan's colour limits 0-255
    path = write_e57(tmp_path / "hot.e57", [dict(xyz=np.random.default_rng(8).normal(
        size=(20, 3)), rgb=rgb, color_field=(0, 1000))])
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False)
    text = str(err.value)
    assert text.startswith("hot.e57: ") and "2 colour(s)" in text and "4, 12" in text
    assert "--no-colour" in text
    assert core.read_points(path, require_normals=False, attributes=False).colors is None


def _good_e57(tmp_path, name="good.e57", n=2000):
    return write_e57(tmp_path / name, [dict(xyz=np.random.default_rng(9).normal(size=(n, 3)),
                                            intensity=np.ones(n))])


@pytest.mark.parametrize("damage, fragment", [
    (lambda data: data[:len(data) // 2], "truncated"),
    (lambda data: data[:-1024], "truncated"),
    (lambda data: b"not an e57 file " * 200, "E57"),
    (lambda data: data[:3000] + bytes([data[3000] ^ 0x10]) + data[3001:], "checksum"),
    (lambda data: data[:len(data) - 600] + bytes(600), "checksum"),
])
def test_damaged_e57_is_one_sentence(tmp_path, damage, fragment):
    path = _good_e57(tmp_path)
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(InputFileError) as err:
        core.read_points(path, require_normals=False)
    text = str(err.value)
    assert text.startswith("good.e57: ") and fragment in text and "\n" not in text


@pytest.mark.parametrize("count", [b"-1", b"31", b"29", b"0"])
def test_e57_with_a_wrong_record_count(tmp_path, small_chunks, count):
    """A scan whose XML declares another number of points than its binary section holds (the
    fuzzer's case 3854: recordCount -1 beside a scan of 30 made the buffers one point short)
    is one sentence, or, where the count is smaller, reads that many points."""
    xyz = np.random.default_rng(3).normal(size=(30, 3))
    path = write_e57(tmp_path / "count.e57", [dict(xyz=xyz), dict(xyz=xyz + 5)])
    pages = E57Pages.of(path.read_bytes())
    xml = pages.xml.replace(b'recordCount="30"', b'recordCount="' + count + b'"', 1)
    assert xml != pages.xml
    pages.xml = xml
    path.write_bytes(pages.bytes())
    try:
        cloud = core.read_points(path, require_normals=False)
    except InputFileError as err:
        text = str(err)
        assert text.startswith("count.e57: ") and "\n" not in text and "Export it again" in text
    else:  # fewer declared than written: the declared ones, then the second scan
        assert int(count) < 30
        assert len(cloud.points) == int(count) + 30


def test_e57_without_points_or_scans(tmp_path):
    path = write_e57(tmp_path / "empty.e57", [dict(xyz=np.zeros((0, 3)))])
    with pytest.raises(InputFileError, match="empty.e57: holds no points"):
        core.read_points(path, require_normals=False)
    path = write_e57(tmp_path / "none.e57", [])
    with pytest.raises(InputFileError, match="none.e57: holds no points"):
        core.read_points(path, require_normals=False)
    path = write_e57(tmp_path / "bad.e57", [dict(xyz=np.zeros((10, 3)), invalid=np.full(10, 2))])
    with pytest.raises(InputFileError, match="no valid points"):
        core.read_points(path, require_normals=False)


# --------------------------------------------------------------------------------------------
# the command line


def test_cli_reconstructs_a_laz_with_estimated_normals(tmp_path):
    from blender_sdf_recon.core.data import shapes

    p, _ = shapes.sample("sphere", 2000, seed=1)
    scale = 0.0001
    ints = np.round(p / scale).astype(np.int64)
    src = write_las(tmp_path / "sphere.laz", ints, version="1.4", point_format=7,
                    scales=(scale,) * 3, offsets=(512000.0, 4123000.0, 50.0),
                    rgb=np.full((2000, 3), 200), intensity=np.full(2000, 1000))
    out = tmp_path / "out.ply"
    proc = subprocess.run([sys.executable, "-m", "blender_sdf_recon", "reconstruct", str(src),
                           "--estimate-normals", "--resolution", "48", "--out", str(out), "-q"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    mesh = core.read_mesh(out)
    centre = np.array([512000.0, 4123000.0, 50.0])
    radius = np.linalg.norm(mesh.vertices - centre, axis=1)
    assert mesh.num_faces > 500 and abs(np.median(radius) - 1.0) < 0.03
