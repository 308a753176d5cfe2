"""The neural method inside Blender: blocking under --background, cancel, re-mesh, no torch."""

import threading
import time

import pytest

pytest.importorskip("torch")
pytestmark = pytest.mark.blender


def neural_scene(bpy, obj, epochs=3, resolution=24):
    st = bpy.context.scene.sdf_recon
    st.points_object = obj
    st.method = "neural"
    st.resolution = resolution
    nn = st.neural
    nn.preset = "custom"
    nn.hidden_dim, nn.num_layers, nn.skip_layer = 64, 4, 2
    nn.epochs, nn.samples_per_point, nn.lr, nn.lr_milestones = epochs, 20, 1e-3, ""
    return st


def sphere_object(bpy, n=400):
    from blender_sdf_recon.blender import objects
    from blender_sdf_recon.core.data import shapes

    p, normals = shapes.sample("sphere", n, seed=2)
    return objects.create_points_object("ball", p, normals)


def test_background_mode_runs_blocking_and_saves_the_decoder(bpy_clean, tmp_path):
    import os

    bpy = bpy_clean
    obj = sphere_object(bpy)
    neural_scene(bpy, obj, epochs=6)
    assert bpy.app.background
    # INVOKE_DEFAULT from a script under --background still blocks: the result is there at once
    assert bpy.ops.sdf_recon.reconstruct("INVOKE_DEFAULT") == {"FINISHED"}
    result = bpy.data.objects["ball_neural"]
    from blender_sdf_recon.blender import pipeline

    record = pipeline.result_record(result)
    assert record["method"] == "neural" and os.path.exists(record["model_path"])
    assert record["stats"]["training"]["epochs"] == 6
    # re-mesh from the saved decoder at another resolution, in place
    bpy.context.view_layer.objects.active = result
    faces_before = len(result.data.polygons)
    assert bpy.ops.sdf_recon.remesh(resolution=48) == {"FINISHED"}
    assert bpy.data.objects["ball_neural"] is result
    assert len(result.data.polygons) > 2 * faces_before
    assert pipeline.result_record(result)["resolution"] == 48


@pytest.mark.slow
def test_cancel_after_the_first_epoch_leaves_the_scene_unchanged(bpy_clean):
    from blender_sdf_recon.blender import background
    from blender_sdf_recon.core import settings as S

    bpy = bpy_clean
    obj = sphere_object(bpy)
    settings = S.ReconstructionSettings(method="neural", resolution=32)
    settings.neural = S.neural_preset("reference", epochs=50)
    before = sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes)
    task = background.reconstruction(obj, settings).start()
    deadline = time.time() + 120
    while "epoch 2" not in task.job.progress.snapshot()[1].detail and time.time() < deadline:
        assert task.poll() == background.RUNNING
        time.sleep(0.05)
    assert "epoch 2" in task.job.progress.snapshot()[1].detail  # training, not before or after
    t0 = time.time()
    assert task.cancel()
    assert time.time() - t0 < 1.5
    assert task.poll() == background.CANCELLED
    assert not [t for t in threading.enumerate() if t.name.startswith("sdf_recon:")]
    after = sorted(o.name for o in bpy.data.objects), sorted(m.name for m in bpy.data.meshes)
    assert after == before


def test_loading_a_file_cancels_a_running_job(bpy_clean):
    from blender_sdf_recon.blender import background
    from blender_sdf_recon.core import jobs
    from blender_sdf_recon.core import settings as S

    bpy = bpy_clean
    obj = sphere_object(bpy)
    settings = S.ReconstructionSettings(method="neural", resolution=32)
    settings.neural = S.neural_preset("reference", epochs=50)
    task = background.reconstruction(obj, settings).start()
    time.sleep(0.5)
    bpy.ops.wm.read_homefile(use_empty=True)  # load_pre handler cancels every job
    assert not task.job.running
    assert task.poll() == background.CANCELLED
    assert not jobs.running()


def test_preset_fills_the_advanced_fields_and_editing_makes_it_custom(bpy_clean):
    from blender_sdf_recon.core import settings as S
    from blender_sdf_recon.ui import properties

    bpy = bpy_clean
    nn = bpy.context.scene.sdf_recon.neural
    nn.preset = "reference"
    assert nn.hidden_dim == 512 and nn.epochs == 100 and nn.batch_size == 512
    nn.epochs = 7
    assert nn.preset == "custom"
    core_settings = properties.settings_from_props(bpy.context.scene.sdf_recon)
    assert core_settings.neural.epochs == 7 and core_settings.neural.lr == 1e-4
    nn.preset = "reference"
    assert nn.epochs == 100
    assert properties.settings_from_props(bpy.context.scene.sdf_recon).neural == \
        S.neural_preset("reference")


def test_a_decoder_that_cannot_be_saved_keeps_the_result_and_warns(bpy_clean, tmp_path):
    """Minutes of training are not thrown away for a read-only model folder: the mesh is made
    and the task carries the reason (the operator reports it as a WARNING)."""
    from blender_sdf_recon.blender import background
    from blender_sdf_recon.core import settings as S

    bpy = bpy_clean
    obj = sphere_object(bpy)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    settings = S.ReconstructionSettings(method="neural", resolution=24)
    settings.neural = S.neural_preset("fast", max_steps=30)
    settings.neural.save_model = str(blocker / "ball.pt")
    task = background.reconstruction(obj, settings)
    from blender_sdf_recon.core.progress import Progress

    result = task.run_blocking(Progress())
    assert result is bpy.data.objects["ball_neural"]
    assert "could not be saved" in task.warning and "not_a_folder" in task.warning
    assert background.reconstruction(obj, S.ReconstructionSettings()).warning == ""


@pytest.mark.slow
def test_comparison_shows_metrics_and_times_of_the_mesh_it_draws(bpy_clean, tmp_path):
    """Issue 11: Render Comparison's table showed dashes for an evaluated result and put the
    re-meshed face count beside the first mesh's training time."""
    from blender_sdf_recon.blender import figure, pipeline

    bpy = bpy_clean
    obj = sphere_object(bpy)
    st = neural_scene(bpy, obj, epochs=6)
    bpy.ops.sdf_recon.reconstruct()
    result = bpy.data.objects["ball_neural"]
    bpy.context.view_layer.objects.active = result
    st.reference_kind, st.sphere_radius, st.metric_samples = "SPHERE", 1.0, 5000
    assert bpy.ops.sdf_recon.evaluate() == {"FINISHED"}
    out = figure.figure_from_objects([obj], [result], tmp_path / "a.png", cell_size=64)
    row = out.rows[0].results[0]
    record = pipeline.result_record(result)
    assert row[3]["chamfer_l1_rel"] == record["metrics"]["chamfer_l1_rel"]
    assert row[2] == record["timings"]["total"]
    line = next(x for x in out.markdown.read_text().splitlines() if x.startswith("| ball |"))
    assert "–" not in line.split("|")[5]  # Chamfer-L1 column
    # re-meshed: no stale metrics, and the time of the re-mesh that made this mesh
    assert bpy.ops.sdf_recon.remesh(resolution=40) == {"FINISHED"}
    out = figure.figure_from_objects([obj], [result], tmp_path / "b.png", cell_size=64)
    record = pipeline.result_record(result)
    method, mesh, seconds, metrics = out.rows[0].results[0]
    assert metrics is None and mesh.num_faces == len(result.data.polygons)
    assert seconds == record["remesh_timings"]["40"]["total"] != record["timings"]["total"]
    assert pipeline.mesh_seconds(record)[1] == "Re-meshed at 40"
    # evaluating again brings the metrics back
    assert bpy.ops.sdf_recon.evaluate() == {"FINISHED"}
    assert "metrics_cleared" not in pipeline.result_record(result)
