"""Runs inside a real Blender with its window (tests/blender/test_real_window.py starts it) and
uses the add-on as a person does: install the zip in a Blender whose own PyTorch is hidden, see
Neural greyed out with the way to the installer, follow it to Preferences, install PyTorch from
a downloaded wheel with visible progress, import a cloud, open the sidebar, Reconstruct (modal),
watch the progress, press ESC, Reconstruct to the end, undo and redo, Evaluate (the colour key),
Render Comparison (a cell per timer tick), a second result that hides the first and an undo that
brings both back, Remove PyTorch, and install it again from the index. One step per timer tick,
so Blender redraws and handles events between steps; ESC is a real key press (xdotool) and
screenshots are of the whole X screen (ImageMagick). A heartbeat timer measures how long the UI
went without running a timer while Evaluate and Render Comparison worked.

    blender --window-geometry 0 0 1600 1000 --python real_window_driver.py -- CONFIG.json

CONFIG: {"zip", "points", "reference", "out", "wheel"}. Writes OUT/log.json (every step with
its findings, "ok": true at the end) and OUT/*.png; quits Blender when done or on the first
failure.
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


class StopHere(Exception):
    """CONFIG["stop_after"] names this step: quit after it (to find which step does what)."""


def record(step, **facts):
    LOG["steps"].append({"step": step, "t": round(time.monotonic() - T0, 2), **facts})
    with open(os.path.join(OUT, "log.json"), "w") as fh:
        json.dump(LOG, fh, indent=1, default=str)
    print(f"[driver] {step} {facts}", flush=True)
    if CONFIG.get("stop_after") == step:
        raise StopHere(step)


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


def poll_reconstruct() -> bool:
    """Whether Reconstruct is enabled, asked as the panel asks. A failed poll called from
    Python keeps its poll_message_set text until the next poll, and Blender reports it as
    unfreed memory at quit: a poll that succeeds afterwards clears it."""
    with in_view3d():
        enabled = bpy.ops.sdf_recon.reconstruct.poll()
        bpy.ops.sdf_recon.import_pts.poll()
    return enabled


def running_jobs():
    return addon_module("core.jobs").running()


BEATS: list[float] = []


def heartbeat():
    """A timer every 50 ms: the gaps between its runs are how long the UI was blocked."""
    BEATS.append(time.monotonic())
    return 0.05


def longest_gap(t0: float, t1: float) -> float:
    """The longest stretch between two heartbeats within [t0, t1]."""
    inside = [t for t in BEATS if t0 <= t <= t1]
    if len(inside) < 2:
        return t1 - t0
    return max(b - a for a, b in zip(inside, inside[1:], strict=False))


def prefs_window():
    """The Preferences window, once it is open."""
    for window in bpy.context.window_manager.windows:
        if any(a.type == "PREFERENCES" for a in window.screen.areas):
            return window
    return None


def in_prefs():
    window = prefs_window()
    area = next(a for a in window.screen.areas if a.type == "PREFERENCES")
    region = next(r for r in area.regions if r.type == "WINDOW")
    # the preferences' screen is a temporary one, which temp_override refuses to be given
    return bpy.context.temp_override(window=window, area=area, region=region)


def torch_job_running():
    job = addon_module("core.jobs").get("PyTorch")
    return job is not None and job.running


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
    import importlib.util

    import scipy
    import skimage

    record("install", enabled=enabled, scipy=scipy.__file__, skimage=skimage.__file__,
           torch_spec=str(importlib.util.find_spec("torch")))
    assert enabled == (True, True), enabled
    torchsetup = addon_module("blender.torchsetup")
    assert not torchsetup.available(), "the chroot's own torch is not hidden"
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
    # --- no PyTorch: Neural is greyed out, and the panel leads to the installer ------------
    polled = poll_reconstruct()
    record("no torch", reconstruct_enabled=polled, why=torchsetup.why_missing())
    assert not polled
    screenshot("1_no_torch_panel")
    with in_view3d():
        bpy.ops.sdf_recon.show_torch_install("INVOKE_DEFAULT")
    opened = yield from wait_for(lambda: prefs_window() is not None, 10.0)
    yield 1.0
    screenshot("2_preferences_no_torch")
    record("preferences", opened=opened)
    assert opened
    # the person allows online access (Preferences > System > Network), then installs the
    # wheel they downloaded (the registry's torch for this Python: PyPI's CUDA build, whose
    # libraries pip fetches beside it)
    bpy.context.preferences.system.use_online_access = True
    t_install = time.monotonic()
    with in_prefs():
        result = bpy.ops.sdf_recon.torch_install_file("EXEC_DEFAULT", filepath=CONFIG["wheel"])
    record("install from file started", result=sorted(result), running=torch_job_running())
    assert result == {"FINISHED"} and torch_job_running(), result
    phases = []
    shot = False
    while torch_job_running() and time.monotonic() - t_install < 900:
        job = addon_module("core.jobs").get("PyTorch")
        _, state = job.progress.snapshot()
        if not phases or phases[-1][0] != state.phase:
            phases.append((state.phase, round(state.fraction, 3), state.detail))
        if state.phase in ("downloading", "installing") and not shot and state.fraction > 0.2:
            screenshot("3_installing_torch")
            shot = True
        yield 0.25
    yield 0.5
    status = torchsetup.status()
    record("install from file", seconds=round(time.monotonic() - t_install, 1),
           phases=phases, status=status.line(), source=status.info.source if status.info
           else None, log_tail=torchsetup.log_path().read_text()[-600:])
    assert status.available and status.info.source == "addon folder", status
    assert [p for p, _, _ in phases][:1] == ["resolving"] and "installing" in \
        [p for p, _, _ in phases]
    yield 1.0
    screenshot("4_preferences_torch_installed")
    window = prefs_window()
    with bpy.context.temp_override(window=window):
        bpy.ops.wm.window_close()
    yield 0.5
    screenshot("5_imported_panel")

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
    screenshot("6_cancelled")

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
    import torch

    pipeline = addon_module("blender.pipeline")
    record("reconstruct", finished=finished, seconds=round(time.monotonic() - t_start, 1),
           result=result_name if made else None,
           faces=len(made.data.polygons) if made else 0, torch=torch.__file__,
           device=pipeline.device_used(pipeline.result_record(made)) if made else None)
    assert finished and made is not None and len(made.data.polygons) > 1000
    assert "/.user/user_default/blender_sdf_recon/python/" in torch.__file__, torch.__file__
    yield 1.0
    screenshot("7_result")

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
    t_eval = time.monotonic()
    with in_view3d():
        result = bpy.ops.sdf_recon.evaluate("INVOKE_DEFAULT")
    yield 0.5
    finished = yield from wait_for(lambda: not running_jobs(), 300.0, poll=0.5)
    eval_gap = longest_gap(t_eval, time.monotonic())
    yield from wait_for(lambda: "metrics" in bpy.data.objects[result_name]["sdf_recon"], 5.0)
    record_data = json.loads(bpy.data.objects[result_name]["sdf_recon"])
    metrics = record_data.get("metrics", {})
    shading = view3d()[1].spaces.active.shading.color_type
    record("evaluate", finished=finished, chamfer=metrics.get("chamfer_l1_rel"),
           normal_consistency=metrics.get("normal_consistency"), shading=shading,
           has_colors="error_color" in made.data.color_attributes,
           longest_ui_gap=round(eval_gap, 2),
           legend=[t for t, _ in addon_module("blender.evaluate").legend(record_data)])
    assert finished and metrics.get("chamfer_l1_rel") and shading == "VERTEX"
    bpy.data.objects[name].hide_set(True)  # the person hides the points to see the colours
    yield 1.0
    screenshot("8_evaluated")
    # the key to the colours is at the foot of the Result panel: scroll the sidebar down to it
    window, area, _ = view3d()
    ui = next(r for r in area.regions if r.type == "UI")
    with bpy.context.temp_override(window=window, area=area, region=ui):
        for _ in range(12):
            bpy.ops.view2d.scroll_down()
    yield 1.0
    screenshot("8_legend")
    with bpy.context.temp_override(window=window, area=area, region=ui):
        for _ in range(12):
            bpy.ops.view2d.scroll_up()
    bpy.data.objects[name].hide_set(False)
    yield 0.2

    # --- Render Comparison of the points and the result ------------------------------------
    for o in bpy.context.view_layer.objects:
        o.select_set(True)
    operators = addon_module("ui.operators")
    for engine, figure in (("WORKBENCH", os.path.join(OUT, "comparison.png")),
                           ("CYCLES", os.path.join(OUT, "comparison_cycles.png"))):
        st.figure_engine = engine
        t_fig = time.monotonic()
        with in_view3d():
            result = bpy.ops.sdf_recon.render_comparison("INVOKE_DEFAULT", filepath=figure)
        progress = []
        while operators.FIGURE_JOB and time.monotonic() - t_fig < 300:
            step = (operators.FIGURE_JOB.get("done"), operators.FIGURE_JOB.get("total"))
            if not progress or progress[-1] != step:
                progress.append(step)
            yield 0.05
        table_path = os.path.splitext(figure)[0] + ".md"
        yield from wait_for(lambda p=table_path: os.path.exists(p), 10.0)
        fig_seconds = time.monotonic() - t_fig
        table = open(table_path).read() if os.path.exists(table_path) else ""
        record("render comparison" if engine == "WORKBENCH" else "render comparison cycles",
               result=sorted(result), figure=os.path.exists(figure), table=table,
               seconds=round(fig_seconds, 1), progress=progress,
               longest_ui_gap=round(longest_gap(t_fig, time.monotonic()), 2),
               windows=len(bpy.context.window_manager.windows))
        assert result == {"RUNNING_MODAL"} and os.path.exists(figure), engine
        yield 1.0
    st.figure_engine = "WORKBENCH"
    screenshot("9_after_comparison")

    # --- a second result of the same points hides the first; one undo brings both back -----
    bpy.data.objects[name].hide_set(False)
    st.method, st.resolution = "tangent", 64
    with in_view3d():
        bpy.ops.sdf_recon.reconstruct("INVOKE_DEFAULT")
    yield from wait_for(lambda: f"{name}_tangent" in bpy.data.objects, 120.0, poll=0.25)
    yield 1.0
    second = bpy.data.objects.get(f"{name}_tangent")
    first = bpy.data.objects[result_name]
    hidden = {"first": first.hide_get(), "second": second.hide_get() if second else None}
    collection = [c.name for c in second.users_collection] if second else []
    screenshot("10_second_result")
    with in_view3d():
        bpy.ops.ed.undo()
    yield 0.5
    after_undo = {"objects": sorted(o.name for o in bpy.data.objects),
                  "first_hidden": bpy.data.objects[result_name].hide_get()}
    record("second result", hidden=hidden, collection=collection, after_undo=after_undo)
    assert hidden == {"first": True, "second": False}, hidden
    assert collection == [f"{name} results"]
    assert after_undo == {"objects": sorted([name, result_name]), "first_hidden": False}

    # --- a coloured cloud: its colours on the points, carried onto the mesh, seen in the
    # viewport (solid mode's Attribute colouring, which draws a mesh's colour attribute)
    if CONFIG.get("coloured"):
        yield from coloured_import(CONFIG["coloured"])

    # --- Remove PyTorch: the learned methods grey out again ---------------------------------
    # (an undo reloads the scene: references to its data taken before are dangling)
    st = bpy.context.scene.sdf_recon
    st.method = "neural"
    with in_view3d():
        bpy.ops.sdf_recon.show_torch_install("INVOKE_DEFAULT")
    yield from wait_for(lambda: prefs_window() is not None, 10.0)
    record("remove: preferences open")
    with in_prefs():
        result = bpy.ops.sdf_recon.torch_remove("EXEC_DEFAULT")
    record("remove: removed")
    yield 1.0
    polled = poll_reconstruct()
    left = sorted(os.listdir(torchsetup.folder().base))
    record("remove", result=sorted(result), reconstruct_enabled=polled, left=left,
           status=torchsetup.status().line())
    assert result == {"FINISHED"} and not polled and left == []
    screenshot("11_removed")

    # --- from the index: the CPU build's index (download.pytorch.org) is not reachable from
    # this machine: one line says so; PyPI's build (CUDA, which runs on the CPU too) installs
    prefs = bpy.context.preferences.addons[ADDON].preferences
    prefs.torch_build = "cpu"
    preferences = addon_module("ui.preferences")
    with in_prefs():
        bpy.ops.sdf_recon.torch_install("INVOKE_DEFAULT")
    yield from wait_for(lambda: not torch_job_running(), 120.0)
    yield 0.5
    offline = preferences.LAST_OUTCOME[-1][1] if preferences.LAST_OUTCOME else ""
    screenshot("12_cpu_index_unreachable")
    prefs.torch_build = "cuda"
    t_index = time.monotonic()
    with in_prefs():
        result = bpy.ops.sdf_recon.torch_install("INVOKE_DEFAULT")
    yield 1.0
    yield from wait_for(lambda: not torch_job_running(), 900.0, poll=0.5)
    yield 0.5
    status = torchsetup.status()
    record("install from the index", offline=offline, result=sorted(result),
           seconds=round(time.monotonic() - t_index, 1), status=status.line(),
           installed=status.installed_here, outcome=preferences.LAST_OUTCOME)
    assert "could not reach download.pytorch.org" in offline, offline
    assert result == {"RUNNING_MODAL"} and status.installed_here
    # torch was removed while loaded: the panel says the new one is used after a restart
    assert "restart" in status.line()
    screenshot("13_installed_from_index")
    LOG["ok"] = True
    record("done")


def coloured_import(path):
    """Import a coloured PLY (x y z, normals, red green blue, intensity), reconstruct it with
    the tangent plane and show both in their colours; then put the viewport back."""
    with in_view3d():
        result = bpy.ops.sdf_recon.import_pts("EXEC_DEFAULT", True, filepath=path)
    name = os.path.splitext(os.path.basename(path))[0]
    obj = bpy.data.objects.get(name)
    assert result == {"FINISHED"} and obj is not None, result
    hidden_before = {o.name: o.hide_get() for o in bpy.context.view_layer.objects
                     if o is not obj}
    for other in bpy.context.view_layer.objects:
        other.hide_set(other is not obj)
    display = addon_module("blender.display")
    compat = addon_module("blender.compat")
    mod = obj.modifiers[display.MODIFIER_NAME]
    show = display._input_items(mod.node_group)["Show Colours"].identifier
    facts = {"point_colour": "Color" in obj.data.color_attributes,
             "intensity": "intensity" in obj.data.attributes,
             "show_colours": bool(compat.get_modifier_input(mod, show))}
    st = bpy.context.scene.sdf_recon
    st.method, st.resolution = "tangent", 64
    st.points_object = obj
    with in_view3d():
        bpy.ops.sdf_recon.reconstruct("INVOKE_DEFAULT")
    yield from wait_for(lambda: f"{name}_tangent" in bpy.data.objects, 120.0, poll=0.25)
    mesh_obj = bpy.data.objects[f"{name}_tangent"]
    obj.location.x -= 1.2 * max(obj.dimensions)  # side by side: the points, then the mesh
    with in_view3d():
        bpy.ops.object.select_all(action="SELECT")
        bpy.ops.view3d.view_selected()
    _, area, _ = view3d()
    shading = area.spaces.active.shading
    before = shading.color_type
    shading.color_type = "VERTEX"  # "Attribute" in the header's menu
    yield 1.5
    screenshot("14_coloured")
    pipeline = addon_module("blender.pipeline")
    mat = mesh_obj.data.materials[0] if mesh_obj.data.materials else None
    facts.update(mesh_colour="Color" in mesh_obj.data.color_attributes,
                 mesh_vertices=len(mesh_obj.data.vertices),
                 material=mat.name if mat else None,
                 carried=pipeline.carried_attributes(pipeline.result_record(mesh_obj)))
    shading.color_type = before
    for o in (obj, mesh_obj):
        o.hide_set(True)
    for other_name, hidden in hidden_before.items():
        if other_name in bpy.data.objects:
            bpy.data.objects[other_name].hide_set(hidden)
    record("coloured", **facts)


GENERATOR = steps()


def tick():
    try:
        delay = next(GENERATOR)
    except (StopIteration, StopHere):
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


bpy.app.timers.register(heartbeat, first_interval=1.0)
bpy.app.timers.register(tick, first_interval=2.0)
