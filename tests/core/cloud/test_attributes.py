"""Colour and intensity end to end in the core: read from PLY and Leica .pts in their common
spellings and types, kept through cleaning (merged duplicates average in linear colour),
carried onto the mesh of every method by the nearest points, written to PLY and OBJ, and
refused with the project's one-line error when out of range or of the wrong length."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from blender_sdf_recon import core
from blender_sdf_recon.core.cloud import attributes as attrs
from blender_sdf_recon.core.cloud import clean
from blender_sdf_recon.core.errors import InputFileError


def sphere(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def colour_of(p: np.ndarray) -> np.ndarray:
    """A smooth linear colour of position (the truth the mesh's colours are scored on)."""
    return np.clip(0.5 + 0.45 * np.stack([p[:, 0], np.sin(2 * p[:, 1]), p[:, 2] ** 2 - 0.3],
                                         axis=1), 0, 1).astype(np.float32)


def write_ply(path, points, normals, colours=None, colour_type="uchar",
              names=("red", "green", "blue"), intensity=None, ascii=False):
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4"),
              ("nz", "<f4")]
    np_type = {"uchar": "u1", "ushort": "<u2", "float": "<f4"}[colour_type]
    if colours is not None:
        fields += [(n, np_type) for n in names]
    if intensity is not None:
        fields += [("scalar_Intensity", "<f4")]
    rec = np.empty(len(points), dtype=fields)
    for i, a in enumerate("xyz"):
        rec[a] = points[:, i]
        rec["n" + a] = normals[:, i]
    if colours is not None:
        for i, n in enumerate(names):
            rec[n] = colours[:, i]
    if intensity is not None:
        rec["scalar_Intensity"] = intensity
    ply = {"<f8": "double", "<f4": "float", "u1": "uchar", "<u2": "ushort"}
    head = ["ply", "format " + ("ascii" if ascii else "binary_little_endian") + " 1.0",
            f"element vertex {len(points)}"]
    head += [f"property {ply[t]} {n}" for n, t in fields] + ["end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        if ascii:
            np.savetxt(fh, np.column_stack([rec[n].astype(float) for n, _ in fields]),
                       fmt="%.10g")
        else:
            fh.write(rec.tobytes())


def test_srgb_curve_round_trips_and_matches_known_values():
    v = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.allclose(attrs.linear_to_srgb(attrs.srgb_to_linear(v)), v, atol=1e-5)
    assert attrs.srgb_to_linear(np.float32(0.5)) == pytest.approx(0.21404, abs=1e-4)
    eight = np.arange(256) / 255.0
    assert np.array_equal(attrs.to_srgb8(attrs.srgb_to_linear(eight)), np.arange(256))


@pytest.mark.parametrize("colour_type,names,scale", [
    ("uchar", ("red", "green", "blue"), 255), ("ushort", ("red", "green", "blue"), 65535),
    ("float", ("r", "g", "b"), 1.0), ("uchar", ("diffuse_red", "diffuse_green", "diffuse_blue"),
                                      255)])
def test_ply_colours_of_every_common_spelling_and_type(tmp_path, colour_type, names, scale):
    p, n = sphere(200)
    srgb = np.random.default_rng(1).uniform(0, 1, (200, 3))
    stored = np.round(srgb * scale) if scale > 1 else srgb.astype(np.float32)
    if colour_type == "ushort":  # true 16-bit values, not 8-bit ones in a wide field
        stored[0] = [65535, 300, 12]
    write_ply(tmp_path / "c.ply", p, n, stored, colour_type, names,
              intensity=np.arange(200, dtype=np.float32))
    cloud = core.read_points(tmp_path / "c.ply")
    want = attrs.srgb_to_linear(stored / scale)
    assert cloud.colors.dtype == np.float32 and cloud.colors.shape == (200, 3)
    assert np.allclose(cloud.colors, want, atol=1e-6)
    assert np.array_equal(cloud.intensity, np.arange(200, dtype=np.float32))
    assert not core.read_points(tmp_path / "c.ply", attributes=False).attributes


def test_ascii_ply_colour_out_of_range_names_the_line(tmp_path):
    p, n = sphere(50)
    c = np.full((50, 3), 0.5, dtype=np.float32)
    c[7, 1] = 3.7
    write_ply(tmp_path / "bad.ply", p, n, c, "float", ascii=True)
    with pytest.raises(InputFileError) as e:
        core.read_points(tmp_path / "bad.ply")
    text = str(e.value)
    assert "bad.ply" in text and "outside 0 to 1" in text and "--no-colour" in text
    assert "line 21" in text  # 13 header lines, then vertex 7 (0-based) on line 21


def test_leica_pts_with_intensity_and_rgb(tmp_path):
    p, _ = sphere(300)
    rgb = np.random.default_rng(2).integers(0, 256, (300, 3))
    inten = np.random.default_rng(3).integers(-2048, 2048, 300)
    with open(tmp_path / "scan.pts", "w") as fh:
        fh.write("300\n")
        for q, i, c in zip(p, inten, rgb, strict=True):
            fh.write(f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {i} {c[0]} {c[1]} {c[2]}\n")
    cloud = core.read_points(tmp_path / "scan.pts", require_normals=False)
    assert np.allclose(cloud.colors, attrs.srgb_to_linear(rgb / 255.0), atol=1e-6)
    assert np.array_equal(cloud.intensity, inten.astype(np.float32))
    rgb[4, 2] = 300
    with open(tmp_path / "bad.pts", "w") as fh:
        fh.write("300\n")
        for q, i, c in zip(p, inten, rgb, strict=True):
            fh.write(f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {i} {c[0]} {c[1]} {c[2]}\n")
    with pytest.raises(InputFileError, match=r"bad\.pts.*line 6"):
        core.read_points(tmp_path / "bad.pts", require_normals=False)


def test_duplicates_average_their_colour_in_linear_space():
    p, n = sphere(500)
    red, green = np.array([1, 0, 0], np.float32), np.array([0, 1, 0], np.float32)
    colours = np.full((500, 3), 0.2, dtype=np.float32)
    pts = np.vstack([p, p[:1]])  # point 0 twice: once red, once green
    nrm = np.vstack([n, n[:1]])
    colours = np.vstack([colours, green])
    colours[0] = red
    cleaned = clean.clean(pts, nrm, True, attributes={"color": colours})
    assert cleaned.report["duplicates"] == 1 and len(cleaned.attributes["color"]) == 500
    assert np.allclose(cleaned.attributes["color"][0], [0.5, 0.5, 0])  # linear mix
    assert np.allclose(cleaned.attributes["color"][1:], 0.2)


def test_outliers_lose_their_colour_with_them():
    p, n = sphere(1000)
    pts = np.vstack([p, [[40.0, 40.0, 40.0]]])
    nrm = np.vstack([n, [[1.0, 0, 0]]])
    inten = np.arange(1001, dtype=np.float32)
    cleaned = clean.clean(pts, nrm, True, attributes={"intensity": inten})
    assert cleaned.report["outliers"] + cleaned.report["detached"] == 1
    assert np.array_equal(cleaned.attributes["intensity"], inten[:1000])


@pytest.mark.parametrize("method", ["tangent", "poisson"])
def test_mesh_colour_follows_the_points_colour(method):
    p, n = sphere(4000)
    truth = colour_of(p)
    settings = core.ReconstructionSettings(method=method, resolution=48)
    result = core.reconstruct(p + [5e5, 4e6, 10.0], n, settings,
                              attributes={"color": truth, "intensity": p[:, 2] * 100})
    mesh = result.mesh
    got = mesh.attributes["color"]
    assert got.shape == (mesh.num_vertices, 3) and got.dtype == np.float32
    local = mesh.vertices - [5e5, 4e6, 10.0]
    want = colour_of(local / np.linalg.norm(local, axis=1, keepdims=True))
    error = np.abs(got - want).mean()
    assert error < 0.02, error  # the colour range is ~0.9: a mismatch would be ~0.3
    inten = mesh.attributes["intensity"]
    assert np.abs(inten - 100 * local[:, 2] / np.linalg.norm(local, axis=1)).mean() < 3.0
    assert result.stats["attributes"]["carried"] == ["color", "intensity"]
    off = core.reconstruct(p, n, core.ReconstructionSettings(method=method, resolution=48,
                                                             colour=False),
                           attributes={"color": truth})
    assert off.mesh.attributes == {} and off.stats["attributes"]["dropped"] == ["color"]


def test_attribute_of_the_wrong_length_or_range_is_refused():
    p, n = sphere(100)
    with pytest.raises(InputFileError, match="99 values for 100 points"):
        core.reconstruct(p, n, attributes={"color": np.zeros((99, 3))})
    with pytest.raises(InputFileError, match="must lie in 0 to 1"):
        core.reconstruct(p, n, attributes={"color": np.full((100, 3), 2.0)})


def test_ply_and_obj_keep_the_mesh_colours(tmp_path):
    p, n = sphere(2000)
    result = core.reconstruct(p, n, core.ReconstructionSettings(resolution=32),
                              attributes={"color": colour_of(p), "intensity": p[:, 0]})
    core.write_mesh(tmp_path / "m.ply", result.mesh)
    back = core.read_points(tmp_path / "m.ply", require_normals=False)
    assert np.allclose(back.points, result.mesh.vertices)
    srgb8 = attrs.to_srgb8(result.mesh.attributes["color"])
    assert np.allclose(back.colors, attrs.srgb_to_linear(srgb8 / 255.0), atol=1e-6)
    assert np.allclose(back.intensity, result.mesh.attributes["intensity"])
    core.write_mesh(tmp_path / "m.obj", result.mesh)
    first = next(line for line in (tmp_path / "m.obj").read_text().splitlines()
                 if line.startswith("v "))
    rgb = np.array(first.split()[4:7], dtype=float)
    want = attrs.linear_to_srgb(result.mesh.attributes["color"][0])
    assert len(first.split()) == 7 and np.allclose(rgb, want, atol=1e-4)
    core.write_mesh(tmp_path / "grey.ply", result.mesh, attributes=False)
    assert not core.read_points(tmp_path / "grey.ply", require_normals=False).attributes


def test_cli_carries_colour_and_no_colour_turns_it_off(tmp_path):
    p, n = sphere(2000)
    write_ply(tmp_path / "c.ply", p, n, np.round(attrs.linear_to_srgb(colour_of(p)) * 255))
    env_cmd = [sys.executable, "-m", "blender_sdf_recon", "reconstruct", str(tmp_path / "c.ply"),
               "--resolution", "32", "-q"]
    run = subprocess.run(env_cmd + ["--out", str(tmp_path / "o.ply")], capture_output=True,
                         text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "attributes: color carried onto the mesh" in run.stdout
    assert core.read_points(tmp_path / "o.ply", require_normals=False).colors is not None
    run = subprocess.run(env_cmd + ["--out", str(tmp_path / "g.ply"), "--no-colour", "--json"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["attributes"]["carried"] == []
    assert not core.read_points(tmp_path / "g.ply", require_normals=False).attributes
