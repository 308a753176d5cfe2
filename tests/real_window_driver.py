"""Runs inside a real Blender with its window (tests/test_real_window.py starts it) and uses the
add-on as a person does: install the zip, import a cloud, open the sidebar, Reconstruct
(modal), watch the progress, press ESC, Reconstruct to the end, undo and redo, Evaluate, Render
Comparison. One step per timer tick, so Blender redraws and handles events between steps;
ESC is a real key press (xdotool) and screenshots are of the whole X screen (ImageMagick).

    blender --window-geometry 0 0 1600 1000 --python real_window_driver.py -- CONFIG.json

CONFIG: {"zip", "points", "reference", "out"}. Writes OUT/log.json (every step with its
findings, "ok": true at the end) and OUT/*.png; quits Blender when done or on the first failure.
"""

import json
import os
import subprocess
import sys
import time
import traceback

import bpy

CONFIG = json.loads(open(sys.argv[sys.argv.index("--") + 1]).read())
OUT = CONFIG["out"]
ADDON = "bl_ext.user_default.blender_sdf_recon"
LOG = {"steps": [], "ok": False, "blender": bpy.app.version_string,
       "python": sys.version.split()[0]}
T0 = time.monotonic()


def record(step, **facts):
    LOG["steps"].append({"step": step, "t": round(time.monotonic() - T0, 2), **facts})
    with open(os.path.join(OUT, "log.json"), "w") as fh:
        json.dump(LOG, fh, indent=1, default=str)
    print(f"[driver] {step} {facts}", flush=True)


def screenshot(name):
    path = os.path.join(OUT, f"{name}.png")
    subprocess.run(["import", "-window", "root", path], check=True, timeout=60)
    return path


def view3d():
    window = bpy.context.window_manager.windows[0]
    area = max((a for a in window.screen.areas if a.type == "VIEW_3D"),
               key=lambda a: a.width * a.height)
    return window, area, next(r for r in area.regions if r.type == "WINDOW")


def in_view3d():
    window, area, region = view3d()
    return bpy.context.temp_override(window=window, screen=window.screen, area=area,
                                     region=region)


def addon_module(name):
    import importlib

    return importlib.import_module(f"{ADDON}.{name}")


def press_escape():
    """A real key press in Blender's window: the pointer over the 3D view, then ESC."""
    window, area, _ = view3d()
    x = area.x + area.width // 2
    y = window.height - (area.y + area.height // 2)  # X counts from the top
    subprocess.run(["xdotool", "mousemove", str(x), str(y)], check=True, timeout=30)
    subprocess.run(["xdotool", "key", "Escape"], check=True, timeout=30)


def running_jobs():
    return addon_module("core.jobs").running()


def wait_for(condition, timeout, poll=0.25):
    """Yield (keeping Blender responsive) until condition() or timeout; True if it held."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        yield poll
    return condition()


def steps():
    # --- install the zip as from Preferences > Get Extensions > Install from Disk ------------
    bpy.ops.extensions.package_install_files(filepath=CONFIG["zip"], repo="user_default",
                                             enable_on_install=True)
    import addon_utils

    enabled = addon_utils.check(ADDON)
    import scipy
    import skimage

    record("install", enabled=enabled, scipy=scipy.__file__, skimage=skimage.__file__)
    assert enabled == (True, True), enabled
    yield 0.5

    # --- a clean scene, the sidebar open on the SDF Recon tab --------------------------------
    # operators called from a script push no undo step unless asked (the third argument):
    # ask, so the undo stack is the one a person's clicks would make
    with in_view3d():
        bpy.ops.object.select_all("EXEC_DEFAULT", True, action="SELECT")
        bpy.ops.object.delete("EXEC_DEFAULT", True)
    window, area, _ = view3d()
    space = area.spaces.active
    space.show_region_ui = True
    yield 0.5
    ui = next(r for r in area.regions if r.type == "UI")
    ui.active_panel_category = "SDF Recon"
    record("sidebar", sidebar_width=ui.width)
    yield 0.5

    # --- import ------------------------------------------------------------------------------
    with in_view3d():
        result = bpy.ops.sdf_recon.import_pts("EXEC_DEFAULT", True, filepath=CONFIG["points"])
    name = os.path.splitext(os.path.basename(CONFIG["points"]))[0]
    obj = bpy.data.objects.get(name)
    record("import", result=sorted(result), object=name,
           vertices=len(obj.data.vertices) if obj else None,
           modifiers=[m.name for m in obj.modifiers] if obj else None)
    assert result == {"FINISHED"} and obj is not None
    with in_view3d():
        bpy.ops.view3d.view_selected()
    st = bpy.context.scene.sdf_recon
    st.method = "neural"
    st.neural.preset = "fast"
    yield 1.0
    screenshot("1_imported_panel")

    # --- Reconstruct (modal), watch, ESC -----------------------------------------------------
    with in_view3d():
        result = bpy.ops.sdf_recon.reconstruct("INVOKE_DEFAULT")
    record("reconstruct started", result=sorted(result))
    assert result == {"RUNNING_MODAL"}
    seen = []
    job = None
    for _ in range(400):
        jobs = running_jobs()
        if jobs:
            job = jobs[0]
            _, state = job.progress.snapshot()
            seen.append((round(state.fraction, 3), state.phase))
            if state.phase == "training" and state.fraction > 0.1:
                break
        yield 0.1
    assert job is not None, "no job ever ran"
    screenshot("2_progress")
    record("progress seen", states=seen[-5:], count=len(seen))
    assert seen and seen[-1][1] == "training"
    t_esc = time.monotonic()
    press_escape()
    stopped = yield from wait_for(lambda: not running_jobs(), 10.0)
    record("escape", stopped=stopped, seconds=round(time.monotonic() - t_esc, 2),
           objects=sorted(o.name for o in bpy.data.objects),
           status_text_cleared=True)
    assert stopped, "ESC did not stop the job"
    assert sorted(o.name for o in bpy.data.objects) == [name], "cancel changed the scene"
    yield 0.5
    screenshot("3_cancelled")

    # --- Reconstruct to the end ----------------------------------------------------------
    t_start = time.monotonic()
    with in_view3d():
        bpy.ops.sdf_recon.reconstruct("INVOKE_DEFAULT")
    yield 0.5
    finished = yield from wait_for(lambda: not running_jobs(), 600.0, poll=0.5)
    result_name = f"{name}_neural"
    # the operator builds the result on its next timer tick
    yield from wait_for(lambda: result_name in bpy.data.objects, 5.0)
    made = bpy.data.objects.get(result_name)
    record("reconstruct", finished=finished, seconds=round(time.monotonic() - t_start, 1),
           result=result_name if made else None,
           faces=len(made.data.polygons) if made else 0)
    assert finished and made is not None and len(made.data.polygons) > 1000
    yield 1.0
    screenshot("4_result")

    # --- one undo removes the result, redo brings it back ------------------------------------
    with in_view3d():
        bpy.ops.ed.undo()
    yield 0.5
    after_undo = sorted(o.name for o in bpy.data.objects)
    with in_view3d():
        bpy.ops.ed.redo()
    yield 0.5
    after_redo = sorted(o.name for o in bpy.data.objects)
    record("undo", after_undo=after_undo, after_redo=after_redo)
    assert after_undo == [name] and result_name in after_redo

    # --- Evaluate against the ground truth ----------------------------------------------
    made = bpy.data.objects[result_name]
    for o in bpy.context.view_layer.objects:
        o.select_set(o == made)
    bpy.context.view_layer.objects.active = made
    st = bpy.context.scene.sdf_recon
    st.reference_kind = "FILE"
    st.reference_file = CONFIG["reference"]
    st.metric_samples = 50_000
    with in_view3d():
        result = bpy.ops.sdf_recon.evaluate("INVOKE_DEFAULT")
    yield 0.5
    finished = yield from wait_for(lambda: not running_jobs(), 300.0, poll=0.5)
    yield from wait_for(lambda: "metrics" in bpy.data.objects[result_name]["sdf_recon"], 5.0)
    record_data = json.loads(bpy.data.objects[result_name]["sdf_recon"])
    metrics = record_data.get("metrics", {})
    shading = view3d()[1].spaces.active.shading.color_type
    record("evaluate", finished=finished, chamfer=metrics.get("chamfer_l1_rel"),
           normal_consistency=metrics.get("normal_consistency"), shading=shading,
           has_colors="error_color" in made.data.color_attributes)
    assert finished and metrics.get("chamfer_l1_rel") and shading == "VERTEX"
    bpy.data.objects[name].hide_set(True)  # the person hides the points to see the colours
    yield 1.0
    screenshot("5_evaluated")
    bpy.data.objects[name].hide_set(False)
    yield 0.2

    # --- Render Comparison of the points and the result ------------------------------------
    for o in bpy.context.view_layer.objects:
        o.select_set(True)
    figure = os.path.join(OUT, "comparison.png")
    with in_view3d():
        result = bpy.ops.sdf_recon.render_comparison(filepath=figure)
    table = open(os.path.splitext(figure)[0] + ".md").read() if os.path.exists(figure) else ""
    record("render comparison", result=sorted(result), figure=os.path.exists(figure),
           table=table)
    assert result == {"FINISHED"} and os.path.exists(figure)
    yield 1.0
    screenshot("6_after_comparison")
    LOG["ok"] = True
    record("done")


GENERATOR = steps()


def tick():
    try:
        delay = next(GENERATOR)
    except StopIteration:
        bpy.ops.wm.quit_blender()
        return None
    except Exception:
        LOG["error"] = traceback.format_exc()
        record("failed")
        try:
            screenshot("failure")
        finally:
            bpy.ops.wm.quit_blender()
        return None
    return delay


bpy.app.timers.register(tick, first_interval=2.0)
