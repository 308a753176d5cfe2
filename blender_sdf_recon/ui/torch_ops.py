"""Preferences' PyTorch operators: install (from the index or a file), remove, show pip's log,
and the link the greyed-out controls offer to get there."""

from __future__ import annotations

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ImportHelper

from ..blender import torchsetup
from ..core import jobs
from ..core.runtime import install as T
from . import preferences
from .operators import _ModalJob


def _busy(cls) -> bool:
    job = jobs.get(torchsetup.JOB_KEY)
    if job is not None and job.running:
        cls.poll_message_set("PyTorch is being installed")
        return True
    return False


class SDF_RECON_OT_torch_install(_ModalJob, bpy.types.Operator):
    """Install PyTorch with pip into the add-on's own folder (in the background: progress and
    Cancel in the preferences); the learned methods work as soon as it has finished"""

    bl_idname = "sdf_recon.torch_install"
    bl_label = "Install PyTorch"
    bl_options = {"INTERNAL"}

    wheel: StringProperty(name="Wheel", default="", subtype="FILE_PATH",
                          options={"SKIP_SAVE", "HIDDEN"},
                          description="Install this .whl file (and the wheels beside it) "
                                      "instead of downloading")

    @classmethod
    def poll(cls, context):
        if _busy(cls):
            return False
        if not T.builds():
            cls.poll_message_set(T.no_build_reason())
            return False
        return True

    def make_task(self, context):
        prefs = preferences.get(context)
        preferences.note("INFO", "")
        LAST_FAILURE[:] = []
        return torchsetup.install_task(
            build_id=prefs.torch_build if prefs is not None else "",
            version=prefs.torch_version if prefs is not None else T.TORCH_VERSION,
            index_url=prefs.torch_index_url if prefs is not None else "",
            wheel=self.wheel)

    def _report_done(self, obj, task) -> None:
        preferences.note("CHECKMARK", task.summary)
        self.report({"INFO"}, f"PyTorch: {task.summary}")

    def _error(self, message: str) -> None:
        preferences.note("ERROR", f"Install failed: {message}")
        LAST_FAILURE[:] = [message]
        self.report({"ERROR"}, f"Install failed: {message}")

    def _cancelled(self) -> None:
        preferences.note("INFO", "Install cancelled; nothing was changed.")
        self.report({"INFO"}, "Install cancelled; nothing was changed")

    @staticmethod
    def _select(context, obj):
        pass


#: the last failed install's message (tests read it; the box shows it via preferences.note)
LAST_FAILURE: list = []


class SDF_RECON_OT_torch_install_file(bpy.types.Operator, ImportHelper):
    """Install PyTorch from a wheel you downloaded (a torch-….whl for this Blender's Python and
    system; put its dependencies' wheels in the same folder to install without a network)"""

    bl_idname = "sdf_recon.torch_install_file"
    bl_label = "Install from File…"
    bl_options = {"INTERNAL"}

    filename_ext = ".whl"
    filter_glob: StringProperty(default="*.whl", options={"HIDDEN"})
    filepath: StringProperty(subtype="FILE_PATH", options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return not _busy(cls)

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            T.check_wheel_file(path)
        except T.SDFReconError as exc:
            preferences.note("ERROR", f"Install failed: {exc}")
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        # the install itself is the modal job (from a script: blocking)
        mode = "INVOKE_DEFAULT" if context.window is not None and not bpy.app.background \
            else "EXEC_DEFAULT"
        try:
            started = bpy.ops.sdf_recon.torch_install(mode, wheel=path)
        except RuntimeError:
            return {"CANCELLED"}  # the install reported its error already
        # this operator is done either way: the install runs as its own (modal) operator, and
        # handing its RUNNING_MODAL on would leave this one registered as modal forever
        return {"FINISHED"} if started & {"RUNNING_MODAL", "FINISHED"} else {"CANCELLED"}


class SDF_RECON_OT_torch_remove(bpy.types.Operator):
    """Delete the PyTorch the add-on installed (its folder); Blender's own Python and the
    wheels of a zip are not touched"""

    bl_idname = "sdf_recon.torch_remove"
    bl_label = "Remove"
    bl_options = {"INTERNAL"}

    @classmethod
    def poll(cls, context):
        if _busy(cls):
            return False
        st = torchsetup.status()
        if not torchsetup.folder().site.exists():
            where = (f" (this one is {T.SOURCE_LABELS[st.info.source]})"
                     if st.info is not None else "")
            cls.poll_message_set("The add-on has not installed PyTorch" + where)
            return False
        return True

    def execute(self, context):
        try:
            text = torchsetup.remove()
        except OSError as exc:
            self.report({"ERROR"}, f"Could not remove {exc.filename}: {exc.strerror or exc}")
            return {"CANCELLED"}
        preferences.note("INFO", text)
        self.report({"INFO"}, text)
        _redraw_everything(context)
        return {"FINISHED"}


class SDF_RECON_OT_torch_log(bpy.types.Operator):
    """Show pip's output of the last install in a Text Editor window"""

    bl_idname = "sdf_recon.torch_log"
    bl_label = "Show Log"
    bl_options = {"INTERNAL"}

    @classmethod
    def poll(cls, context):
        if not torchsetup.log_path().is_file():
            cls.poll_message_set("No install has run yet")
            return False
        return True

    def execute(self, context):
        path = torchsetup.log_path()
        name = "sdf_recon_pip.log"
        text = bpy.data.texts.get(name) or bpy.data.texts.new(name)
        text.from_string(path.read_text(encoding="utf-8", errors="replace"))
        if context.window is not None and not bpy.app.background:
            _show_text(context, text)
        self.report({"INFO"}, f"pip's log ({path}) is in the Text Editor as '{name}'")
        return {"FINISHED"}


def _show_text(context, text) -> None:
    """Open ``text`` in a new window's Text Editor (the preferences window is too small)."""
    before = set(context.window_manager.windows)
    try:
        bpy.ops.wm.window_new()
    except RuntimeError:
        return
    new = [w for w in context.window_manager.windows if w not in before]
    if not new:
        return
    area = max(new[0].screen.areas, key=lambda a: a.width * a.height)
    area.type = "TEXT_EDITOR"
    area.spaces.active.text = text


class SDF_RECON_OT_show_torch_install(bpy.types.Operator):
    """Open the add-on's preferences, where PyTorch is installed"""

    bl_idname = "sdf_recon.show_torch_install"
    bl_label = "Install PyTorch…"
    bl_options = {"INTERNAL"}

    def execute(self, context):
        try:
            bpy.ops.preferences.addon_show(module=preferences.ADDON_ID)
        except RuntimeError as exc:
            self.report({"ERROR"}, f"Open Edit > Preferences > Add-ons > SDF Reconstruction "
                                   f"({exc})")
            return {"CANCELLED"}
        return {"FINISHED"}


def _redraw_everything(context) -> None:
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            area.tag_redraw()


CLASSES = [SDF_RECON_OT_torch_install, SDF_RECON_OT_torch_install_file,
           SDF_RECON_OT_torch_remove, SDF_RECON_OT_torch_log, SDF_RECON_OT_show_torch_install]
