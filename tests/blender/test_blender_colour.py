"""Colours in Blender (issue 34): a coloured cloud's colour and intensity on the points object,
shown by its display, carried onto the reconstruction (with a material that uses them), drawn
by Render Comparison and written back by the PLY export."""

from __future__ import annotations

import importlib.util
import json
import os

import numpy as np
import pytest

pytestmark = pytest.mark.blender

#: a LAZ file written by the outer process of the version matrix (whose venv has laspy), read
#: here by a Blender whose own venv may not have laspy to write one
GIVEN_LAZ = os.environ.get("SDF_RECON_COLOUR_LAZ")


def sphere_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def colour_at(p: np.ndarray) -> np.ndarray:
    """The known colour field (linear RGB): smooth in position, in (0.05, 0.95)."""
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    return np.clip(0.5 + 0.45 * d, 0.0, 1.0).astype(np.float32)


def intensity_at(p: np.ndarray) -> np.ndarray:
    return np.round(1000.0 * p[:, 2]).astype(np.float32)


def _srgb(linear):
    from blender_sdf_recon.core.cloud.attributes import linear_to_srgb

    return linear_to_srgb(linear)


def write_leica(path, p: np.ndarray):
    """A Leica .pts: a count line, then ``x y z intensity r g b`` (8-bit sRGB)."""
    rgb = np.round(_srgb(colour_at(p)) * 255).astype(int)
    inten = intensity_at(p).astype(int)
    lines = [f"{len(p)}"] + [f"{x:.6f} {y:.6f} {z:.6f} {i} {r} {g} {b}"
                             for (x, y, z), i, (r, g, b) in zip(p, inten, rgb, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_laz(path, p: np.ndarray):
    """A LAZ (point format 7: 16-bit sRGB colour, intensity 0-65535) of ``p``."""
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    rgb = np.round(_srgb(colour_at(p)) * 65535).astype(np.uint16)
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.intensity = (intensity_at(p) + 1000).astype(np.uint16)
    las.write(str(path))
    return path


def coloured_file(kind: str, tmp_path):
    if kind == "pts":
        return write_leica(tmp_path / "ball.pts", sphere_points())
    if GIVEN_LAZ:
        return GIVEN_LAZ
    if importlib.util.find_spec("laspy") is None:
        pytest.skip("laspy is not installed here (it writes the LAZ test file)")
    return write_laz(tmp_path / "ball.laz", sphere_points())


def import_file(bpy, path):
    from pathlib import Path

    assert bpy.ops.sdf_recon.import_pts(filepath=str(path)) == {"FINISHED"}
    return bpy.data.objects[Path(path).stem]


def points_object(bpy, path, exact_normals: bool = True):
    """The points object of a coloured file, made as the importer makes it but with the
    sphere's exact normals (or none): estimating them takes most of a test's time."""
    from blender_sdf_recon import core
    from blender_sdf_recon.blender import pipeline

    cloud = core.read_points(path, require_normals=False)
    if exact_normals:
        cloud.normals = cloud.points / np.linalg.norm(cloud.points, axis=1, keepdims=True)
    return pipeline.make_points_object(path, cloud, estimate_now=False)


def point_colours(obj) -> np.ndarray:
    attr = obj.data.color_attributes["Color"]
    buf = np.empty(4 * len(obj.data.vertices), dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)


def vertex_positions(obj) -> np.ndarray:
    buf = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def evaluated_cloud(bpy, obj) -> dict:
    """What the point cloud the display modifier makes of ``obj`` holds: its point count,
    attribute names and material (name, and whether an Attribute node reads "Color" into
    its shader), read while the depsgraph instance is alive (an instance's object is valid
    only during the iteration: kept beyond it, bpy 4.5 crashed on its materials)."""
    dg = bpy.context.evaluated_depsgraph_get()
    for inst in dg.object_instances:
        if inst.object.type == "POINTCLOUD" and inst.object.original == obj:
            data = inst.object.data
            mat = data.materials[0]
            reads = any(n.bl_idname == "ShaderNodeAttribute" and n.attribute_name == "Color"
                        and n.outputs["Color"].is_linked for n in mat.node_tree.nodes)
            return {"points": len(data.points), "attributes": set(data.attributes.keys()),
                    "material": mat.name, "reads_colour": reads}
    raise AssertionError(f"no point cloud made of {obj.name}")


@pytest.mark.parametrize("kind", ["pts", "laz"])
def test_a_coloured_cloud_imports_with_its_colour_and_intensity(bpy_clean, tmp_path, kind):
    bpy = bpy_clean
    from blender_sdf_recon import core

    path = coloured_file(kind, tmp_path)
    # the operator once (the file has no normals: they are estimated), the plain function
    # for the other format
    obj = import_file(bpy, path) if kind == "pts" else points_object(bpy, path)
    cloud = core.read_points(path, require_normals=False)
    mesh = obj.data
    attr = mesh.color_attributes["Color"]
    assert (attr.data_type, attr.domain) == ("FLOAT_COLOR", "POINT")
    assert mesh.color_attributes.active_color_name == "Color"
    assert mesh.color_attributes[mesh.color_attributes.render_color_index].name == "Color"
    rgba = point_colours(obj)
    # the decoded (linear) colours, unchanged: Blender's float colours are linear too
    np.testing.assert_allclose(rgba[:, :3], cloud.attributes["color"], atol=1e-6)
    np.testing.assert_array_equal(rgba[:, 3], 1.0)
    # and they are the colours the file was written with, to 8-bit sRGB quantisation
    assert np.abs(rgba[:, :3] - colour_at(vertex_positions(obj))).max() < 0.01
    inten = np.empty(len(mesh.vertices), dtype=np.float32)
    mesh.attributes["intensity"].data.foreach_get("value", inten)
    np.testing.assert_array_equal(inten, cloud.attributes["intensity"])
    # the display draws the points with the material that reads the colour attribute, and
    # the cloud it makes carries that attribute
    from blender_sdf_recon.blender import compat, display

    mod = obj.modifiers[display.MODIFIER_NAME]
    show = display._input_items(mod.node_group)["Show Colours"].identifier
    assert compat.get_modifier_input(mod, show)
    shown = evaluated_cloud(bpy, obj)
    assert shown["points"] == len(cloud.points)
    assert "Color" in shown["attributes"]
    assert shown["material"] == display.COLOR_MATERIAL_NAME and shown["reads_colour"]


def test_a_cloud_without_colours_looks_as_before(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon.blender import display

    p = sphere_points(300)
    path = tmp_path / "plain.pts"
    path.write_text("".join(f"{x} {y} {z} {x} {y} {z}\n" for x, y, z in p))
    obj = import_file(bpy, path)
    assert "Color" not in obj.data.attributes and "intensity" not in obj.data.attributes
    assert evaluated_cloud(bpy, obj)["material"] == display.MATERIAL_NAME


def _reconstruct(bpy, obj, colour=True, normals="given"):
    from blender_sdf_recon import core
    from blender_sdf_recon.blender import pipeline

    settings = core.ReconstructionSettings(method="tangent", resolution=48, normals=normals,
                                           colour=colour)
    result_obj, _ = pipeline.reconstruct_object(obj, settings)
    return result_obj


def _base_colour_source(mat):
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    links = bsdf.inputs["Base Color"].links
    return links[0].from_node if links else None


@pytest.mark.parametrize("kind", ["pts", "laz"])
def test_the_reconstruction_carries_the_colours(bpy_clean, tmp_path, kind):
    bpy = bpy_clean
    from blender_sdf_recon.blender import pipeline

    # points without normals, estimated by the reconstruction (--normals estimate), once
    estimate = kind == "pts"
    obj = points_object(bpy, coloured_file(kind, tmp_path), exact_normals=not estimate)
    result = _reconstruct(bpy, obj, normals="estimate" if estimate else "given")
    mesh = result.data
    attr = mesh.color_attributes["Color"]
    assert (attr.data_type, attr.domain) == ("FLOAT_COLOR", "POINT")
    assert mesh.color_attributes.active_color_name == "Color"
    assert mesh.color_attributes[mesh.color_attributes.render_color_index].name == "Color"
    rgba = point_colours(result)
    assert len(rgba) == len(mesh.vertices) > 500
    error = np.abs(rgba[:, :3] - colour_at(vertex_positions(result)))
    assert error.mean() < 0.02 and np.percentile(error, 99) < 0.08, error.mean()
    inten = np.empty(len(mesh.vertices), dtype=np.float32)
    mesh.attributes["intensity"].data.foreach_get("value", inten)
    offset = 1000.0 if kind == "laz" else 0.0
    z = vertex_positions(result)[:, 2] / np.linalg.norm(vertex_positions(result), axis=1)
    assert np.abs(inten - offset - 1000.0 * z).mean() < 40.0
    # a material whose Base Color is the colour attribute, so it shows in material preview
    # and renders
    mat = mesh.materials[0]
    source = _base_colour_source(mat)
    assert source is not None and source.bl_idname == "ShaderNodeVertexColor"
    assert source.layer_name == "Color"
    record = pipeline.result_record(result)
    assert pipeline.carried_attributes(record) == ["color", "intensity"]
    assert json.loads(result["sdf_recon"])["settings"]["colour"] is True


def test_colour_off_gives_todays_grey_mesh(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon.blender import pipeline

    obj = points_object(bpy, coloured_file("pts", tmp_path))
    result = _reconstruct(bpy, obj, colour=False)
    assert "Color" not in result.data.attributes and "intensity" not in result.data.attributes
    assert len(result.data.materials) == 0
    assert pipeline.carried_attributes(pipeline.result_record(result)) == []


def test_render_comparison_draws_the_colours_unless_told_not_to(bpy_clean, tmp_path):
    bpy = bpy_clean
    from PIL import Image

    from blender_sdf_recon.blender import figure

    obj = points_object(bpy, coloured_file("pts", tmp_path))
    result = _reconstruct(bpy, obj)
    images = {}
    for colours in (True, False):
        out = figure.figure_from_objects([obj], [result], tmp_path / f"fig_{colours}.png",
                                         cell_size=96, colours=colours)
        png = np.asarray(Image.open(out.png).convert("RGB"), dtype=np.float64)
        images[colours] = [png[y0:y1, x0:x1] for x0, y0, x1, y1 in out.boxes[0]]
    for with_colour, without in zip(images[True], images[False], strict=True):
        drawn = (without < 250).any(axis=2)  # not the white background
        assert drawn.mean() > 0.05
        assert np.abs(with_colour - without)[drawn].mean() > 8.0
    # the camera looks from +x, -y, +z: the colour field there is red and blue, not green,
    # while the plain result material is a bluish grey
    r_minus_g = [cell[..., 0][(cell < 250).any(axis=2)].mean()
                 - cell[..., 1][(cell < 250).any(axis=2)].mean() for cell in
                 (images[True][1], images[False][1])]
    assert r_minus_g[0] > 30 > r_minus_g[1], r_minus_g


def test_export_writes_the_colours_to_ply(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon import core
    from blender_sdf_recon.blender import pipeline

    path = coloured_file("pts", tmp_path)
    obj = points_object(bpy, path)
    out = tmp_path / "back.ply"
    assert pipeline.export_points(obj, out) == 2000
    back = core.read_points(out)
    given = core.read_points(path, require_normals=False)
    # 8-bit sRGB on both sides: the same bytes, so the same decoded values
    np.testing.assert_allclose(back.attributes["color"], given.attributes["color"], atol=1e-6)
    np.testing.assert_array_equal(back.attributes["intensity"], given.attributes["intensity"])


def test_a_new_mesh_for_a_coloured_result_keeps_its_colours(bpy_clean, tmp_path):
    """Re-mesh swaps in a mesh without attributes of its own: the colours come along."""
    bpy = bpy_clean
    from blender_sdf_recon import core
    from blender_sdf_recon.blender import pipeline
    from blender_sdf_recon.core.meshing.mesh import icosphere

    obj = points_object(bpy, coloured_file("pts", tmp_path))
    result = _reconstruct(bpy, obj)
    ball = icosphere(3)
    pipeline.replace_mesh(result, core.Mesh(ball.vertices, ball.faces))
    rgba = point_colours(result)
    assert len(rgba) == ball.num_vertices
    assert np.abs(rgba[:, :3] - colour_at(ball.vertices)).mean() < 0.03
    assert _base_colour_source(result.data.materials[0]).layer_name == "Color"
