"""The modal operator path (timer ticks, ESC, finish) driven by hand: Blender's timers never
fire in the bpy module, so a stand-in operator feeds the same modal() the real one runs."""

import threading
import time
from types import SimpleNamespace

import pytest

pytestmark = pytest.mark.blender


class StandIn:
    """The _ModalJob mixin on a plain object (a real Operator cannot be made outside Blender's
    operator machinery)."""

    def __new__(cls, make_task):
        from blender_sdf_recon.ui import operators

        class Op(operators._ModalJob):
            def __init__(self):
                self.reports = []

            def make_task(self, context):
                return make_task(context)

            def report(self, kind, message):
                self.reports.append((set(kind), message))

        return Op()


class Event(SimpleNamespace):
    """An event with only what bpy.types.Event has: modal() reading anything else (an
    attribute the real event lacks, as `event.timer` once did) fails here as it would in
    Blender."""

    def __getattr__(self, name):
        import bpy

        if name in bpy.types.Event.bl_rna.properties:
            return None
        raise AttributeError(f"bpy.types.Event has no attribute '{name}'")


def tick(op, context, kind="TIMER", value="NOTHING"):
    return op.modal(context, Event(type=kind, value=value))


def run_until_done(op, context, limit=120.0):
    deadline = time.time() + limit
    while time.time() < deadline:
        state = tick(op, context)
        if state != {"PASS_THROUGH"}:
            return state
        time.sleep(0.05)
    raise AssertionError("the job did not end")


def test_modal_run_finishes_and_builds_the_result_on_the_last_tick(bpy_clean, shared_data):
    bpy = bpy_clean
    from blender_sdf_recon.blender import background
    from blender_sdf_recon.core import settings as S

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("bunny-1000.pts")))
    obj = bpy.data.objects["bunny-1000"]
    op = StandIn(lambda ctx: background.reconstruction(obj, S.ReconstructionSettings(
        resolution=64)))
    op._task = op.make_task(bpy.context).start()
    assert run_until_done(op, bpy.context) == {"FINISHED"}
    assert "bunny-1000_tangent" in bpy.data.objects
    assert bpy.context.view_layer.objects.active.name == "bunny-1000_tangent"
    assert any("faces" in msg for _, msg in op.reports)


@pytest.mark.slow
def test_esc_stops_training_within_a_second_and_changes_nothing(bpy_clean):
    pytest.importorskip("torch")
    bpy = bpy_clean
    from blender_sdf_recon.blender import background, objects
    from blender_sdf_recon.core import jobs
    from blender_sdf_recon.core import settings as S
    from blender_sdf_recon.core.data import shapes

    p, n = shapes.sample("sphere", 400, seed=1)
    obj = objects.create_points_object("ball", p, n)
    before = sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes)
    settings = S.ReconstructionSettings(method="neural", resolution=32)
    settings.neural = S.neural_preset("reference", epochs=50)
    op = StandIn(lambda ctx: background.reconstruction(obj, settings))
    op._task = op.make_task(bpy.context).start()
    deadline = time.time() + 120
    while "epoch 2" not in op._task.job.progress.snapshot()[1].detail:
        assert tick(op, bpy.context) == {"PASS_THROUGH"} and time.time() < deadline
        time.sleep(0.05)
    t0 = time.time()
    assert tick(op, bpy.context, "ESC", "PRESS") == {"RUNNING_MODAL"}  # no wait on the UI
    assert time.time() - t0 < 0.2
    assert run_until_done(op, bpy.context, limit=5) == {"CANCELLED"}
    assert time.time() - t0 < 1.5
    assert not [t for t in threading.enumerate() if t.name.startswith("sdf_recon:")]
    assert jobs.get("ball") is None
    after = sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes)
    assert after == before


def test_a_failing_job_reports_an_error_and_changes_nothing(bpy_clean):
    bpy = bpy_clean
    import numpy as np

    from blender_sdf_recon.blender import background, objects
    from blender_sdf_recon.core import settings as S

    rng = np.random.default_rng(0)
    flat = np.column_stack([rng.random(300), rng.random(300), np.zeros(300)])
    obj = objects.create_points_object("flat", flat, np.tile([0, 0, 1.0], (300, 1)))
    op = StandIn(lambda ctx: background.reconstruction(obj, S.ReconstructionSettings()))
    op._task = op.make_task(bpy.context).start()
    assert run_until_done(op, bpy.context) == {"CANCELLED"}
    errors = [msg for kind, msg in op.reports if "ERROR" in kind]
    assert errors and "no surface found" in errors[0]
    assert sorted(o.name for o in bpy.data.objects) == ["flat"]


def test_modal_evaluate_colours_the_result(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import background, objects
    from blender_sdf_recon.core.data import shapes
    from blender_sdf_recon.core.eval import metrics

    p, n = shapes.sample("sphere", 2000, seed=2)
    src = objects.create_points_object("ball", p, n)
    bpy.context.scene.sdf_recon.points_object = src
    bpy.context.scene.sdf_recon.resolution = 32
    bpy.ops.sdf_recon.reconstruct()
    result = bpy.data.objects["ball_tangent"]
    op = StandIn(lambda ctx: background.evaluation(result, metrics.Sphere(), "sphere",
                                                   samples=5000, emd_samples=100))
    op._task = op.make_task(bpy.context).start()
    assert run_until_done(op, bpy.context) == {"FINISHED"}
    assert result.data.color_attributes.active_color.name == "error_color"
    assert "metrics" in result["sdf_recon"]


def test_disabling_the_add_on_releases_what_running_jobs_hold(bpy_clean):
    """unregister() removes the timers and status text of modal jobs still running, whether
    or not Blender calls their cancel()."""
    from blender_sdf_recon.ui import operators

    calls = []
    wm = SimpleNamespace(event_timer_remove=lambda timer: calls.append(("timer", timer)))
    workspace = SimpleNamespace(status_text_set=lambda text: calls.append(("status", text)))
    operators._RUNNING[1] = ("the timer", workspace)
    operators.release_all(wm)
    assert calls == [("timer", "the timer"), ("status", None)]
    assert operators._RUNNING == {}
