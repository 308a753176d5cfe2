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
    from blender_sdf_recon.core.data import collection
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
    with pytest.raises(RuntimeError, match="DeepSDF.*no generator"):
        bpy.ops.sdf_recon.space_generate()  # an auto-decoder has nothing to draw from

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
    from blender_sdf_recon.core.meshing.mesh import sample_surface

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


# --- IM-NET spaces: Generate (IM-GAN), Interpolate, Train -------------------------------------

@pytest.fixture(scope="session")
def imnet_spaces(tmp_path_factory):
    """A tiny IM-NET space of six sofas, saved without (``plain``) and with (``gan``) an IM-GAN
    generator; small enough to train in seconds, trained long enough that its shapes (and the
    generator's) have a surface."""
    from blender_sdf_recon.core.data import collection
    from blender_sdf_recon.core.spaces.imnet import model as imnet

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("imnet_space")
    coll = collection.generate("sofa", 6, 0, root / "coll", resolution=48)
    names = list(coll.train)
    data = imnet.voxel_samples(coll, names, (16, 32))
    # a recipe that learned surfaces with bpy 4.2's and 5.0's torch alike (a 16^3-only one of
    # 60 epochs did under 5.0 and gave no surface at all under 4.2)
    space = imnet.train_space([data[n] for n in names], names, imnet.imnet_preset(
        "fast", stages="16,32", stage_epochs="60,60", width=64, num_layers=3,
        encoder_channels=4, latent_dim=16, shapes_per_batch=1, lr=2e-3))
    plain = space.save(root / "plain.safetensors")
    imnet.train_gan(space, imnet.gan_preset("fast", iterations=300, width=64, batch=8))
    gan = space.save(root / "gan.safetensors")
    return {"plain": plain, "gan": gan, "names": names, "collection": root / "coll"}


def _scene_state(bpy):
    return (sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes),
            sorted(c.name for c in bpy.data.collections))


def _vertices(obj):
    return np.array([v.co[:] for v in obj.data.vertices])


def _generated(bpy, collection_name):
    coll = bpy.data.collections[collection_name]
    return sorted(coll.objects, key=lambda o: o["sdf_recon_generated"]["index"])


def test_generate_lays_out_seeded_shapes_in_a_grid_in_a_new_collection(bpy_clean,
                                                                       imnet_spaces):
    bpy = bpy_clean
    from itertools import combinations

    from test_ui_draw import draw

    from blender_sdf_recon.ui import panels

    st = bpy.context.scene.sdf_recon
    st.space_file = str(imnet_spaces["gan"])
    st.gen_count, st.gen_seed, st.gen_resolution = 5, 3, 24
    assert ("operator", "sdf_recon.space_generate") in draw(panels.SDF_RECON_PT_space,
                                                            bpy.context)
    assert bpy.ops.sdf_recon.space_generate.poll()
    before = set(bpy.data.collections)
    assert bpy.ops.sdf_recon.space_generate() == {"FINISHED"}
    [coll] = [c for c in bpy.data.collections if c not in before]
    assert coll.name == "Generated (gan)" and coll.name in bpy.context.scene.collection.children
    made = _generated(bpy, coll.name)
    assert len(made) == 5 and all(len(o.data.polygons) > 0 for o in made)
    assert [o["sdf_recon_generated"]["index"] for o in made] == list(range(5))
    assert {o["sdf_recon_generated"]["seed"] for o in made} == {3}
    # a 2 x 3 grid, centred on the 3D cursor (the origin), no two shapes' boxes touching
    xs = sorted({round(o.location.x, 4) for o in made})
    ys = sorted({round(o.location.y, 4) for o in made})
    assert len(xs) == 3 and len(ys) == 2 and all(o.location.z == 0 for o in made)
    assert abs(xs[0] + xs[-1]) < 1e-4 and abs(ys[0] + ys[-1]) < 1e-4
    boxes = []
    for o in made:
        world = _vertices(o) + np.array(o.location[:])
        boxes.append((world.min(axis=0), world.max(axis=0)))
    for (lo_a, hi_a), (lo_b, hi_b) in combinations(boxes, 2):
        assert (hi_a < lo_b).any() or (hi_b < lo_a).any(), "two generated shapes overlap"
    assert bpy.context.active_object in made

    # the same seed: the same meshes (a second collection); another seed: other meshes
    assert bpy.ops.sdf_recon.space_generate() == {"FINISHED"}
    again = _generated(bpy, "Generated (gan).001")
    assert all(np.array_equal(_vertices(a), _vertices(b)) for a, b in zip(made, again, strict=True))
    st.gen_seed = 4
    assert bpy.ops.sdf_recon.space_generate() == {"FINISHED"}
    other = _generated(bpy, "Generated (gan).002")
    assert not all(len(a.data.vertices) == len(b.data.vertices)
                   and np.allclose(_vertices(a), _vertices(b))
                   for a, b in zip(made, other, strict=True))


def test_generate_without_a_generator_says_how_to_get_one_and_changes_nothing(bpy_clean,
                                                                              imnet_spaces):
    bpy = bpy_clean
    from test_ui_draw import draw, too_long

    from blender_sdf_recon.ui import panels

    bpy.ops.mesh.primitive_cube_add()
    st = bpy.context.scene.sdf_recon
    st.space_file = str(imnet_spaces["plain"])
    before = _scene_state(bpy)
    assert bpy.ops.sdf_recon.space_generate.poll()  # not known yet: the file is not read
    with pytest.raises(RuntimeError, match="no generator.*space train-gan SPACE --out GAN"):
        bpy.ops.sdf_recon.space_generate()
    assert _scene_state(bpy) == before
    # now known: greyed out, and the panel says why in a line that fits
    assert not bpy.ops.sdf_recon.space_generate.poll()
    texts = []
    log = draw(panels.SDF_RECON_PT_space, bpy.context, texts)
    assert any(kind == "label" and "train-gan" in text for kind, text in log), log
    assert not too_long(texts), too_long(texts)
    st.space_file = str(imnet_spaces["gan"])
    assert bpy.ops.sdf_recon.space_generate.poll()


def test_cancelling_generate_leaves_nothing_behind(bpy_clean, imnet_spaces, monkeypatch):
    """ESC, the panel's Cancel button and a failure while the objects are made all leave the
    scene as it was."""
    bpy = bpy_clean
    from test_modal import StandIn, run_until_done, tick

    from blender_sdf_recon.blender import objects, shapespace
    from blender_sdf_recon.core import jobs
    from blender_sdf_recon.core.progress import Progress

    bpy.ops.mesh.primitive_cube_add()
    before = _scene_state(bpy)
    space = str(imnet_spaces["gan"])

    op = StandIn(lambda ctx: shapespace.generation(space, 64, 0, 96))
    op._task = op.make_task(bpy.context).start()
    assert tick(op, bpy.context, "ESC", "PRESS") == {"RUNNING_MODAL"}
    assert run_until_done(op, bpy.context, limit=10) == {"CANCELLED"}
    assert jobs.get(shapespace.JOB_KEY) is None
    assert _scene_state(bpy) == before

    op = StandIn(lambda ctx: shapespace.generation(space, 64, 0, 96))
    op._task = op.make_task(bpy.context).start()
    assert bpy.ops.sdf_recon.cancel(object_name=shapespace.JOB_KEY) == {"FINISHED"}
    assert run_until_done(op, bpy.context, limit=10) == {"CANCELLED"}
    assert _scene_state(bpy) == before

    made = []
    real_insert = objects.insert_mesh

    def insert_then_fail(*args, **kwargs):
        if len(made) == 2:
            raise MemoryError("out of memory at the third shape")
        made.append(real_insert(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(objects, "insert_mesh", insert_then_fail)
    task = shapespace.generation(space, 4, 0, 16)
    with pytest.raises(MemoryError):
        task.run_blocking(Progress())
    assert len(made) == 2 and _scene_state(bpy) == before


def test_interpolate_and_train_work_with_imnet_spaces(bpy_clean, imnet_spaces, tmp_path):
    bpy = bpy_clean
    from blender_sdf_recon.core import spaces
    from blender_sdf_recon.ui import properties

    st = bpy.context.scene.sdf_recon
    st.space_file = str(imnet_spaces["plain"])
    names = imnet_spaces["names"]
    st.interp_from, st.interp_to = names[0], names[-1]
    st.interp_steps, st.interp_resolution = 3, 24
    before = set(bpy.data.objects)
    assert bpy.ops.sdf_recon.space_interpolate() == {"FINISHED"}
    made = sorted((o for o in bpy.data.objects if o not in before), key=lambda o: o.name)
    assert len(made) == 3 and all(len(o.data.polygons) > 0 for o in made)
    start = bpy.context.scene.frame_start
    for i in range(3):
        assert _visible_at(bpy, made, start + i) == [made[i].name]

    # Train Space with the model menu (read from the registry) set to IM-NET
    assert "imnet" in [item[0] for item in properties._space_models()]
    st.space_model, st.space_epochs = "imnet", 1
    st.space_collection = str(imnet_spaces["collection"])
    st.space_file = str(tmp_path / "trained.safetensors")
    assert bpy.ops.sdf_recon.space_train() == {"FINISHED"}
    model, space = spaces.load(tmp_path / "trained.safetensors")
    assert model.id == "imnet" and space.names == names and not space.can_generate
    assert st.prior.space == str(tmp_path / "trained.safetensors")


# --- ONet and SAP spaces: trained in the panel, Prior from positions alone -------------------


@pytest.mark.parametrize("model_id", ["onet", "sap"])
def test_feed_forward_spaces_train_and_reconstruct_from_positions_in_blender(bpy_clean, tmp_path,
                                                                             model_id):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects
    from blender_sdf_recon.core.data import collection

    torch.set_num_threads(1)
    coll = collection.generate("sofa", 3, 2, tmp_path / "coll", test_fraction=0.34,
                               resolution=40)
    st = bpy.context.scene.sdf_recon
    st.space_collection = str(tmp_path / "coll")
    st.space_model, st.space_preset, st.space_epochs = model_id, "fast", 1
    st.space_file = str(tmp_path / f"{model_id}.safetensors")
    assert bpy.ops.sdf_recon.space_train() == {"FINISHED"}
    assert st.prior.space == str(tmp_path / f"{model_id}.safetensors")

    p, _ = collection.input_cloud(coll.mesh(coll.test[0]), 1000, 0.005, seed=1)
    bare = objects.create_points_object("bare", p, None)  # no normals
    bpy.context.view_layer.objects.active = bare
    st.points_object = bare
    st.method, st.resolution, st.prior.frame = "prior", 32, "space"
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.context.active_object
    assert result is not bare and result.name.startswith("bare_prior")
    if model_id == "sap":  # no latent code per shape: a clear refusal, the scene unchanged
        st.interp_from, st.interp_to = coll.train[0], coll.train[1]
        before = set(bpy.data.objects)
        with pytest.raises(RuntimeError, match="no latent code per shape"):
            bpy.ops.sdf_recon.space_interpolate()
        assert set(bpy.data.objects) == before


def test_prior_completes_a_turned_scaled_moved_points_object_on_its_points(bpy_clean, tmp_path):
    """Reconstruct with Prior (pose frame) on a points object at a location, turn and scale:
    the completed shape sits on the points in the scene, and the Result panel shows the
    pose."""
    import math

    import bpy
    from mathutils import Euler, Vector
    from test_pose import moved, normalised, shape, tiny_space

    from blender_sdf_recon.blender import objects, pipeline
    from blender_sdf_recon.core.data import shapes
    from blender_sdf_recon.core.meshing.mesh import Mesh, MeshDistance
    from blender_sdf_recon.ui import panels

    torch.set_num_threads(1)
    path = tiny_space().save(tmp_path / "space.safetensors")
    u, n = shapes.sample(normalised(shape(2))[0], 1500, seed=3, bound=1.0)
    keep = u @ np.array([0.6, 0.0, 0.8]) < 0.1  # a part cut away
    # the object's data lie at another yaw and scale; the object adds its own turn and scale
    local, local_n = moved(u[keep], n[keep], math.radians(40.0), 2.0, np.array([1.0, 2.0, 0.5]))
    obj = objects.create_points_object("scan", local, local_n)
    obj.location = Vector((5.0, -3.0, 2.0))
    obj.rotation_euler = Euler((0.0, 0.0, math.radians(75.0)))
    obj.scale = (0.5, 0.5, 0.5)
    bpy.context.view_layer.objects.active = obj
    bpy.context.view_layer.update()
    st = bpy.context.scene.sdf_recon
    st.points_object = obj
    st.method, st.resolution = "prior", 64
    st.prior.space, st.prior.iterations = str(path), 300
    assert st.prior.frame == "pose"
    assert bpy.ops.sdf_recon.reconstruct() == {"FINISHED"}
    result = bpy.context.active_object
    assert result is not obj and len(result.data.polygons) > 0
    world = np.array(obj.matrix_world)
    assert np.allclose(np.array(result.matrix_world), world)  # shares the points' transform

    def in_scene(v):
        return v @ world[:3, :3].T + world[:3, 3]

    verts = in_scene(np.array([v.co[:] for v in result.data.vertices]))
    surface = Mesh(verts, np.array([p.vertices[:] for p in result.data.polygons]))
    points = in_scene(local)
    d, _, _ = MeshDistance(surface).query(points)
    size = float(np.ptp(points, axis=0).max())
    assert float(np.mean(d)) < 0.02 * size, (float(np.mean(d)), size)
    lines = panels.prior_lines(pipeline.result_record(result)["stats"]["prior"])
    assert lines[0].startswith("Fit residual") and lines[1].startswith("Pose: turned")
