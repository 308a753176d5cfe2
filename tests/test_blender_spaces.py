"""The Shape Space sub-panel's work in Blender: a collection from selected objects, a space
trained on it, an interpolation laid out as an animation, and Reconstruct with the Prior."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.blender, pytest.mark.slow]
torch = pytest.importorskip("torch")


def _visible_at(bpy, objs, frame):
    bpy.context.scene.frame_set(frame)
    return [o.name for o in objs if not o.hide_viewport and not o.hide_render]


def test_collection_train_interpolate_and_prior_in_blender(bpy_clean, tmp_path):
    bpy = bpy_clean
    from test_ui_draw import draw

    from blender_sdf_recon.blender import shapespace
    from blender_sdf_recon.core import collection
    from blender_sdf_recon.ui import panels

    torch.set_num_threads(1)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0, location=(0, 0, 0))
    bpy.ops.mesh.primitive_cube_add(size=1.6, location=(4, 0, 0))
    bpy.ops.mesh.primitive_cylinder_add(radius=0.7, depth=2.0, location=(8, 0, 0))
    for obj in bpy.data.objects:
        obj.select_set(True)
    st = bpy.context.scene.sdf_recon
    st.space_collection = str(tmp_path / "coll")
    assert bpy.ops.sdf_recon.space_collection() == {"FINISHED"}
    coll = collection.load(tmp_path / "coll")
    assert len(coll) == 3 and coll.source == "import"

    # a small, short training (the panel's model and preset; epochs from the panel)
    st.space_epochs = 60
    st.space_file = str(tmp_path / "space.safetensors")
    log = draw(panels.SDF_RECON_PT_space, bpy.context)
    assert ("operator", "sdf_recon.space_train") in log
    assert bpy.ops.sdf_recon.space_train() == {"FINISHED"}
    assert (tmp_path / "space.safetensors").is_file()
    assert st.prior.space == str(tmp_path / "space.safetensors")

    names = coll.train
    st.interp_from, st.interp_to = names[0], names[-1]
    st.interp_steps, st.interp_resolution = 3, 32
    before = set(bpy.data.objects)
    assert bpy.ops.sdf_recon.space_interpolate() == {"FINISHED"}
    made = sorted((o for o in bpy.data.objects if o not in before), key=lambda o: o.name)
    assert len(made) == 3 and all(len(o.data.polygons) > 0 for o in made)
    start = bpy.context.scene.frame_start
    assert bpy.context.scene.frame_end == start + 2
    for i in range(3):
        assert _visible_at(bpy, made, start + i) == [made[i].name]

    # Reconstruct with the prior from a point object made from one of the shapes
    from blender_sdf_recon.blender import objects

    mesh = coll.mesh(names[0])
    from blender_sdf_recon.core.mesh import sample_surface

    p, n = sample_surface(mesh, 400, seed=2)
    cloud = objects.create_points_object("pts", p, n)
    bpy.context.view_layer.objects.active = cloud
    st.method, st.resolution = "prior", 32
    st.prior.frame, st.prior.iterations = "space", 80
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.context.active_object
    assert result is not cloud and len(result.data.polygons) > 0
    verts = np.array([v.co[:] for v in result.data.vertices])
    assert np.abs(verts).max() <= 1.1 + 1e-4  # inside the grid over the space's unit sphere
    assert shapespace.JOB_KEY == "Shape Space"

    # a saved file with the space as a relative path, and points without normals
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    st = bpy.context.scene.sdf_recon
    st.prior.space = "//space.safetensors"
    bare = objects.create_points_object("bare", p, None)
    bpy.context.view_layer.objects.active = bare
    st.points_object = bare
    assert st.normals == "given"
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    assert bpy.context.active_object.name.startswith("bare_prior")
