"""The add-on inside Blender (bpy module): operators, objects, errors that leave the scene alone."""

import threading

import numpy as np
import pytest
from conftest import write_text

pytestmark = pytest.mark.blender

BAD_FILES = {
    "empty": ("", "no points"),
    "three_columns": ("0 0 0\n1 0 0\n0 1 0\n0 0 1\n", "no normals"),
    "four_columns": ("0 0 0 1\n1 0 0 1\n0 1 0 1\n0 0 1 1\n", "4 numbers"),
    "five_columns": ("0 0 0 1 1\n" * 5, "5 number"),
    "seven_columns": ("0 0 0 1 1 1 1\n" * 5, "7 number"),
    "token": ("0 0 0 0 0 1\n1 0 0 1 0 0\n0 x 0 0 1 0\n0 0 1 0 0 1\n", "line 3"),
    "nan": ("0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 0 nan 1 0\n0 0 1 0 0 1\n", "NaN"),
    "inf": ("0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 0 0 1 0\n0 0 inf 0 0 1\n", "line 4"),
    "zero_normal": ("0 0 0 0 0 0\n1 0 0 1 0 0\n0 1 0 0 1 0\n0 0 1 0 0 1\n", "zero length"),
    "three_points": ("0 0 0 0 0 1\n1 0 0 1 0 0\n0 1 0 0 1 0\n", "at least 4"),
    "leica": ("4\n0 0 0 -1 1 2 3\n1 0 0 -1 1 2 3\n0 1 0 -1 1 2 3\n0 0 1 -1 1 2 3\n", "Leica"),
}


def snapshot(bpy):
    return (sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes),
            {o.name: len(o.data.vertices) for o in bpy.data.objects if o.type == "MESH"})


def evaluated_point_count(bpy, obj) -> int:
    """Points in the point cloud ``obj``'s modifiers make (the depsgraph lists it as an
    instance in every Blender from 4.2 on; ``evaluated_geometry()`` exists only from 4.3)."""
    dg = bpy.context.evaluated_depsgraph_get()
    return sum(len(inst.object.data.points) for inst in dg.object_instances
               if inst.object.type == "POINTCLOUD" and inst.object.original == obj)


def import_bunny(bpy, shared_data, name="bunny-1000.pts"):
    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data(name)))
    return bpy.data.objects[name[:-4]]


def test_import_makes_a_visible_point_object(bpy_clean, shared_data):
    bpy = bpy_clean
    obj = import_bunny(bpy, shared_data)
    me = obj.data
    assert len(me.vertices) == 1002 and len(me.edges) == 0 and len(me.polygons) == 0
    attr = me.attributes["normal"]
    assert attr.data_type == "FLOAT_VECTOR" and attr.domain == "POINT"
    buf = np.empty(3 * len(me.vertices), dtype=np.float32)
    attr.data.foreach_get("vector", buf)
    np.testing.assert_allclose(np.linalg.norm(buf.reshape(-1, 3), axis=1), 1.0, atol=1e-5)
    # loose vertices are not drawn in object mode: the display modifier turns them into points
    assert obj.modifiers["SDF Recon Display"].type == "NODES"
    assert evaluated_point_count(bpy, obj) == 1002
    assert bpy.context.scene.sdf_recon.points_object == obj


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_files_are_refused_and_the_scene_is_unchanged(bpy_clean, tmp_path, case):
    bpy = bpy_clean
    bpy.ops.mesh.primitive_cube_add()
    before = snapshot(bpy)
    text, fragment = BAD_FILES[case]
    path = write_text(tmp_path, f"{case}.pts", text)
    # estimate_normals=False: a file without normals is refused too (by default it would get
    # estimated normals, see test_blender_normals.py)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.sdf_recon.import_pts(filepath=str(path), estimate_normals=False)
    assert fragment in str(info.value) and f"{case}.pts" in str(info.value)
    assert snapshot(bpy) == before


@pytest.mark.parametrize("content, fragment", [
    ("1 1 1 0 0 1\n" * 6, "same position"),
    ("0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n1 1 0 0 0 1\n", "one plane"),
])
def test_degenerate_clouds_import_but_reconstruct_refuses(bpy_clean, tmp_path, content,
                                                          fragment):
    bpy = bpy_clean
    bpy.ops.sdf_recon.import_pts(filepath=str(write_text(tmp_path, "flat.pts", content)))
    before = snapshot(bpy)
    bpy.context.scene.sdf_recon.points_object = bpy.data.objects["flat"]
    with pytest.raises(RuntimeError, match=fragment):
        bpy.ops.sdf_recon.reconstruct()
    assert snapshot(bpy) == before


@pytest.mark.parametrize("kind", ["missing", "directory"])
def test_bad_paths_are_refused(bpy_clean, tmp_path, kind):
    bpy = bpy_clean
    before = snapshot(bpy)
    path = tmp_path / "nothing.pts"
    if kind == "directory":
        path.mkdir()
    with pytest.raises(RuntimeError, match="not found" if kind == "missing" else "folder"):
        bpy.ops.sdf_recon.import_pts(filepath=str(path))
    assert snapshot(bpy) == before


def test_reconstruct_places_the_result_where_the_points_are(bpy_clean, shared_data):
    bpy = bpy_clean
    from blender_sdf_recon import core

    obj = import_bunny(bpy, shared_data)
    obj.location = (1.0, -2.0, 0.5)
    obj.rotation_euler = (0.3, 0.2, 1.1)
    obj.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    points_before = np.empty(3 * 1002, dtype=np.float32)
    obj.data.vertices.foreach_get("co", points_before)
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.data.objects["bunny-1000_tangent"]
    assert np.allclose(np.array(result.matrix_world), np.array(obj.matrix_world))
    assert all(p.use_smooth for p in result.data.polygons[:100])
    assert len(result.data.polygons) > 10_000
    # the points object is untouched
    after = np.empty_like(points_before)
    obj.data.vertices.foreach_get("co", after)
    np.testing.assert_array_equal(points_before, after)
    assert len(obj.data.polygons) == 0
    # the mesh is the core reconstruction of the local points, placed by the object's matrix
    cloud = core.read_points(shared_data("bunny-1000.pts"))
    expected = core.reconstruct(cloud.points, cloud.normals, core.ReconstructionSettings()).mesh
    got = np.empty(3 * len(result.data.vertices), dtype=np.float32)
    result.data.vertices.foreach_get("co", got)
    np.testing.assert_allclose(got.reshape(-1, 3), expected.vertices, atol=1e-5)
    record = result["sdf_recon"]
    assert '"method": "tangent"' in record and '"source_object": "bunny-1000"' in record


def test_reconstruct_result_has_outward_normals(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects
    from blender_sdf_recon.core.data import shapes

    p, n = shapes.sample("sphere", 3000, seed=1)
    src = objects.create_points_object("ball", p, n)
    bpy.context.scene.sdf_recon.points_object = src
    bpy.context.scene.sdf_recon.resolution = 64
    bpy.ops.sdf_recon.reconstruct()
    result = bpy.data.objects["ball_tangent"]
    normals = np.empty(3 * len(result.data.polygons), dtype=np.float32)
    result.data.polygons.foreach_get("normal", normals)
    centres = np.empty_like(normals)
    result.data.polygons.foreach_get("center", centres)
    dots = np.einsum("ij,ij->i", normals.reshape(-1, 3), centres.reshape(-1, 3))
    assert (dots > 0).mean() > 0.999


def test_reconstruct_refusals_leave_the_scene_unchanged(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects

    rng = np.random.default_rng(0)
    flat = np.column_stack([rng.random(100), rng.random(100), np.zeros(100)])
    src = objects.create_points_object("flat", flat, np.tile([0, 0, 1.0], (100, 1)))
    bpy.context.scene.sdf_recon.points_object = src
    before = snapshot(bpy)
    with pytest.raises(RuntimeError, match="no surface found"):
        bpy.ops.sdf_recon.reconstruct()
    assert snapshot(bpy) == before

    ball = rng.normal(size=(200, 3))
    src2 = objects.create_points_object("ball", ball, ball)
    bpy.context.scene.sdf_recon.points_object = src2
    bpy.context.scene.sdf_recon.adaptive = False
    bpy.context.scene.sdf_recon.resolution = 2048
    before = snapshot(bpy)
    with pytest.raises(RuntimeError, match="needs about"):
        bpy.ops.sdf_recon.reconstruct()
    assert snapshot(bpy) == before


def test_mesh_without_normals_is_refused_with_advice(bpy_clean):
    bpy = bpy_clean
    me = bpy.data.meshes.new("bare")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)], [], [])
    obj = bpy.data.objects.new("bare", me)
    bpy.context.collection.objects.link(obj)
    bpy.context.scene.sdf_recon.points_object = obj
    with pytest.raises(RuntimeError, match="no normals.*Estimate"):
        bpy.ops.sdf_recon.reconstruct()
    assert "bare_tangent" not in bpy.data.objects


def test_unknown_object_name(bpy_clean):
    with pytest.raises(RuntimeError, match="no object named"):
        bpy_clean.ops.sdf_recon.reconstruct(object_name="nope")


def test_export_round_trip_in_world_space(bpy_clean, shared_data, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon import core

    obj = import_bunny(bpy, shared_data)
    obj.location = (0.0, 0.0, 1.0)
    bpy.context.view_layer.update()
    bpy.context.view_layer.objects.active = obj
    out = tmp_path / "out.pts"
    bpy.ops.sdf_recon.export_pts(filepath=str(out))
    back = core.read_points(out)
    src = core.read_points(shared_data("bunny-1000.pts"))
    np.testing.assert_allclose(back.points, src.points + [0, 0, 1.0], atol=1e-6)
    np.testing.assert_allclose(back.normals, src.normals, atol=1e-5)
    bpy.ops.sdf_recon.export_pts(filepath=str(out), use_world_space=False)
    np.testing.assert_allclose(core.read_points(out).points, src.points, atol=1e-6)


def test_export_any_mesh_uses_its_vertex_normals(bpy_clean, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon import core

    bpy.ops.mesh.primitive_uv_sphere_add(radius=2.0)
    out = tmp_path / "sphere.pts"
    bpy.ops.sdf_recon.export_pts(filepath=str(out))
    cloud = core.read_points(out)
    radial = cloud.points / np.linalg.norm(cloud.points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", radial, cloud.normals).min() > 0.95


def test_registration_menus_file_handler_and_undo(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.ui import operators

    assert hasattr(bpy.types, "SDF_RECON_FH_pts")
    assert operators.menu_import in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert operators.menu_export in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    # the Object menu entry is what makes F3 menu search find it
    assert operators.menu_object in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()
    assert "UNDO" in operators.SDF_RECON_OT_reconstruct.bl_options
    assert bpy.ops.sdf_recon.reconstruct.get_rna_type().name == "Reconstruct"


def test_background_run_finishes_on_the_main_thread(bpy_clean, shared_data):
    """The steps the modal operator takes, driven by hand (timers never fire here)."""
    import time

    from blender_sdf_recon.blender import background
    from blender_sdf_recon.core import errors

    bpy = bpy_clean
    obj = import_bunny(bpy, shared_data)
    settings = __import__("blender_sdf_recon").core.ReconstructionSettings(resolution=96)
    run = background.reconstruction(obj, settings).start()
    with pytest.raises(errors.JobBusyError, match="already running"):
        background.reconstruction(obj, settings).start()
    deadline = time.time() + 60
    while run.poll() != background.FINISHED and time.time() < deadline:
        time.sleep(0.05)
    assert "bunny-1000_tangent" not in bpy.data.objects  # nothing built off the main thread
    result = run.finish()
    assert result.name == "bunny-1000_tangent" and len(result.data.polygons) > 1000
    assert not [t for t in threading.enumerate() if t.name.startswith("sdf_recon:")]


def test_insert_large_mesh_in_bulk(bpy_clean):
    from blender_sdf_recon.blender import objects
    from blender_sdf_recon.core.data import shapes

    mesh = shapes.reference_mesh("torus", resolution=256)
    obj = objects.insert_mesh("torus", mesh)
    assert len(obj.data.polygons) == mesh.num_faces
    assert len(obj.data.vertices) == mesh.num_vertices
    assert len(obj.data.edges) == mesh.num_faces * 3 // 2  # closed: every edge shared by two


def full_snapshot(bpy):
    """Every kind of datablock an import could leave behind, by name."""
    return {kind: sorted(d.name for d in getattr(bpy.data, kind))
            for kind in ("objects", "meshes", "node_groups", "materials", "collections")}


@pytest.mark.parametrize("where", ["nodes", "second file"])
def test_a_failed_import_leaves_nothing_behind(bpy_clean, shared_data, monkeypatch, where):
    """Issue 11: a Blender whose node sockets differ broke the display half-way and left a
    points object without its display and a half-built node group. Whatever fails while the
    objects are built, the file is as it was and the error is one line."""
    bpy = bpy_clean
    from blender_sdf_recon.blender import display, objects

    bpy.ops.mesh.primitive_cube_add()
    before = full_snapshot(bpy)
    paths = [str(shared_data("sphere.pts"))]
    if where == "nodes":
        real = display._build_nodes

        def broken(tree):
            real(tree)  # the materials and every node exist by now
            raise KeyError('bpy_prop_collection[key]: key "Scale" not found')

        monkeypatch.setattr(display, "_build_nodes", broken)
    else:
        paths.append(str(shared_data("bunny-1000.pts")))
        real = objects.create_points_object

        def second_fails(name, *args, **kw):
            if name == "bunny-1000":
                raise RuntimeError("no room left")
            return real(name, *args, **kw)

        monkeypatch.setattr(objects, "create_points_object", second_fails)
    folder = str(shared_data("sphere.pts").parent)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.sdf_recon.import_pts(directory=folder,
                                     files=[{"name": p.rsplit("/", 1)[1]} for p in paths])
    message = str(info.value)
    assert "nothing was added" in message and "Traceback" not in message
    assert full_snapshot(bpy) == before


def test_an_outdated_display_group_is_replaced_for_its_users(bpy_clean, shared_data):
    bpy = bpy_clean
    from blender_sdf_recon.blender import display

    first = import_bunny(bpy, shared_data)
    old = bpy.data.node_groups[display.GROUP_NAME]
    old[display._VERSION_KEY] = display._GROUP_VERSION - 1  # as an older add-on left it
    second = import_bunny(bpy, shared_data, "sphere.pts")
    groups = [g for g in bpy.data.node_groups if g.name.startswith(display.GROUP_NAME)]
    assert len(groups) == 1 and groups[0].name == display.GROUP_NAME
    for obj in (first, second):
        assert obj.modifiers[display.MODIFIER_NAME].node_group == groups[0]
    assert evaluated_point_count(bpy, first) == 1002


def test_each_points_results_have_a_collection_and_the_newest_is_the_one_seen(bpy_clean,
                                                                              shared_data):
    """Two results of the same points sit on top of each other (same transform) and z-fight:
    each points object's results go to '<points> results' and a new one hides the older
    ones (the eye icon), unless Hide Older Results is off; another object's results stay."""
    bpy = bpy_clean
    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, location=(5, 0, 0))
    other = bpy.context.active_object
    st = bpy.context.scene.sdf_recon
    st.resolution = 24
    assert bpy.ops.sdf_recon.reconstruct(object_name="sphere") == {"FINISHED"}
    assert bpy.ops.sdf_recon.reconstruct(object_name=other.name) == {"FINISHED"}
    first = bpy.data.objects["sphere_tangent"]
    results = bpy.data.collections["sphere results"]
    assert first.name in results.objects and results.name in \
        bpy.context.scene.collection.children
    assert not first.hide_get()
    assert bpy.ops.sdf_recon.reconstruct(object_name="sphere") == {"FINISHED"}
    second = bpy.context.active_object
    assert second.name == "sphere_tangent.001" and second.name in results.objects
    assert first.hide_get() and not second.hide_get()
    assert not bpy.data.objects[f"{other.name}_tangent"].hide_get()  # another object's result
    assert not bpy.data.objects["sphere"].hide_get()  # the points stay visible
    st.hide_older_results = False
    assert bpy.ops.sdf_recon.reconstruct(object_name="sphere") == {"FINISHED"}
    third = bpy.context.active_object
    assert not second.hide_get() and not third.hide_get() and first.hide_get()
