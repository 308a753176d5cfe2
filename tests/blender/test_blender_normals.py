"""Issue 6 in Blender: clouds without (trustworthy) normals, PLY/XYZ import, Poisson, any mesh."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def normals_of(obj):
    buf = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.attributes["normal"].data.foreach_get("vector", buf)
    return buf.reshape(-1, 3)


@pytest.mark.slow
def test_three_column_import_estimates_normals_and_says_so(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon import core
    from blender_sdf_recon.core.data import shapes

    p, truth = shapes.sample("sphere", 2000, seed=6)
    path = tmp_path / "bare.xyz"
    core.write_points_text(path, p, None)
    assert bpy.ops.sdf_recon.import_pts(filepath=str(path)) == {"FINISHED"}
    obj = bpy.data.objects["bare"]
    assert obj.get("sdf_recon_estimated_normals")
    n = normals_of(obj)
    assert np.einsum("ij,ij->i", n, truth).min() > np.cos(np.radians(5))
    # with the option off the file is refused and the scene stays as it was
    before = sorted(o.name for o in bpy.data.objects)
    with pytest.raises(RuntimeError, match="no normals"):
        bpy.ops.sdf_recon.import_pts(filepath=str(path), estimate_normals=False)
    assert sorted(o.name for o in bpy.data.objects) == before


def test_ply_import_and_export(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon import core
    from blender_sdf_recon.core.data import shapes

    p, n = shapes.sample("torus", 700, seed=2)
    src = tmp_path / "scan.ply"
    core.write_points_ply(src, p, n, binary=True)
    bpy.ops.sdf_recon.import_pts(filepath=str(src))
    obj = bpy.data.objects["scan"]
    np.testing.assert_allclose(normals_of(obj), n, atol=1e-5)
    bpy.context.view_layer.objects.active = obj
    out = tmp_path / "back.ply"
    bpy.ops.sdf_recon.export_pts(filepath=str(out))
    back = core.read_points(out)
    np.testing.assert_allclose(back.points, p, atol=1e-5)


def test_repair_operator_flips_the_wrong_ones_back(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects
    from blender_sdf_recon.core.data import shapes

    p, n = shapes.sample("rounded_box", 2000, seed=3)
    rng = np.random.default_rng(4)
    flip = rng.random(len(p)) < 0.1
    bad = n.copy()
    bad[flip] *= -1
    obj = objects.create_points_object("box", p, bad)
    bpy.context.scene.sdf_recon.points_object = obj
    assert bpy.ops.sdf_recon.repair_normals() == {"FINISHED"}
    fixed = normals_of(obj)
    assert (np.einsum("ij,ij->i", fixed, n) > 0).mean() >= 0.99
    assert "flipped" in obj["sdf_recon_normals"]


def bare_vertex_object(bpy, name, points):
    """A plain mesh of loose vertices: no normal attribute, no display modifier."""
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(points))
    me.vertices.foreach_set("co", points.astype(np.float32).ravel())
    obj = bpy.data.objects.new(name, me)
    bpy.context.collection.objects.link(obj)
    return obj


@pytest.mark.slow
def test_estimate_operator_on_a_bare_vertex_mesh(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.core.data import shapes

    p, truth = shapes.sample("sphere", 2000, seed=6)
    obj = bare_vertex_object(bpy, "verts", p)
    bpy.context.scene.sdf_recon.points_object = obj
    assert bpy.ops.sdf_recon.estimate_normals() == {"FINISHED"}
    assert np.einsum("ij,ij->i", normals_of(obj), truth).min() > np.cos(np.radians(5))


def test_reconstruct_any_mesh_object_with_poisson(bpy_clean):
    """A broken scan mesh (here a UV sphere with a hole) rebuilt as a closed surface from its
    vertices and vertex normals, in place."""
    bpy = bpy_clean
    bpy.ops.mesh.primitive_uv_sphere_add(radius=2.0, segments=48, ring_count=24,
                                         location=(1.0, 0.0, 0.0))
    scan = bpy.context.active_object
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(scan.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.faces[i] for i in range(40)], context="FACES_ONLY")
    bm.to_mesh(scan.data)
    bm.free()
    assert len(scan.data.polygons) == 48 * 24 - 40
    st = bpy.context.scene.sdf_recon
    st.points_object, st.method, st.resolution = scan, "poisson", 64
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.data.objects[f"{scan.name}_poisson"]
    assert np.allclose(np.array(result.matrix_world), np.array(scan.matrix_world))
    verts = np.array([v.co for v in result.data.vertices])
    radius = np.linalg.norm(verts, axis=1)
    assert abs(radius.mean() - 2.0) < 0.03


@pytest.mark.slow
def test_reconstruct_with_estimate_mode_from_the_panel(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.core.data import shapes

    p, _ = shapes.sample("torus", 1500, seed=6)
    obj = bare_vertex_object(bpy, "ring", p)
    st = bpy.context.scene.sdf_recon
    st.points_object, st.method, st.normals, st.resolution = obj, "poisson", "estimate", 64
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    assert "ring_poisson" in bpy.data.objects
