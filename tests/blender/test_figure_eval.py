"""Evaluate in Blender (metrics, error attribute, colours) and comparison figures."""

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

pytestmark = pytest.mark.blender


def test_evaluate_operator_stores_metrics_and_colours(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import objects, pipeline
    from blender_sdf_recon.core.data import shapes

    p, n = shapes.sample("sphere", 3000, seed=4)
    src = objects.create_points_object("ball", p, n)
    st = bpy.context.scene.sdf_recon
    st.points_object, st.resolution = src, 48
    bpy.ops.sdf_recon.reconstruct()
    result = bpy.data.objects["ball_tangent"]
    bpy.context.view_layer.objects.active = result
    st.reference_kind, st.sphere_radius = "SPHERE", 1.0
    st.metric_samples, st.emd_samples = 20_000, 300
    assert bpy.ops.sdf_recon.evaluate() == {"FINISHED"}
    rec = pipeline.result_record(result)
    m = rec["metrics"]
    assert m["chamfer_l1_rel"] < 0.005 and m["fscore"] > 0.99 and m["emd"] is not None
    assert m["input_mean"] < 0.01  # the source points are found and scored too
    err = result.data.attributes["error"]
    assert err.domain == "POINT" and err.data_type == "FLOAT"
    values = np.empty(len(result.data.vertices), dtype=np.float32)
    err.data.foreach_get("value", values)
    radius = np.linalg.norm(np.array([v.co for v in result.data.vertices]), axis=1)
    np.testing.assert_allclose(values, np.abs(radius - 1.0), atol=1e-5)
    assert result.data.color_attributes.active_color.name == "error_color"
    # a wrong sphere makes large errors and the colours turn red
    st.sphere_radius = 1.2
    bpy.ops.sdf_recon.evaluate()
    col = np.empty(4 * len(result.data.vertices), dtype=np.float32)
    result.data.color_attributes["error_color"].data.foreach_get("color", col)
    assert col.reshape(-1, 4)[:, 0].mean() > 0.8
    # the record explains the result and can be loaded back into the panel
    st.resolution = 128
    assert bpy.ops.sdf_recon.use_result_settings() == {"FINISHED"}
    assert st.resolution == 48 and st.points_object == src


def test_evaluate_against_an_object_in_world_space(bpy_clean):
    bpy = bpy_clean
    from blender_sdf_recon.blender import evaluate, objects
    from blender_sdf_recon.core.meshing.mesh import icosphere

    ball = icosphere(4)
    import blender_sdf_recon.core as core

    a = objects.insert_mesh("a", core.Mesh(ball.vertices, ball.faces))
    b = objects.insert_mesh("b", core.Mesh(ball.vertices, ball.faces))
    b.location = (0.05, 0, 0)
    bpy.context.view_layer.update()
    ref, _ = objects.read_mesh(b, world=True), "b"
    m = evaluate.evaluate_object(a, ref, samples=20_000, emd_samples=0)
    assert m["hausdorff"] == pytest.approx(0.05, rel=0.05)


def test_evaluate_refuses_without_reference(bpy_clean):
    bpy = bpy_clean
    bpy.ops.mesh.primitive_cube_add()
    st = bpy.context.scene.sdf_recon
    st.reference_kind = "OBJECT"
    with pytest.raises(RuntimeError, match="reference object"):
        bpy.ops.sdf_recon.evaluate()


def _cells(png, boxes):
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return img, [[img[y0:y1, x0:x1] for (x0, y0, x1, y1) in row] for row in boxes]


@pytest.mark.slow
def test_figure_command_small(shared_data, tmp_path):
    # a Blender without torch (5.3 here) still makes figures: of the methods it can run
    from blender_sdf_recon.core.eval.report import METHOD_TITLES

    second = "neural" if importlib.util.find_spec("torch") else "poisson"
    out = tmp_path / "fig.png"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "blender_sdf_recon", "figure", "--inputs",
         str(shared_data("bunny-1000.pts")), str(shared_data("sphere.pts")), "--gt",
         str(shared_data("bunny_gt.ply")), "sphere", "--methods", "tangent", second,
         "--resolution", "32", "--cell-size", "96", "--samples", "5000", "--emd-samples", "200",
         "--preset", "custom", "--hidden-dim", "32", "--num-layers", "4", "--skip-layer", "2",
         "--epochs", "4", "--samples-per-point", "20", "--lr", "1e-3", "--lr-milestones", "",
         "--out", str(out), "-q"], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from PIL import Image

    png = Image.open(out)
    # a label column (at least 60 px) + 4 cells (points, tangent, second method, reference)
    assert png.size[0] == 60 + 4 * 96 and png.size[1] > 2 * 96
    md = (tmp_path / "fig.md").read_text()
    assert "Tangent plane" in md and METHOD_TITLES[second] in md and "bunny-1000" in md
    rows = list(__import__("csv").DictReader(open(tmp_path / "fig.csv")))
    assert len(rows) == 4 and all(float(r["chamfer_l1_rel"]) > 0 for r in rows)


def test_figure_from_files_cells_non_blank_and_methods_differ(bpy_clean, shared_data, tmp_path):
    from blender_sdf_recon.blender import figure
    from blender_sdf_recon.core import settings as S

    settings = S.ReconstructionSettings()
    settings.tangent.cutoff = 4.0
    out = figure.figure_from_files(
        [str(shared_data("sphere.pts"))], ["tangent", "tangent", "poisson"], ["sphere"],
        out=tmp_path / "f.png", resolution=24, settings=settings, cell_size=80, samples=3000,
        emd_samples=100, echo=None)
    img, cells = _cells(out.png, out.boxes)
    assert img.shape[1] == out.boxes[0][-1][2]  # the image ends with the last cell
    for cell in cells[0]:
        assert (cell.sum(axis=2) < 3 * 240).mean() > 0.02  # something drawn, not blank
    # points vs mesh vs reference: different pictures
    assert np.abs(cells[0][0] - cells[0][1]).mean() > 1.0
    assert np.abs(cells[0][1] - cells[0][4]).mean() > 0.5
    # the same method twice renders the same picture, and another method a different one
    same = np.abs(cells[0][1] - cells[0][2]).mean()
    other = np.abs(cells[0][1] - cells[0][3]).mean()
    assert same < 0.5 and other > max(4 * same, 0.3)
    assert out.csv.exists() and out.markdown.exists()
    # nothing is left behind in the file
    import bpy

    assert not [o for o in bpy.data.objects if o.name.startswith("fig_")]
    assert [s.name for s in bpy.data.scenes] == ["Scene"]


def test_render_comparison_operator(bpy_clean, shared_data, tmp_path):
    bpy = bpy_clean
    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    st = bpy.context.scene.sdf_recon
    st.resolution, st.figure_cell_size = 24, 64
    bpy.ops.sdf_recon.reconstruct()
    for o in bpy.data.objects:
        o.select_set(True)
    out = tmp_path / "cmp.png"
    assert bpy.ops.sdf_recon.render_comparison(filepath=str(out)) == {"FINISHED"}
    assert out.exists() and "cmp.png" in bpy.data.images
    assert sorted(o.name for o in bpy.data.objects) == ["sphere", "sphere_tangent"]


def test_cli_evaluate_json_keys(shared_data, tmp_path):
    from blender_sdf_recon import core
    from blender_sdf_recon.core.meshing.mesh import icosphere

    ball = icosphere(4)
    core.write_mesh(tmp_path / "ball.ply", core.Mesh(ball.vertices * 1.02, ball.faces))
    proc = subprocess.run([sys.executable, "-m", "blender_sdf_recon", "evaluate",
                           str(tmp_path / "ball.ply"), "--gt", "sphere", "--json", "--tau",
                           "0.5%", "--samples", "5000", "--emd-samples", "200"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)
    for key in ["chamfer_l1", "chamfer_l1_rel", "chamfer_l2", "chamfer_l2_rel",
                "normal_consistency", "fscore", "precision", "recall", "tau_rel", "hausdorff",
                "hausdorff_rel", "emd", "emd_rel"]:
        assert key in m, key
    assert m["tau_rel"] == pytest.approx(0.005)
    assert 0.01 < m["chamfer_l1"] < 0.03
    proc = subprocess.run([sys.executable, "-m", "blender_sdf_recon", "evaluate",
                           str(tmp_path / "ball.ply"), "--gt", "sphere:1,2"],
                          capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 1 and "sphere:cx,cy,cz,r" in proc.stderr


def test_the_error_colours_have_a_key_in_the_result_panel(bpy_clean, shared_data):
    """Evaluate paints the mesh blue (on the reference) through white (τ) to red (2τ and
    more); the Result panel shows that key with the distances."""
    bpy = bpy_clean
    from test_ui_draw import draw

    from blender_sdf_recon.blender import evaluate, pipeline
    from blender_sdf_recon.core.eval import metrics as M
    from blender_sdf_recon.ui import panels

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    st = bpy.context.scene.sdf_recon
    st.resolution = 32
    bpy.ops.sdf_recon.reconstruct()
    result = bpy.context.active_object
    log = draw(panels.SDF_RECON_PT_result, bpy.context)
    assert not any(kind == "label" and "diagonal" in text for kind, text in log)
    st.reference_kind, st.sphere_radius, st.metric_samples = "SPHERE", 1.0, 5000
    st.tau_percent = 2.0
    assert bpy.ops.sdf_recon.evaluate() == {"FINISHED"}
    record = pipeline.result_record(result)
    log = draw(panels.SDF_RECON_PT_result, bpy.context)
    labels = [text for kind, text in log if kind == "label"]
    assert "Colour: distance to reference" in labels
    # 2 % τ: white at 2 %, red from 4 % of the diagonal on
    assert "0% of diagonal" in labels and "2% of diagonal (τ)" in labels
    assert "≥ 4% of diagonal" in labels
    swatches = bpy.context.window_manager.sdf_recon_legend
    assert [("prop", f"c{i}") in log for i in range(5)] == [True] * 5
    # the swatches are the colours the mesh gets at those distances
    scale = record["error_scale"]
    for i, stop in enumerate(M.ERROR_LEGEND_STOPS):
        want = M.error_colors(np.array([stop * scale]), scale)[0]
        assert np.allclose(tuple(getattr(swatches, f"c{i}")), want, atol=1e-6)
    colors = np.array([c.color[:] for c in result.data.color_attributes["error_color"].data])
    errors = np.array([v.value for v in result.data.attributes["error"].data])
    assert np.allclose(colors, M.error_colors(errors, scale), atol=1e-5)
    assert evaluate.legend(record)[0][1] == tuple(swatches.c0)


def test_the_comparison_draws_evaluated_results_in_their_error_colours_with_the_key(
        bpy_clean, shared_data, tmp_path):
    bpy = bpy_clean
    from PIL import Image

    from blender_sdf_recon.blender import figure

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    st = bpy.context.scene.sdf_recon
    st.resolution = 24
    bpy.ops.sdf_recon.reconstruct()
    points, result = bpy.data.objects["sphere"], bpy.data.objects["sphere_tangent"]
    plain = figure.figure_from_objects([points], [result], tmp_path / "plain.png", cell_size=96)
    st.reference_kind, st.sphere_radius, st.metric_samples = "SPHERE", 0.9, 5000
    bpy.context.view_layer.objects.active = result
    assert bpy.ops.sdf_recon.evaluate() == {"FINISHED"}
    coloured = figure.figure_from_objects([points], [result], tmp_path / "colour.png",
                                          cell_size=96)
    a = np.asarray(Image.open(plain.png).convert("RGB")).astype(int)
    b = np.asarray(Image.open(coloured.png).convert("RGB")).astype(int)
    assert b.shape[0] > a.shape[0] and b.shape[1] == a.shape[1]  # the key under the grid
    x0, y0, x1, y1 = coloured.boxes[0][1]
    cell_a = a[y0:y1, x0:x1].reshape(-1, 3)
    cell_b = b[y0:y1, x0:x1].reshape(-1, 3)
    reddish = lambda px: ((px[:, 0] - px[:, 2]) > 60).sum()  # noqa: E731
    # a reference 10 % smaller: the surface is past 2τ from it, so red shows
    assert reddish(cell_b) > 50 and reddish(cell_a) == 0
    key = b[a.shape[0]:]  # the legend: blue through white to red
    assert ((key[:, :, 2] - key[:, :, 0]) > 60).any() and ((key[:, :, 0] - key[:, :, 2]) > 60
                                                          ).any()
    assert sorted(o.name for o in bpy.data.objects) == ["sphere", "sphere_tangent"]


def test_the_comparison_renders_a_cell_per_step_and_a_stop_leaves_nothing(bpy_clean,
                                                                          shared_data,
                                                                          tmp_path):
    """What the modal Render Comparison drives from its timer: one cell per step, and
    closing the steps part-way (ESC) removes the figure's scene and objects."""
    bpy = bpy_clean
    from blender_sdf_recon.blender import figure

    bpy.ops.sdf_recon.import_pts(filepath=str(shared_data("sphere.pts")))
    bpy.context.scene.sdf_recon.resolution = 24
    bpy.ops.sdf_recon.reconstruct()
    before = (sorted(o.name for o in bpy.data.objects), len(bpy.data.scenes),
              len(bpy.data.meshes), len(bpy.data.collections))
    steps = figure.figure_from_objects_steps([bpy.data.objects["sphere"]],
                                             [bpy.data.objects["sphere_tangent"]],
                                             tmp_path / "c.png", cell_size=64)
    seen = [next(steps)]
    assert seen == [(0, 2)] and len(bpy.data.scenes) == before[1] + 1
    steps.close()
    after = (sorted(o.name for o in bpy.data.objects), len(bpy.data.scenes),
             len(bpy.data.meshes), len(bpy.data.collections))
    assert after == before and not (tmp_path / "c.png").exists()
    steps = figure.figure_from_objects_steps([bpy.data.objects["sphere"]],
                                             [bpy.data.objects["sphere_tangent"]],
                                             tmp_path / "c.png", cell_size=64)
    progress = []
    try:
        while True:
            progress.append(next(steps))
    except StopIteration as stop:
        out = stop.value
    assert progress == [(0, 2), (1, 2)] and out.png.exists()
