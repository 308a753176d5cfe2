"""The N-panel: View3D > Sidebar > SDF Recon."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..blender import pipeline, shapespace
from ..core import jobs, methods
from ..core import settings as S
from . import operators, preferences, properties
from .drawing import draw_job, job_lines, wrapped  # noqa: F401  (job_lines: tests read it)

#: what fits the default sidebar width at the default UI scale, read off screenshots of
#: Debian's Blender 4.3 under Xvfb (tests/blender/test_real_window.py): characters on a full-width
#: line ("Grid 128 x 128 x 112, about 29.9 MB" fit with its icon), in the label column of a
#: split row ("Resolution" fits), and on one of two buttons side by side with an icon
#: ("Estimate Normals" was cut after 13)
FULL_LINE_CHARS = 35
SPLIT_LABEL_CHARS = 12
HALF_BUTTON_CHARS = 11


def _draw_fields(layout, pg, cls, advanced: bool, skip=()):
    """A settings dataclass's fields: menus in the split layout (their labels are short);
    numbers and switches with the label inside the field, which has the whole width, so long
    names such as "Cut-off Margin (voxels)" are not cut."""
    for f, meta in S.iter_fields(cls):
        if not meta.get("ui", True) or f.name in skip:
            continue
        if bool(meta.get("advanced")) != advanced:
            continue
        if meta.get("choices"):
            layout.prop(pg, f.name)
        else:
            col = layout.column()
            col.use_property_split = False
            col.prop(pg, f.name)


def _draw_method(layout, st, advanced: bool) -> None:
    """The chosen method's own settings (its registry record's dataclass)."""
    method = methods.REGISTRY.get(st.method)
    group = getattr(st, st.method, None) if method is not None else None
    if group is not None and method.settings is not None:
        _draw_fields(layout, group, method.settings, advanced=advanced)


def grid_estimate(obj, st) -> str:
    """'Grid 128×120×100, about 40 MB' for the chosen object, from its bounding box (cheap
    enough to compute on every redraw)."""
    import numpy as np

    from ..core.errors import SDFReconError
    from ..core.meshing import budget
    from ..core.meshing import grid as gridmod
    if obj is None or obj.type != "MESH" or not len(obj.data.vertices):
        return ""
    corners = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
    settings = properties.settings_from_props(st)
    method = methods.REGISTRY.get(st.method)
    n = len(obj.data.vertices)
    try:
        settings = budget.resolved(settings, corners, n)
        if method is not None and method.grid is not None:
            g = method.grid(corners, settings, np.zeros(3))
        else:
            g = gridmod.make_grid(corners, settings.resolution, st.padding)
    except SDFReconError:
        return ""
    cells = "×".join(str(c) for c in g.cells)
    stages = budget.estimate_job(n, g, settings)
    mem = gridmod.format_bytes(gridmod.job_total(stages))
    if not st.resolution:  # the automatic choice (short: the sidebar is narrow)
        return f"Auto grid {cells}, ~{mem}"
    return f"Grid {cells}, about {mem}"


class SDF_RECON_PT_main(bpy.types.Panel):
    bl_label = "SDF Reconstruction"
    bl_idname = "SDF_RECON_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SDF Recon"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        st = context.scene.sdf_recon
        layout.prop(st, "points_object")
        obj = operators.target_object(context)
        if st.points_object is None and obj is not None:
            layout.label(text=f"Using active: {obj.name}", icon="OBJECT_DATA")
        layout.prop(st, "method")
        method = methods.REGISTRY.get(st.method)
        missing = preferences.missing_modules(method) if method is not None else []
        if missing:
            # the method's name is in the menu just above; a long one ("Shape As Points")
            # would push the line past the sidebar's width
            draw_missing(layout, missing)
        layout.prop(st, "resolution")
        layout.prop(st, "padding")
        estimate = grid_estimate(obj, st)
        if estimate:
            layout.label(text=estimate, icon="MEMORY")
        layout.prop(st, "normals")
        switch = layout.column()
        switch.use_property_split = False  # its label is longer than the split's column
        switch.prop(st, "remove_outliers")
        switch.prop(st, "hide_older_results")
        row = layout.row(align=True)
        row.operator(operators.SDF_RECON_OT_estimate_normals.bl_idname, text="Estimate",
                     icon="NORMALS_VERTEX")
        row.operator(operators.SDF_RECON_OT_repair_normals.bl_idname, text="Repair",
                     icon="MOD_NORMALEDIT")
        if (obj is not None and "normal" not in obj.data.attributes and not obj.data.polygons
                and (method is None or method.needs_normals)):
            layout.label(text="No normals: estimate them, or set Normals to Estimate",
                         icon="ERROR")
        _draw_method(layout, st, advanced=False)
        layout.prop(st, "seed")

        batch = jobs.get(pipeline.BATCH_KEY)
        job = jobs.get(obj.name) if obj is not None else None
        if batch is not None and batch.running:
            draw_job(layout.column(), batch)
        elif job is not None and job.running:
            draw_job(layout.column(), job)
        else:
            col = layout.column(align=True)
            col.operator(operators.SDF_RECON_OT_reconstruct.bl_idname, icon="MESH_ICOSPHERE")
            count = len(operators.points_objects(context))
            if count > 1:
                # its own line under Reconstruct: side by side, half the width would cut it
                col.operator(operators.SDF_RECON_OT_reconstruct_selected.bl_idname,
                             text=f"Reconstruct Selected ({count})", icon="MOD_ARRAY")


def draw_missing(layout, missing: list[str]) -> None:
    """What a method or panel lacks, and the button that leads to the cure."""
    col = layout.column(align=True)
    col.label(text=f"Needs {', '.join(missing)} (not installed)", icon="ERROR")
    if "PyTorch" in missing:
        col.operator("sdf_recon.show_torch_install", text="Install PyTorch…",
                     icon="PREFERENCES")


class _SubPanel:
    """Where every sub-panel of the main panel lives."""

    bl_parent_id = "SDF_RECON_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SDF Recon"

    def split_layout(self):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        return layout


#: the icon of an object's line in the Last Batch panel, by its outcome
BATCH_ICONS = {"done": "CHECKMARK", "failed": "ERROR", "cancelled": "CANCEL",
               "not started": "CANCEL"}


class SDF_RECON_PT_batch(_SubPanel, bpy.types.Panel):
    """The last Reconstruct Selected: one line per object, done (faces, seconds) or why not."""

    bl_label = "Last Batch"

    @classmethod
    def poll(cls, context):
        return pipeline.batch_summary(context.scene) is not None

    def draw(self, context):
        summary = pipeline.batch_summary(context.scene) or {}
        col = self.layout.column(align=True)
        col.label(text=summary.get("headline", ""))
        for item in summary.get("items", []):
            wrapped(col, item.get("line", ""), FULL_LINE_CHARS,
                    icon=BATCH_ICONS.get(item.get("status"), "DOT"))


class SDF_RECON_PT_advanced(_SubPanel, bpy.types.Panel):
    bl_label = "Advanced"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.split_layout()
        st = context.scene.sdf_recon
        _draw_fields(layout, st, S.ReconstructionSettings, advanced=True)
        _draw_method(layout.column(), st, advanced=True)


class SDF_RECON_PT_result(_SubPanel, bpy.types.Panel):
    bl_label = "Result"

    @classmethod
    def poll(cls, context):
        return pipeline.result_record(context.active_object) is not None

    def draw(self, context):
        layout = self.layout
        obj = context.active_object
        rec = pipeline.result_record(obj)
        col = layout.column(align=True)
        method = rec.get("method", "?")
        col.label(text=f"{S.METHOD_LABELS.get(method, method)} from {rec.get('source_object')}")
        col.label(text=f"{rec.get('vertices', 0):,} vertices, {rec.get('faces', 0):,} faces")
        seconds, what = pipeline.mesh_seconds(rec)
        if seconds is not None:
            col.label(text=f"{what} in {seconds:.2f} s")
        ran_on = pipeline.device_used(rec)
        if ran_on:
            col.label(text=f"Ran on {ran_on}")
        for line in cleaning_lines(rec.get("stats", {}).get("cleaning", {})):
            col.label(text=line)
        for line in prior_lines(rec.get("stats", {}).get("prior", {})):
            col.label(text=line)
        carried = pipeline.carried_attributes(rec)
        if carried:
            names = " and ".join({"color": "colour"}.get(n, n) for n in carried)
            col.label(text=f"Carried {names}", icon="COLOR")
        if rec.get("model_path"):
            row = layout.row(align=True)
            row.prop(context.scene.sdf_recon, "remesh_resolution", text="")
            row.operator(operators.SDF_RECON_OT_remesh.bl_idname, icon="FILE_REFRESH")
            col = layout.column(align=True)
            col.label(text="Decoder file:", icon="FILE")
            col.label(text=Path(rec["model_path"]).name)
        job = jobs.get(obj.name)
        if job is not None and job.running:
            draw_job(layout.column(), job)
        metrics = rec.get("metrics")
        if metrics:
            box = layout.box()
            box.label(text=f"Against {rec.get('reference', 'reference')}:")
            for line in _metric_lines(metrics):
                box.label(text=line)
            draw_legend(layout, context, rec)
        elif rec.get("metrics_cleared"):
            layout.label(text="Re-meshed: Evaluate again", icon="INFO")
        layout.operator(operators.SDF_RECON_OT_use_result_settings.bl_idname, icon="PRESET")


class SDF_RECON_PT_evaluate(_SubPanel, bpy.types.Panel):
    bl_label = "Evaluate & Compare"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.split_layout()
        st = context.scene.sdf_recon
        layout.prop(st, "reference_kind")
        if st.reference_kind == "OBJECT":
            layout.prop(st, "reference_object")
        elif st.reference_kind == "SPHERE":
            layout.prop(st, "sphere_center")
            layout.prop(st, "sphere_radius")
        else:
            layout.prop(st, "reference_file")
        layout.prop(st, "tau_percent")
        layout.prop(st, "metric_samples")
        layout.prop(st, "emd_samples")
        obj = context.active_object
        job = jobs.get(obj.name) if obj is not None else None
        if job is not None and job.running:
            draw_job(layout.column(), job)
        else:
            layout.operator(operators.SDF_RECON_OT_evaluate.bl_idname, icon="CHECKMARK")
        layout.separator()
        layout.prop(st, "figure_path")
        layout.prop(st, "figure_engine")
        layout.prop(st, "figure_cell_size")
        layout.prop(st, "figure_colours")
        fig = operators.FIGURE_JOB
        if fig:
            col = layout.column(align=True)
            total = max(fig.get("total", 0), 1)
            col.progress(factor=fig.get("done", 0) / total, type="BAR",
                         text=f"Rendering cell {fig.get('done', 0) + 1} of {total}")
            col.operator(operators.SDF_RECON_OT_cancel_comparison.bl_idname, text="Cancel",
                         icon="CANCEL")
        else:
            layout.operator(operators.SDF_RECON_OT_render_comparison.bl_idname,
                            icon="RENDER_STILL")


def draw_legend(layout, context, record: dict) -> None:
    """The key to the error colours Evaluate paints: a swatch per stop and its distance."""
    from ..blender import evaluate

    rows = evaluate.legend(record)
    if not rows:
        return
    box = layout.box()
    box.label(text="Colour: distance to reference", icon="COLOR")
    swatches = context.window_manager.sdf_recon_legend
    for i, (text, _color) in enumerate(rows):
        row = box.row(align=True)
        row.prop(swatches, f"c{i}", text="")
        row.label(text=text)


def prior_lines(report: dict) -> list[str]:
    """The Prior's fit for the Result panel: its residual and, with the pose frame, the pose
    it found ('Turned 131.0°, scale 0.59, 24 starts')."""
    lines = []
    if report.get("residual") is not None:
        lines.append(f"Fit residual {report['residual']:.4f} (space units)")
    pose = report.get("pose")
    if pose:
        starts = len(pose.get("starts") or [])
        lines.append(f"Pose: turned {pose['yaw_degrees']:.1f}° about {pose.get('up', '+Z')}")
        lines.append(f"  scale {pose['scale']:.3g}, best of {starts} starts")
    return lines


def cleaning_lines(report: dict) -> list[str]:
    """'Dropped 1 outlier point' / 'Merged 1,002 duplicates' for the Result panel."""
    lines = []
    removed = report.get("outliers", 0) + report.get("detached", 0)
    if removed:
        lines.append(f"Dropped {removed:,} outlier point{'s' if removed > 1 else ''}")
    if report.get("duplicates"):
        lines.append(f"Merged {report['duplicates']:,} duplicates")
    if report.get("warning"):
        lines.append(f"{report.get('outliers_kept', 0):,} far points kept")
    return lines


def _metric_lines(m: dict) -> list[str]:
    lines = []
    if "chamfer_l1_rel" in m:
        lines.append(f"Chamfer-L1 {100 * m['chamfer_l1_rel']:.3f}% of diagonal")
    if "normal_consistency" in m:
        lines.append(f"Normal consistency {m['normal_consistency']:.4f}")
    if "fscore" in m:
        lines.append(f"F-score@{100 * m.get('tau_rel', 0.01):.2g}% {m['fscore']:.4f}")
    if "hausdorff_rel" in m:
        lines.append(f"Hausdorff {100 * m['hausdorff_rel']:.2f}%")
    if m.get("emd_rel") is not None:
        lines.append(f"EMD {100 * m['emd_rel']:.3f}%")
    if "input_mean_rel" in m:
        lines.append(f"Points to surface {100 * m['input_mean_rel']:.3f}%")
        lines.append(f"  (max {100 * m['input_max_rel']:.3f}%)")
    return lines


def draw_status(self, context):
    """Status-bar progress for running jobs."""
    running = jobs.running()
    if not running:
        return
    job = running[0]
    _, state = job.progress.snapshot()
    row = self.layout.row()
    row.ui_units_x = 14  # the status bar's widgets are narrow by default
    row.progress(factor=state.fraction, type="BAR",
                 text=f"{job.key}: {100 * state.fraction:.0f}% {state.phase}")


class SDF_RECON_PT_space(_SubPanel, bpy.types.Panel):
    """Learned shape spaces: a collection, a trained space, interpolation, new shapes from a
    generator; the Prior method reconstructs with the space."""

    bl_label = "Shape Space"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.split_layout()
        st = context.scene.sdf_recon
        if not preferences.torch_available():
            draw_missing(layout, ["PyTorch"])
        layout.prop(st, "space_collection")
        layout.operator(operators.SDF_RECON_OT_space_collection.bl_idname,
                        icon="OUTLINER_COLLECTION")
        layout.prop(st, "space_model")
        layout.prop(st, "space_preset")
        layout.prop(st, "space_epochs")
        layout.prop(st, "space_file")
        job = jobs.get(shapespace.JOB_KEY)
        if job is not None and job.running:
            draw_job(layout.column(), job)
            return
        layout.operator(operators.SDF_RECON_OT_space_train.bl_idname, icon="PLAY")
        col = layout.column(align=True)
        col.prop(st, "interp_from")
        col.prop(st, "interp_to")
        col.prop(st, "interp_steps")
        col.prop(st, "interp_resolution")
        layout.operator(operators.SDF_RECON_OT_space_interpolate.bl_idname,
                        icon="RENDER_ANIMATION")
        col = layout.column(align=True)
        col.prop(st, "gen_count")
        col.prop(st, "gen_seed")
        col.prop(st, "gen_resolution")
        if shapespace.known_generator(st.space_file) is False:
            layout.label(text="No generator: run space train-gan", icon="ERROR")
        layout.operator(operators.SDF_RECON_OT_space_generate.bl_idname, icon="MOD_ARRAY")
        if st.space_file and st.method != "prior":
            layout.label(text="Reconstruct with it: Method Prior", icon="INFO")


CLASSES = [SDF_RECON_PT_main, SDF_RECON_PT_batch, SDF_RECON_PT_advanced, SDF_RECON_PT_result,
           SDF_RECON_PT_evaluate, SDF_RECON_PT_space]
