"""Parsing rules and error messages of the point and mesh readers (core, no bpy)."""

import numpy as np
import pytest
from conftest import write_text

from blender_sdf_recon import core
from blender_sdf_recon.core.errors import InputFileError, MissingNormalsError
from blender_sdf_recon.core.io import pointio

GOOD = """# a comment line
0 0 0  0 0 1
1 0 0  1 0 0

0 1 0\t0 1 0   # trailing comment
0 0 1  0 0 2
1 1 1  1 1 1"""


def test_parses_whitespace_comments_blank_lines_and_no_trailing_newline(tmp_path):
    cloud = core.read_points(write_text(tmp_path, "a.pts", GOOD))
    assert cloud.points.shape == (5, 3)
    np.testing.assert_allclose(cloud.points[1], [1, 0, 0])
    # normals come back normalised
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    np.testing.assert_allclose(cloud.normals[3], [0, 0, 1])


def test_crlf_and_trailing_newline(tmp_path):
    cloud = core.read_points(write_text(tmp_path, "crlf.pts", GOOD + "\n", newline="\r\n"))
    assert len(cloud) == 5


def test_shared_file_with_two_spaces_and_no_final_newline(shared_data):
    path = shared_data("bunny-1000.pts")
    assert not path.read_bytes().endswith(b"\n")
    cloud = core.read_points(path)
    assert len(cloud) == 1002


def _error(tmp_path, text, name="bad.pts", cls=InputFileError):
    with pytest.raises(cls) as info:
        core.read_points(write_text(tmp_path, name, text))
    return info.value


def test_empty_file(tmp_path):
    err = _error(tmp_path, "")
    assert "no points" in str(err) and "bad.pts" in str(err)


def test_only_comments(tmp_path):
    assert "no points" in str(_error(tmp_path, "# nothing\n\n# here\n"))


def test_three_columns_says_no_normals_and_how_to_fix(tmp_path):
    err = _error(tmp_path, "0 0 0\n1 0 0\n0 1 0\n0 0 1\n", cls=MissingNormalsError)
    assert "no normals" in str(err)
    assert "estimate" in str(err).lower()
    assert err.line == 1


@pytest.mark.parametrize("columns", [4, 5, 7, 8])
def test_wrong_column_counts(tmp_path, columns):
    row = " ".join(["1"] * columns)
    err = _error(tmp_path, "\n".join([row] * 5))
    assert f"{columns} number" in str(err)
    assert "x y z nx ny nz" in str(err)


def test_mixed_columns_names_the_line(tmp_path):
    text = "0 0 0 0 0 1\n1 0 0 1 0 0\n# c\n0 1 0 0 1\n0 0 1 0 0 1\n"
    err = _error(tmp_path, text)
    assert err.line == 4 and "line 4" in str(err) and "5 numbers" in str(err)


def test_non_numeric_token_names_line_and_token(tmp_path):
    text = "0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 abc 0 1 0\n0 0 1 0 0 1\n"
    err = _error(tmp_path, text)
    assert err.line == 3 and "'abc'" in str(err) and "column 3" in str(err)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nan_and_inf_name_the_line(tmp_path, bad):
    text = f"0 0 0 0 0 1\n\n1 0 0 1 0 0\n0 1 0 0 {bad} 0\n0 0 1 0 0 1\n1 1 1 1 0 0\n"
    err = _error(tmp_path, text)
    assert "NaN or infinite" in str(err) and "lines 4" in str(err) and err.line == 4


def test_zero_length_normals_count_and_lines(tmp_path):
    text = "0 0 0 0 0 0\n1 0 0 1 0 0\n0 1 0 0 0 0\n0 0 1 0 0 1\n1 1 1 1 0 0\n"
    err = _error(tmp_path, text)
    assert "2 normal(s) have zero length" in str(err) and "lines 1, 3" in str(err)


def test_fewer_than_four_points(tmp_path):
    err = _error(tmp_path, "0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 0 0 1 0\n")
    assert "only 3 point" in str(err) and "at least 4" in str(err)


def test_missing_path_and_directory(tmp_path):
    with pytest.raises(InputFileError, match="file not found"):
        core.read_points(tmp_path / "nope.pts")
    folder = tmp_path / "folder.pts"
    folder.mkdir()
    with pytest.raises(InputFileError, match="is a folder"):
        core.read_points(folder)


def test_leica_pts_is_recognised_as_having_no_normals(tmp_path):
    text = "4\n0 0 0 -120 10 20 30\n1 0 0 -121 10 20 30\n0 1 0 -119 10 20 30\n0 0 1 -90 1 2 3\n"
    err = _error(tmp_path, text)
    assert "Leica" in str(err) and "no normals" in str(err) and err.line == 1


def test_binary_garbage_is_refused(tmp_path):
    path = tmp_path / "bin.pts"
    path.write_bytes(b"\x00\x01\x02" * 100)
    with pytest.raises(InputFileError, match="binary"):
        core.read_points(path)


def test_unsupported_extension(tmp_path):
    with pytest.raises(InputFileError, match="unsupported"):
        core.read_points(write_text(tmp_path, "a.csv", GOOD))


def test_round_trip_text(tmp_path, sphere_cloud):
    p, n = sphere_cloud
    path = tmp_path / "out.pts"
    core.write_points_text(path, p, n)
    back = core.read_points(path)
    np.testing.assert_allclose(back.points, p, atol=1e-8)
    np.testing.assert_allclose(back.normals, n, atol=1e-8)


def test_million_points_parse(tmp_path):
    """The fast path handles a large file (timing is a benchmark's job, not this test's)."""
    rng = np.random.default_rng(1)
    p = rng.random((200_000, 3))
    n = rng.normal(size=(200_000, 3))
    path = tmp_path / "big.pts"
    core.write_points_text(path, p, n)
    back = core.read_points(path)
    assert back.points.shape == (200_000, 3)


def test_mesh_round_trip_ply_and_obj(tmp_path):
    from blender_sdf_recon.core.data import shapes

    mesh = shapes.reference_mesh("sphere", resolution=32)
    for suffix in (".ply", ".obj"):
        path = tmp_path / f"m{suffix}"
        core.write_mesh(path, mesh)
        back = core.read_mesh(path)
        assert back.num_faces == mesh.num_faces
        np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-5)
        np.testing.assert_array_equal(back.faces, mesh.faces)


def test_reads_ground_truth_ply(shared_data):
    mesh = core.read_mesh(shared_data("bunny_gt.ply"))
    assert mesh.num_faces == 69451 and mesh.num_vertices == 34834


def test_validate_cloud_without_path_mentions_points():
    p = np.zeros((5, 3))
    p[:, 0] = np.arange(5)
    n = np.ones((5, 3))
    n[2] = 0
    with pytest.raises(InputFileError, match="point"):
        pointio.validate_cloud(p, n)
