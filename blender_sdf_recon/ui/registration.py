"""Register/unregister every class, menu, handler and property of the add-on."""

from __future__ import annotations

import bpy

from ..blender import torchsetup
from ..core import jobs
from . import operators, panels, preferences, properties, torch_ops

#: what register() registered, for unregister()
_CLASSES: list = []


@bpy.app.handlers.persistent
def _cancel_jobs_on_load(*_args):
    """A job still running when another file loads would finish into the wrong scene."""
    jobs.cancel_all()


def register():
    # the settings' PropertyGroups are made from the method registry as it is now
    # the add-on's own PyTorch (Preferences > Install PyTorch) imports from its folder
    torchsetup.start()
    properties.CLASSES = properties.build_classes()
    _CLASSES[:] = (properties.CLASSES + preferences.CLASSES + operators.CLASSES
                   + torch_ops.CLASSES + panels.CLASSES)
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    bpy.types.TOPBAR_MT_file_import.append(operators.menu_import)
    bpy.types.TOPBAR_MT_file_export.append(operators.menu_export)
    bpy.types.VIEW3D_MT_object.append(operators.menu_object)
    bpy.types.STATUSBAR_HT_header.append(panels.draw_status)
    bpy.app.handlers.load_pre.append(_cancel_jobs_on_load)


def unregister():
    jobs.cancel_all()
    wm = getattr(bpy.context, "window_manager", None)
    if wm is not None:
        operators.release_all(wm)
    if _cancel_jobs_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_jobs_on_load)
    bpy.types.STATUSBAR_HT_header.remove(panels.draw_status)
    bpy.types.VIEW3D_MT_object.remove(operators.menu_object)
    bpy.types.TOPBAR_MT_file_export.remove(operators.menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(operators.menu_import)
    properties.unregister_properties()
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
    _CLASSES.clear()
    torchsetup.stop()
