"""Thin operators: read properties, call one blender/core function, report the outcome."""

from __future__ import annotations

import os
import traceback

import bpy
from bpy.props import BoolProperty, CollectionProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..blender import background, objects, pipeline, shapespace, torchsetup
from ..core import jobs, methods
from ..core import settings as S
from ..core.errors import SDFReconError
from ..core.progress import Progress
from . import preferences, properties

POINT_FILTER = "*.pts;*.xyz;*.txt;*.ply;*.las;*.laz;*.e57"


def target_object(context):
    """The object the panel points at, else the active mesh object."""
    scene_settings = context.scene.sdf_recon
    obj = scene_settings.points_object
    if obj is None:
        obj = context.active_object
    return obj if obj is not None and obj.type == "MESH" else None


def scene_settings(context):
    return properties.settings_from_props(context.scene.sdf_recon,
                                          device=preferences.device(context))


def _redraw(context, viewport: bool = False) -> None:
    """Redraw the sidebars and the status bar, where progress shows; the 3D viewports only
    when asked (a result appeared). A progress tick must not redraw the viewport: in a Blender
    drawing in software (no GPU) one redraw of a large scene costs a core a noticeable share
    of a second (docs/benchmarks.md, *Measurements quoted in the code*)."""
    wm = context.window_manager
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type in ("STATUSBAR", "PREFERENCES") or (viewport and area.type == "VIEW_3D"):
                area.tag_redraw()
            elif area.type == "VIEW_3D":
                for region in area.regions:
                    if region.type == "UI":
                        region.tag_redraw()


class SDF_RECON_OT_import_pts(bpy.types.Operator, ImportHelper):
    """Import point clouds with normals (x y z nx ny nz per line) as point objects"""

    bl_idname = "sdf_recon.import_pts"
    bl_label = "Import Point Cloud with Normals"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".pts"
    filter_glob: StringProperty(default=POINT_FILTER, options={"HIDDEN"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement,
                              options={"HIDDEN", "SKIP_SAVE"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    estimate_normals: BoolProperty(
        name="Estimate Missing Normals", default=True,
        description="For files without normals (x y z only), estimate and orient normals "
                    "(PCA, propagation, Poisson refinement); off: refuse such files")

    # SKIP_SAVE: a remembered path would make the menu entry re-import the last file
    filepath: StringProperty(subtype="FILE_PATH", options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        if self.directory and len(self.files):
            return self.execute(context)  # dropped on the viewport: no file browser
        return ImportHelper.invoke(self, context, event)

    def _paths(self) -> list[str]:
        if self.directory and len(self.files):
            return [os.path.join(self.directory, f.name) for f in self.files if f.name]
        return [self.filepath]

    def execute(self, context):
        # read (and validate) every file before creating anything: one bad file leaves the
        # scene exactly as it was
        try:
            clouds = [(path, pipeline.read_cloud(path, self.estimate_normals))
                      for path in self._paths()]
        except SDFReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        # the heavy part of a file without normals runs in the background in the UI
        deferred = not bpy.app.background and context.window is not None
        made, pending = [], []
        try:
            # all files or none: a failure removes whatever the earlier files made
            with objects.all_or_nothing():
                for path, cloud in clouds:
                    obj = pipeline.make_points_object(path, cloud, estimate_now=not deferred)
                    made.append(obj)
                    if cloud.normals is None and deferred:
                        pending.append(obj)
        except SDFReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # a bug: still one line for the user, the scene as it was
            traceback.print_exc()
            self.report({"ERROR"}, f"Import failed, nothing was added: {type(exc).__name__}: "
                                   f"{exc} (details in the system console)")
            return {"CANCELLED"}
        for obj in context.selected_objects:
            obj.select_set(False)
        for obj in made:
            obj.select_set(True)
        context.view_layer.objects.active = made[-1]
        st = context.scene.sdf_recon
        for obj in pending:
            st.points_object = obj
            bpy.ops.sdf_recon.estimate_normals("INVOKE_DEFAULT")
        st.points_object = made[-1]
        estimated = [o.name for o in made if o.get("sdf_recon_estimated_normals")]
        note = ""
        if estimated:
            note = (f"; no normals in {', '.join(estimated)}: "
                    + ("estimating them in the background" if pending else "estimated"))
        self.report({"WARNING"} if estimated else {"INFO"},
                    f"Imported {', '.join(o.name for o in made)} "
                    f"({sum(len(o.data.vertices) for o in made):,} points){note}")
        return {"FINISHED"}


class SDF_RECON_OT_export_pts(bpy.types.Operator, ExportHelper):
    """Export the active object's vertices and normals as x y z nx ny nz lines (a .ply also
    holds its colours and intensity)"""

    bl_idname = "sdf_recon.export_pts"
    bl_label = "Export Point Cloud with Normals"
    bl_options = {"REGISTER"}

    filename_ext = ".pts"
    check_extension = None  # keep .xyz or .ply when the user types it
    filter_glob: StringProperty(default="*.pts;*.xyz;*.ply", options={"HIDDEN"})
    use_world_space: BoolProperty(name="World Space", default=True,
                                  description="Apply the object's transform to points and "
                                              "normals")

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "MESH":
            cls.poll_message_set("Make a mesh or point object active")
            return False
        return True

    def execute(self, context):
        try:
            count = pipeline.export_points(context.active_object, self.filepath,
                                           world=self.use_world_space)
        except SDFReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"Cannot write {self.filepath}: {exc.strerror or exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {count:,} points to {self.filepath}")
        return {"FINISHED"}


#: timers and status-bar owners of the modal jobs now running, by operator. Blender does not
#: promise to call a running modal operator's cancel() when its class is unregistered, so
#: :func:`release_all` (called by unregister) removes what they would leave behind
_RUNNING: dict[int, tuple] = {}


def release_all(window_manager) -> None:
    """Remove the timers and status text of every running modal job (add-on disabled)."""
    for timer, workspace in list(_RUNNING.values()):
        try:
            window_manager.event_timer_remove(timer)
        except (ReferenceError, RuntimeError, ValueError):
            pass
        try:
            workspace.status_text_set(None)
        except (ReferenceError, RuntimeError, AttributeError):
            pass
    _RUNNING.clear()
    for cleanup in list(_CLEANUPS.values()):
        cleanup()
    _CLEANUPS.clear()


#: what main-thread modal jobs (Render Comparison) must undo when the add-on is disabled
_CLEANUPS: dict = {}


class _ModalJob:
    """Shared by operators whose work runs in a background task: blocking under --background
    or when called from a script, modal with a 0.1 s timer when invoked from the UI."""

    _timer = None
    _task = None
    _workspace = None

    def make_task(self, context) -> background.BackgroundTask:
        raise NotImplementedError

    def _report_done(self, obj, task) -> None:
        if task.warning:
            self.report({"WARNING"}, f"{obj.name}: {task.summary}. {task.warning}")
        else:
            self.report({"INFO"}, f"{obj.name}: {task.summary}")

    def _error(self, message: str) -> None:
        self.report({"ERROR"}, message)

    def _show_status(self, context, task) -> None:
        """The status bar's line and the panel, redrawn only when the task's state changed."""
        if task.changed():
            if self._workspace is not None:
                suffix = "  (cancelling…)" if task.job.progress.cancelled else \
                    "  (ESC to cancel)"
                self._workspace.status_text_set(task.status_line() + suffix)
            _redraw(context)

    def _cancelled(self) -> None:
        self.report({"INFO"}, "Cancelled")

    def execute(self, context):
        """Blocking run (scripts and --background)."""
        try:
            task = self.make_task(context)
            obj = task.run_blocking(Progress(echo=print if bpy.app.background else None))
        except SDFReconError as exc:
            self._error(str(exc))
            return {"CANCELLED"}
        except MemoryError:
            self._error("Ran out of memory; lower the resolution")
            return {"CANCELLED"}
        except OSError as exc:
            self._error(f"{exc.strerror or exc}: {exc.filename or ''}")
            return {"CANCELLED"}
        self._select(context, obj)
        self._report_done(obj, task)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._task = self.make_task(context).start()
        except SDFReconError as exc:
            self._error(str(exc))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        self._workspace = context.workspace
        _RUNNING[id(self)] = (self._timer, self._workspace)
        wm.modal_handler_add(self)
        _redraw(context)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        task = self._task
        if event.type == "ESC" and event.value == "PRESS":
            # ask the worker to stop and keep polling until it has: no waiting on the UI thread
            task.request_cancel()
            return {"RUNNING_MODAL"}
        # bpy.types.Event does not say which timer fired: any TIMER tick polls the task, which
        # is cheap (another operator's timer only makes the poll a little more frequent)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        self._show_status(context, task)
        state = task.poll()
        if state == background.RUNNING:
            return {"PASS_THROUGH"}
        self._cleanup(context)
        if state == background.CANCELLED:
            task.release()
            self._cancelled()
            return {"CANCELLED"}
        if state == background.FAILED:
            task.release()
            self._error(task.error)
            return {"CANCELLED"}
        try:
            obj = task.finish()
        except SDFReconError as exc:
            self._error(str(exc))
            return {"CANCELLED"}
        self._select(context, obj)
        self._report_done(obj, task)
        return {"FINISHED"}

    def cancel(self, context):
        """Blender ends the operator (file load, window closed): stop the worker too."""
        if self._task is not None:
            self._task.cancel()
        self._cleanup(context)

    def _cleanup(self, context):
        _RUNNING.pop(id(self), None)
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._workspace is not None:
            self._workspace.status_text_set(None)
            self._workspace = None
        _redraw(context, viewport=True)

    @staticmethod
    def _select(context, obj):
        if obj is None:
            return
        try:
            for other in context.selected_objects:
                other.select_set(False)
            obj.select_set(True)
            context.view_layer.objects.active = obj
        except RuntimeError:
            pass  # its collection is excluded from the view layer: it exists, unselected


class SDF_RECON_OT_reconstruct(_ModalJob, bpy.types.Operator):
    """Reconstruct a surface mesh from the chosen point object with the panel's settings.
    Interactive runs work in the background (ESC cancels); scripts and --background block"""

    bl_idname = "sdf_recon.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking

    object_name: StringProperty(
        name="Points Object", default="", options={"SKIP_SAVE"},
        description="Object to reconstruct; empty: the panel's Points field or the active object")

    @classmethod
    def poll(cls, context):
        reason = method_unavailable(context)
        if reason:
            cls.poll_message_set(reason)
            return False
        return True

    def make_task(self, context):
        if self.object_name:
            obj = bpy.data.objects.get(self.object_name)
            if obj is None:
                raise SDFReconError(f"there is no object named '{self.object_name}'.")
        else:
            obj = target_object(context)
        settings = scene_settings(context)
        if obj is not None:
            keep_model_for(context, obj, settings)
        return background.reconstruction(obj, settings,
                                         hide_older=context.scene.sdf_recon.hide_older_results)


def method_unavailable(context) -> str:
    """Why the panel's method cannot run here (a module it needs is missing), else ''."""
    method = methods.REGISTRY.get(context.scene.sdf_recon.method)
    missing = preferences.missing_modules(method) if method is not None else []
    if not missing:
        return ""
    cure = (torchsetup.why_missing() if missing == ["PyTorch"] else
            f"{', '.join(missing)} is not installed in Blender's Python")
    return f"The {method.label} method needs {', '.join(missing)}. {cure}"


def keep_model_for(context, obj, settings) -> None:
    """A method that trains a model keeps it next to the .blend (re-mesh, reuse): one file
    per points object."""
    group = settings.group(settings.method) if settings.method in S.GROUPS else None
    if group is not None and hasattr(group, "save_model"):
        prefs = preferences.get(context)
        group.save_model = pipeline.default_model_path(
            obj.name, prefs.model_dir if prefs is not None else "")


def points_objects(context) -> list:
    """The selected objects Reconstruct Selected runs on, by name: meshes (the test
    :func:`target_object` makes) that are not themselves results of a reconstruction."""
    return sorted((o for o in context.selected_objects
                   if o.type == "MESH" and pipeline.RESULT_KEY not in o), key=lambda o: o.name)


def batch_running() -> bool:
    job = jobs.get(pipeline.BATCH_KEY)
    return job is not None and job.running


class SDF_RECON_OT_reconstruct_selected(_ModalJob, bpy.types.Operator):
    """Reconstruct every selected point object with the panel's settings, one after another
    in one background job (ESC cancels; the objects finished so far keep their results).
    An object that fails does not stop the others; the report lists each"""

    bl_idname = "sdf_recon.reconstruct_selected"
    bl_label = "Reconstruct Selected"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking

    @classmethod
    def poll(cls, context):
        reason = method_unavailable(context)
        if not reason and batch_running():
            reason = "A Reconstruct Selected is running; wait for it or cancel it"
        if not reason and not points_objects(context):
            reason = "Select one or more point objects (results of a reconstruction do not count)"
        if reason:
            cls.poll_message_set(reason)
            return False
        return True

    def make_task(self, context):
        objs = points_objects(context)
        if not objs:
            raise SDFReconError("select one or more point objects first.")
        return background.batch_reconstruction(
            objs, scene_settings(context),
            hide_older=context.scene.sdf_recon.hide_older_results,
            prepare=lambda obj, settings: keep_model_for(context, obj, settings))

    def execute(self, context):
        """Blocking run (scripts and --background): prints progress in the background."""
        try:
            task = self.make_task(context)
            task.run_blocking(Progress(echo=print if bpy.app.background else None),
                              context.scene)
        except SDFReconError as exc:
            self._error(str(exc))
            return {"CANCELLED"}
        return self._end(context, task)

    def modal(self, context, event):
        task = self._task
        if event.type == "ESC" and event.value == "PRESS":
            task.request_cancel()  # the worker stops at its next check; keep polling
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if task.step():  # an object finished: its result goes in now
            _redraw(context, viewport=True)
        self._show_status(context, task)
        if task.poll() == background.RUNNING:
            return {"PASS_THROUGH"}
        self._cleanup(context)
        task.finish(context.scene)
        return self._end(context, task)

    def _end(self, context, task):
        """One report line per object, then the headline (the status bar shows the last):
        INFO when every object was done, WARNING when some failed or a cancel stopped the
        rest, ERROR when none was done; FINISHED (one undo step) when any result was made."""
        summary = task.summary_dict
        for item in summary["items"]:
            self.report({"INFO"} if item["status"] == "done" else {"WARNING"}, item["line"])
        if summary["done"] == len(summary["items"]):
            level = "INFO"
        elif summary["done"] or summary["cancelled"]:
            level = "WARNING"
        else:
            level = "ERROR"
        self.report({level}, summary["headline"])
        for obj in task.made:
            try:
                obj.select_set(True)  # beside their points: a Render Comparison takes both
            except (ReferenceError, RuntimeError):
                pass  # deleted, or its collection is excluded from the view layer
        return {"FINISHED"} if task.made else {"CANCELLED"}


class SDF_RECON_OT_remesh(_ModalJob, bpy.types.Operator):
    """Extract the surface of the active Neural result again at another resolution, from its
    saved decoder (no training)"""

    bl_idname = "sdf_recon.remesh"
    bl_label = "Re-mesh"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking

    resolution: IntProperty(name="Resolution", default=0, min=0, max=2048, options={"SKIP_SAVE"},
                            description="Grid cells along the longest side; 0: the panel's "
                                        "Re-mesh Resolution")

    @classmethod
    def poll(cls, context):
        record = pipeline.result_record(context.active_object)
        if not record or not record.get("model_path"):
            cls.poll_message_set("Make a Neural result with a saved decoder active")
            return False
        if not preferences.torch_available():
            cls.poll_message_set(f"Re-meshing a decoder needs PyTorch. "
                                 f"{torchsetup.why_missing()}")
            return False
        return True

    def make_task(self, context):
        st = context.scene.sdf_recon
        resolution = self.resolution or st.remesh_resolution
        return background.remesh(context.active_object, resolution, st.adaptive,
                                 device=preferences.device(context),
                                 max_memory_gb=st.max_memory_gb)


class _NormalsOperator(_ModalJob):
    mode = "estimate"

    @classmethod
    def poll(cls, context):
        if target_object(context) is None:
            cls.poll_message_set("Choose a point object (or any mesh)")
            return False
        return True

    def make_task(self, context):
        return background.normals(target_object(context), self.mode,
                                  context.scene.sdf_recon.normal_neighbors)


class SDF_RECON_OT_estimate_normals(_NormalsOperator, bpy.types.Operator):
    """Estimate and orient normals from the points' positions (PCA over neighbours, propagation
    over a neighbourhood graph, outward by positive volume, Poisson refinement; for up to 2,000
    points the smoothest Hermite surface through them)"""

    bl_idname = "sdf_recon.estimate_normals"
    bl_label = "Estimate Normals"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking
    mode = "estimate"


class SDF_RECON_OT_repair_normals(_NormalsOperator, bpy.types.Operator):
    """Find normals that point to the wrong side of the surface and flip them (their lines are
    kept); reports how many neighbours disagreed and how many were flipped"""

    bl_idname = "sdf_recon.repair_normals"
    bl_label = "Repair Normals"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking
    mode = "repair"


class SDF_RECON_OT_evaluate(_ModalJob, bpy.types.Operator):
    """Score the active reconstruction against the reference (Chamfer, normal consistency,
    F-score, Hausdorff, EMD) and colour its vertices by their distance to it"""

    bl_idname = "sdf_recon.evaluate"
    bl_label = "Evaluate"
    bl_options = {"UNDO"}  # no REGISTER: a redo would rerun the work blocking

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "MESH" or len(obj.data.polygons) == 0:
            cls.poll_message_set("Make a reconstruction (a mesh with faces) active")
            return False
        return True

    def make_task(self, context):
        from ..blender import evaluate

        st = context.scene.sdf_recon
        reference, label, world = evaluate.reference_from_scene(st)
        return background.evaluation(context.active_object, reference, label,
                                     samples=st.metric_samples, tau_rel=st.tau_percent / 100.0,
                                     emd_samples=st.emd_samples, world=world)


class SDF_RECON_OT_use_result_settings(bpy.types.Operator):
    """Put the active result's stored settings (and its points object) back into the panel, to
    explain or re-run it"""

    bl_idname = "sdf_recon.use_result_settings"
    bl_label = "Use These Settings"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return pipeline.result_record(context.active_object) is not None

    def execute(self, context):
        from ..core.settings import ReconstructionSettings

        record = pipeline.result_record(context.active_object)
        st = context.scene.sdf_recon
        method = record["settings"].get("method")
        if method not in methods.REGISTRY:
            self.report({"ERROR"}, f"This result was made by the method '{method}', which is "
                                   "not installed here")
            return {"CANCELLED"}
        properties.props_from_settings(st, ReconstructionSettings.from_dict(record["settings"]))
        source = bpy.data.objects.get(record.get("source_object", ""))
        if source is not None:
            st.points_object = source
        self.report({"INFO"}, f"Panel set to the settings of {context.active_object.name}")
        return {"FINISHED"}


#: the Render Comparison running in the UI: {"done", "total", "cancel", "path"} (the panel
#: draws its progress; Cancel sets "cancel")
FIGURE_JOB: dict = {}


class SDF_RECON_OT_render_comparison(bpy.types.Operator):
    """Render a side-by-side figure of the selected point objects and their reconstructions,
    captioned with their metrics, plus CSV and Markdown tables beside it. From the UI it
    renders one cell per timer tick (progress in the panel, ESC cancels between cells)"""

    bl_idname = "sdf_recon.render_comparison"
    bl_label = "Render Comparison"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="Output", subtype="FILE_PATH", default="",
                             description="PNG to write; empty: next to the .blend (or the temp "
                                         "folder)")

    _steps = None
    _timer = None

    @classmethod
    def poll(cls, context):
        if FIGURE_JOB:
            cls.poll_message_set("A comparison is being rendered")
            return False
        if not context.selected_objects:
            cls.poll_message_set("Select point objects and their results")
            return False
        return True

    def _inputs(self, context):
        import tempfile

        st = context.scene.sdf_recon
        path = self.filepath or st.figure_path
        if path:
            path = bpy.path.abspath(path)
        elif bpy.data.filepath:
            path = bpy.path.abspath("//sdf_comparison.png")
        else:
            path = os.path.join(tempfile.gettempdir(), "sdf_comparison.png")
        selected = [o for o in context.selected_objects if o.type == "MESH"]
        results = [o for o in selected if pipeline.result_record(o)]
        sources = {pipeline.result_record(o).get("source_object") for o in results}
        points = [o for o in selected if o not in results]
        points += [bpy.data.objects[n] for n in sources if n in bpy.data.objects
                   and bpy.data.objects[n] not in points]
        return points, results, path, st.figure_engine, st.figure_cell_size, st.figure_colours

    def _done(self, out):
        image = bpy.data.images.load(str(out.png), check_existing=True)
        image.reload()
        self.report({"INFO"}, f"Wrote {out.png} (and {out.markdown.name}, {out.csv.name})")
        return {"FINISHED"}

    def execute(self, context):
        from ..blender import figure

        points, results, path, engine, cell_size, colours = self._inputs(context)
        try:
            out = figure.figure_from_objects(points, results, path, engine=engine,
                                             cell_size=cell_size, colours=colours)
        except SDFReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return self._done(out)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        from ..blender import figure

        points, results, path, engine, cell_size, colours = self._inputs(context)
        if not points:
            self.report({"ERROR"}, "Select the point objects (and their results) to compare")
            return {"CANCELLED"}
        self._steps = figure.figure_from_objects_steps(points, results, path, engine=engine,
                                                       cell_size=cell_size, colours=colours)
        FIGURE_JOB.update(done=0, total=0, cancel=False, path=path)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        _CLEANUPS[id(self)] = lambda: self._end(bpy.context)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            FIGURE_JOB["cancel"] = True
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if FIGURE_JOB.get("cancel"):
            self._end(context)
            self.report({"INFO"}, "Render Comparison cancelled")
            return {"CANCELLED"}
        try:
            step = next(self._steps)
        except StopIteration as stop:
            self._steps = None
            self._end(context)
            return self._done(stop.value)
        except SDFReconError as exc:
            self._steps = None
            self._end(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if step is not None:
            done, total = step
            if (done, total) != (FIGURE_JOB.get("done"), FIGURE_JOB.get("total")):
                FIGURE_JOB.update(done=done, total=total)
                context.workspace.status_text_set(
                    f"SDF Recon: rendering the comparison, cell {done + 1} of {total}  "
                    "(ESC to cancel)")
                _redraw(context)
        return {"PASS_THROUGH"}

    def cancel(self, context):
        self._end(context)

    def _end(self, context):
        _CLEANUPS.pop(id(self), None)
        if self._steps is not None:
            self._steps.close()  # removes the figure's scene and objects
            self._steps = None
        if self._timer is not None:
            try:
                context.window_manager.event_timer_remove(self._timer)
            except (ReferenceError, RuntimeError, ValueError):
                pass
            self._timer = None
        FIGURE_JOB.clear()
        try:
            context.workspace.status_text_set(None)
        except (AttributeError, RuntimeError):
            pass
        _redraw(context, viewport=True)


class SDF_RECON_OT_cancel_comparison(bpy.types.Operator):
    """Stop the Render Comparison that is running (after the cell being rendered)"""

    bl_idname = "sdf_recon.cancel_comparison"
    bl_label = "Cancel Comparison"
    bl_options = {"INTERNAL"}

    def execute(self, context):
        if not FIGURE_JOB:
            self.report({"WARNING"}, "Nothing is being rendered")
            return {"CANCELLED"}
        FIGURE_JOB["cancel"] = True
        return {"FINISHED"}


class SDF_RECON_OT_cancel(bpy.types.Operator):
    """Stop the running reconstruction of the chosen points object"""

    bl_idname = "sdf_recon.cancel"
    bl_label = "Cancel Reconstruction"

    object_name: StringProperty(default="", options={"SKIP_SAVE"})

    def execute(self, context):
        name = self.object_name
        if not name:
            obj = target_object(context)
            name = obj.name if obj is not None else ""
        job = jobs.get(name)
        if job is None or not job.running:
            self.report({"WARNING"}, "Nothing is running")
            return {"CANCELLED"}
        job.progress.cancel()  # the modal operator notices on its next tick and cleans up
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(SDF_RECON_OT_import_pts.bl_idname,
                         text="Point Cloud with Normals (.pts)")


def menu_object(self, context):
    self.layout.separator()
    self.layout.operator(SDF_RECON_OT_reconstruct.bl_idname, text="Reconstruct Surface (SDF)",
                         icon="MESH_ICOSPHERE")


def menu_export(self, context):
    self.layout.operator(SDF_RECON_OT_export_pts.bl_idname,
                         text="Point Cloud with Normals (.pts)")


class _SpaceJob(_ModalJob):
    """A Shape Space job: its finish makes at most one object, its report is the summary."""

    def _report_done(self, obj, task) -> None:
        self.report({"INFO"}, f"Shape space: {task.summary}")


def _space_busy(cls) -> bool:
    job = jobs.get(shapespace.JOB_KEY)
    if job is not None and job.running:
        cls.poll_message_set("A shape-space job is running")
        return True
    return False


def _torch_missing(cls) -> bool:
    if not preferences.torch_available():
        cls.poll_message_set(f"Shape spaces need PyTorch. {torchsetup.why_missing()}")
        return True
    return False


class SDF_RECON_OT_space_collection(_SpaceJob, bpy.types.Operator):
    """Make a shape collection from the selected mesh objects (world space, modifiers applied):
    each normalised to the unit sphere, split into train and test"""

    bl_idname = "sdf_recon.space_collection"
    bl_label = "Collection from Selected"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if _space_busy(cls):
            return False
        if sum(o.type == "MESH" for o in context.selected_objects) < 2:
            cls.poll_message_set("Select at least two mesh objects")
            return False
        return True

    def make_task(self, context):
        st = context.scene.sdf_recon
        out = st.space_collection or ("//shape_collection" if bpy.data.filepath else
                                      os.path.join(bpy.app.tempdir or "/tmp",
                                                   "shape_collection"))
        return shapespace.collection_from_objects(list(context.selected_objects), out)


class SDF_RECON_OT_space_train(_SpaceJob, bpy.types.Operator):
    """Train a shape space on the collection's training split (in the background: progress in
    the panel and the status bar, ESC to cancel)"""

    bl_idname = "sdf_recon.space_train"
    bl_label = "Train Space"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if _space_busy(cls) or _torch_missing(cls):
            return False
        if not context.scene.sdf_recon.space_collection:
            cls.poll_message_set("Choose a shape collection folder first")
            return False
        return True

    def make_task(self, context):
        st = context.scene.sdf_recon
        out = st.space_file
        if not out:
            prefs = preferences.get(context)
            name = os.path.basename(os.path.normpath(bpy.path.abspath(st.space_collection)))
            out = pipeline.default_model_path(f"{name}_space",
                                              prefs.model_dir if prefs is not None else "")
            os.makedirs(os.path.dirname(out), exist_ok=True)
        return shapespace.training(st.space_collection, out, st.space_model, st.space_preset,
                                   st.space_epochs)


class SDF_RECON_OT_space_interpolate(_SpaceJob, bpy.types.Operator):
    """Mesh the shapes between two training shapes of the space: one object per step in a new
    collection, each shown on its own frame (play the animation)"""

    bl_idname = "sdf_recon.space_interpolate"
    bl_label = "Interpolate"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if _space_busy(cls) or _torch_missing(cls):
            return False
        st = context.scene.sdf_recon
        if not st.space_file or not st.interp_from or not st.interp_to:
            cls.poll_message_set("Choose a space and the two shapes to go between")
            return False
        return True

    def make_task(self, context):
        st = context.scene.sdf_recon
        return shapespace.interpolation(st.space_file, st.interp_from, st.interp_to,
                                        st.interp_steps, st.interp_resolution)


class SDF_RECON_OT_space_generate(_SpaceJob, bpy.types.Operator):
    """Draw new shapes from the space's generator (IM-GAN; seeded) and mesh them: one object
    each, in a grid in a new collection"""

    bl_idname = "sdf_recon.space_generate"
    bl_label = "Generate"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if _space_busy(cls) or _torch_missing(cls):
            return False
        space_file = context.scene.sdf_recon.space_file
        if not space_file or not os.path.isfile(bpy.path.abspath(space_file)):
            cls.poll_message_set("Choose a space file that exists")
            return False
        if shapespace.known_generator(space_file) is False:
            cls.poll_message_set("This space has no generator; train one with 'space "
                                 "train-gan'")
            return False
        return True

    def make_task(self, context):
        st = context.scene.sdf_recon
        return shapespace.generation(st.space_file, st.gen_count, st.gen_seed,
                                     st.gen_resolution)


class SDF_RECON_FH_pts(bpy.types.FileHandler):
    bl_idname = "SDF_RECON_FH_pts"
    bl_label = "Point Cloud with Normals"
    bl_import_operator = "sdf_recon.import_pts"
    bl_file_extensions = ".pts;.xyz;.ply;.las;.laz;.e57"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


CLASSES = [SDF_RECON_OT_import_pts, SDF_RECON_OT_export_pts, SDF_RECON_OT_reconstruct,
           SDF_RECON_OT_reconstruct_selected,
           SDF_RECON_OT_remesh, SDF_RECON_OT_estimate_normals, SDF_RECON_OT_repair_normals,
           SDF_RECON_OT_evaluate, SDF_RECON_OT_use_result_settings,
           SDF_RECON_OT_render_comparison, SDF_RECON_OT_cancel_comparison, SDF_RECON_OT_cancel,
           SDF_RECON_OT_space_collection,
           SDF_RECON_OT_space_train, SDF_RECON_OT_space_interpolate,
           SDF_RECON_OT_space_generate, SDF_RECON_FH_pts]
