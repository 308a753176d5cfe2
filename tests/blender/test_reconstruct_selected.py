"""Reconstruct Selected: every selected point object in one background job, one after another;
a failing object does not stop the others, a cancel keeps the ones finished, each result sits
in its own points' results collection where its points are."""

import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.blender

#: three good spheres (name, location, scale, centre of the points in the object's own space)
#: and one that fails (3 points: too few to reconstruct)
SPHERES = [("ball_a", (0.0, 0.0, 0.0), 1.0, (0.0, 0.0, 0.0)),
           ("ball_b", (5.0, -2.0, 1.0), 0.5, (1.0, 0.0, 0.0)),
           ("ball_c", (-4.0, 3.0, -2.0), 2.0, (0.0, -0.5, 0.25))]
RADIUS = 0.8


def sphere_points(count=300, centre=(0.0, 0.0, 0.0)):
    """A Fibonacci sphere: evenly spread points with outward normals (no grid, no seed)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    r = np.sqrt(1.0 - z * z)
    normals = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return RADIUS * normals + np.asarray(centre), normals


def make_scene(bpy):
    """The four point objects, all selected, the panel set to a fast tangent run."""
    from blender_sdf_recon.blender import objects

    made = []
    for name, location, scale, centre in SPHERES:
        p, n = sphere_points(centre=centre)
        obj = objects.create_points_object(name, p, n)
        obj.location, obj.scale = location, (scale, scale, scale)
        made.append(obj)
    few = objects.create_points_object("few", np.eye(3), np.eye(3))
    made.append(few)
    # a point object that is not selected is left alone
    p, n = sphere_points()
    objects.create_points_object("unselected", p, n).select_set(False)
    bpy.context.view_layer.update()
    for obj in made:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = made[0]
    st = bpy.context.scene.sdf_recon
    st.method, st.resolution = "tangent", 24
    return made


def results_of(bpy, name):
    """The result objects made from the points ``name`` (wherever they are)."""
    from blender_sdf_recon.blender import pipeline

    return [o for o in bpy.data.objects
            if (pipeline.result_record(o) or {}).get("source_object") == name]


def world_vertices(obj):
    verts = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", verts)
    verts = verts.reshape(-1, 3).astype(np.float64)
    m = np.array(obj.matrix_world)
    return verts @ m[:3, :3].T + m[:3, 3]


def assert_placed(bpy, name, location, scale, centre):
    """One result in ``<name> results``, its surface a sphere around the world position of the
    points' centre, of their world radius."""
    found = results_of(bpy, name)
    assert len(found) == 1, (name, found)
    result = found[0]
    assert result.name in bpy.data.collections[f"{name} results"].objects
    assert len(result.data.polygons) > 100
    world_centre = np.asarray(location) + scale * np.asarray(centre)
    distance = np.linalg.norm(world_vertices(result) - world_centre, axis=1)
    assert abs(np.median(distance) - scale * RADIUS) < 0.1 * scale * RADIUS, name
    assert distance.max() < 1.2 * scale * RADIUS, name
    return result


def snapshot(bpy):
    return (sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes),
            sorted(c.name for c in bpy.data.collections))


def no_worker_left():
    return not [t for t in threading.enumerate() if t.name.startswith("sdf_recon:")]


def test_blocking_run_reconstructs_each_object_and_reports_the_failure(bpy_clean, capsys):
    bpy = bpy_clean
    from blender_sdf_recon.blender import pipeline
    from blender_sdf_recon.core import jobs

    make_scene(bpy)
    assert bpy.ops.sdf_recon.reconstruct_selected.poll()
    assert bpy.ops.sdf_recon.reconstruct_selected() == {"FINISHED"}
    for name, location, scale, centre in SPHERES:
        assert_placed(bpy, name, location, scale, centre)
    assert results_of(bpy, "few") == [] and "few results" not in bpy.data.collections
    assert results_of(bpy, "unselected") == []
    summary = pipeline.batch_summary(bpy.context.scene)
    assert [i["object"] for i in summary["items"]] == ["ball_a", "ball_b", "ball_c", "few"]
    assert [i["status"] for i in summary["items"]] == ["done"] * 3 + ["failed"]
    assert all(i["faces"] > 100 and i["seconds"] > 0 for i in summary["items"][:3])
    assert "at least 4" in summary["items"][3]["error"]
    assert summary["items"][3]["line"].startswith("few: ")
    assert summary["headline"] == "Reconstructed 3 of 4, 1 failed"
    assert jobs.get(pipeline.BATCH_KEY) is None
    if bpy.app.background:  # the bpy module runs as --background: the progress is printed
        out = capsys.readouterr().out
        assert "1 of 4" in out and "3 of 4" in out


class StandIn:
    """Reconstruct Selected's own modal() and report on a plain object (a real Operator cannot
    be made outside Blender's operator machinery); see test_modal.py."""

    def __new__(cls):
        from blender_sdf_recon.ui import operators

        real = operators.SDF_RECON_OT_reconstruct_selected.__dict__

        class Op(operators._ModalJob):
            make_task, modal, _end = real["make_task"], real["modal"], real["_end"]

            def __init__(self):
                self.reports = []

            def report(self, kind, message):
                self.reports.append((set(kind), message))

        return Op()


def test_modal_run_inserts_each_result_and_reports_per_object(bpy_clean):
    bpy = bpy_clean
    from test_modal import run_until_done

    from blender_sdf_recon.blender import pipeline
    from blender_sdf_recon.core import jobs

    make_scene(bpy)
    op = StandIn()
    op._task = op.make_task(bpy.context).start()
    assert jobs.get(pipeline.BATCH_KEY).running
    assert not bpy.ops.sdf_recon.reconstruct_selected.poll()  # one batch at a time
    assert run_until_done(op, bpy.context, limit=60) == {"FINISHED"}
    for name, location, scale, centre in SPHERES:
        assert_placed(bpy, name, location, scale, centre)
    assert results_of(bpy, "few") == []
    lines = {message.split(":")[0]: (kind, message) for kind, message in op.reports[:-1]}
    assert sorted(lines) == ["ball_a", "ball_b", "ball_c", "few"]
    assert all(lines[n][0] == {"INFO"} and "faces" in lines[n][1] for n, *_ in SPHERES)
    assert lines["few"][0] == {"WARNING"} and "at least 4" in lines["few"][1]
    assert op.reports[-1] == ({"WARNING"}, "Reconstructed 3 of 4, 1 failed")
    assert pipeline.batch_summary(bpy.context.scene)["done"] == 3
    assert jobs.get(pipeline.BATCH_KEY) is None and no_worker_left()


def test_all_done_is_info(bpy_clean):
    bpy = bpy_clean
    from test_modal import run_until_done

    make_scene(bpy)
    bpy.data.objects["few"].select_set(False)
    op = StandIn()
    op._task = op.make_task(bpy.context).start()
    assert run_until_done(op, bpy.context, limit=60) == {"FINISHED"}
    assert op.reports[-1] == ({"INFO"}, "Reconstructed 3 of 3")


@pytest.mark.parametrize("how", ["esc", "button"])
def test_cancel_after_the_first_object_keeps_its_result_and_nothing_else(bpy_clean, monkeypatch,
                                                                         how):
    """ESC (or the panel's Cancel) while the second object runs: the first keeps its result,
    the second is dropped, the rest never start, and nothing is left half-made."""
    bpy = bpy_clean
    from test_modal import run_until_done, tick

    from blender_sdf_recon.blender import pipeline
    from blender_sdf_recon.core import jobs

    make_scene(bpy)
    before = snapshot(bpy)
    real_run_job = pipeline.run_job

    def hold_after_the_first(inputs, progress):
        if inputs.object_name != "ball_a":
            while True:  # runs until cancelled, as a long reconstruction would
                progress.update("building field", 0.5)
                time.sleep(0.01)
        return real_run_job(inputs, progress)

    monkeypatch.setattr(pipeline, "run_job", hold_after_the_first)
    op = StandIn()
    op._task = op.make_task(bpy.context).start()
    deadline = time.time() + 30
    while not results_of(bpy, "ball_a"):  # inserted on a tick, while the second one runs
        assert tick(op, bpy.context) == {"PASS_THROUGH"} and time.time() < deadline
        time.sleep(0.02)
    _, state = op._task.job.progress.snapshot()
    assert "2 of 4" in state.phase and "ball_b" in state.detail
    if how == "esc":
        assert tick(op, bpy.context, "ESC", "PRESS") == {"RUNNING_MODAL"}
    else:
        assert bpy.ops.sdf_recon.cancel(object_name=pipeline.BATCH_KEY) == {"FINISHED"}
    assert run_until_done(op, bpy.context, limit=5) == {"FINISHED"}  # one undo step: ball_a
    result = assert_placed(bpy, *SPHERES[0])
    for name, *_ in SPHERES[1:]:
        assert results_of(bpy, name) == [] and f"{name} results" not in bpy.data.collections
    objs, meshes, collections = snapshot(bpy)
    assert objs == sorted(before[0] + [result.name])
    assert meshes == sorted(before[1] + [result.data.name])
    assert collections == sorted(before[2] + ["ball_a results"])
    summary = pipeline.batch_summary(bpy.context.scene)
    assert [i["status"] for i in summary["items"]] == ["done", "cancelled", "not started",
                                                       "not started"]
    assert summary["cancelled"] and op.reports[-1][0] == {"WARNING"}
    assert jobs.get(pipeline.BATCH_KEY) is None and no_worker_left()


def test_blocking_cancel_through_the_progress_keeps_the_first(bpy_clean, monkeypatch):
    """A script's (or --background's) batch cancelled through its progress after the first
    object was inserted."""
    bpy = bpy_clean
    from blender_sdf_recon.blender import background, pipeline
    from blender_sdf_recon.core import settings as S
    from blender_sdf_recon.core.progress import Progress

    objs = make_scene(bpy)
    progress = Progress()
    real_finish = pipeline.finish_job

    def finish_then_cancel(inputs, result):
        obj = real_finish(inputs, result)
        progress.cancel()
        return obj

    monkeypatch.setattr(pipeline, "finish_job", finish_then_cancel)
    task = background.batch_reconstruction(objs, S.ReconstructionSettings(method="tangent",
                                                                           resolution=24))
    summary = task.run_blocking(progress, bpy.context.scene)
    assert [i["status"] for i in summary["items"]] == ["done", "cancelled", "not started",
                                                       "not started"]
    assert summary["headline"] == "Reconstructed 1 of 4, cancelled"
    assert_placed(bpy, *SPHERES[0])
    assert all(results_of(bpy, name) == [] for name, *_ in SPHERES[1:])


def test_poll_says_why_it_is_greyed_out(bpy_clean, monkeypatch):
    bpy = bpy_clean
    from blender_sdf_recon.ui import preferences

    op = bpy.ops.sdf_recon.reconstruct_selected
    assert not op.poll()  # nothing selected
    with pytest.raises(RuntimeError, match="Select one or more point objects"):
        op()
    bpy.ops.object.empty_add()  # selected, but not a point object
    assert not op.poll()
    make_scene(bpy)
    bpy.ops.sdf_recon.reconstruct_selected()
    for obj in bpy.context.selected_objects:
        obj.select_set(False)
    results_of(bpy, "ball_a")[0].select_set(True)  # a result is not a point object
    assert not op.poll()
    with pytest.raises(RuntimeError, match="Select one or more point objects"):
        op()
    bpy.data.objects["ball_b"].select_set(True)
    assert op.poll()
    monkeypatch.setattr(preferences, "missing_modules", lambda method: ["PyTorch"])
    assert not op.poll() and not bpy.ops.sdf_recon.reconstruct.poll()
    with pytest.raises(RuntimeError, match="needs PyTorch"):
        op()


def test_panel_offers_the_batch_and_shows_its_outcome(bpy_clean, monkeypatch):
    bpy = bpy_clean
    from test_ui_draw import draw, too_long

    from blender_sdf_recon.blender import background, pipeline
    from blender_sdf_recon.core import jobs
    from blender_sdf_recon.ui import panels

    make_scene(bpy)
    texts = []
    log = draw(panels.SDF_RECON_PT_main, bpy.context, texts)
    assert ("operator", "sdf_recon.reconstruct_selected") in log
    assert ("full", "Reconstruct Selected (4)") in texts
    assert not panels.SDF_RECON_PT_batch.poll(bpy.context)
    for obj in bpy.context.selected_objects[1:]:
        obj.select_set(False)
    assert ("operator", "sdf_recon.reconstruct_selected") not in draw(panels.SDF_RECON_PT_main,
                                                                      bpy.context)
    # a running batch: its bar (which object, its phase) and Cancel instead of the buttons
    release = threading.Event()

    def hold(inputs, progress):
        progress.set_phases({"training": 1.0})
        progress.update("training", 0.5, detail="epoch 1000 of 1000", train_loss=0.01361)
        release.wait(10)
        raise pipeline.SDFReconError("stopped by the test.")

    monkeypatch.setattr(pipeline, "run_job", hold)
    long_name = bpy.data.objects["ball_c"]
    long_name.name = "a_points_object_with_a_very_long_name"
    task = background.batch_reconstruction([long_name], pipeline.ReconstructionSettings())
    task.start()
    try:
        time.sleep(0.2)
        log = draw(panels.SDF_RECON_PT_main, bpy.context, texts)
        assert ("operator", "sdf_recon.cancel") in log
        assert ("operator", "sdf_recon.reconstruct") not in log
        bar = [t for kind, t in log if kind == "label"]
        assert any("epoch 1000" in t for t in bar), bar
    finally:
        release.set()
        task.job.join(5)
    summary = task.finish(bpy.context.scene)
    assert summary["items"][0]["error"] == "stopped by the test."
    assert jobs.get(pipeline.BATCH_KEY) is None
    assert panels.SDF_RECON_PT_batch.poll(bpy.context)
    log = draw(panels.SDF_RECON_PT_batch, bpy.context, texts)
    assert any("stopped by the test" in t for kind, t in log if kind == "label"), log
    assert texts and not too_long(texts), too_long(texts)


def test_when_every_object_fails_it_is_an_error_and_nothing_is_made(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import pipeline

    make_scene(bpy)
    for obj in bpy.context.selected_objects:
        obj.select_set(obj.name == "few")
    before = snapshot(bpy)
    with pytest.raises(RuntimeError, match="Reconstructed 0 of 1, 1 failed"):
        bpy.ops.sdf_recon.reconstruct_selected()
    assert snapshot(bpy) == before
    item, = pipeline.batch_summary(bpy.context.scene)["items"]
    assert item["status"] == "failed" and "at least 4" in item["error"]
