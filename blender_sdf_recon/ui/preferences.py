"""Add-on preferences: where to train, where to keep trained decoders."""

from __future__ import annotations

import importlib.util

import bpy
from bpy.props import EnumProperty, StringProperty

from ..core.settings import DEVICES

#: the add-on's module name: "blender_sdf_recon", or "bl_ext.<repo>.blender_sdf_recon" when
#: installed as an extension
ADDON_ID = __package__.rsplit(".", 1)[0]


def torch_available() -> bool:
    return importlib.util.find_spec("torch") is not None


#: how the panel names a module a method requires
MODULE_NAMES = {"torch": "PyTorch"}


def missing_modules(method) -> list[str]:
    """The display names of the modules ``method`` (a registry record) needs and Blender's
    Python lacks."""
    missing = []
    for module in method.requires:
        found = torch_available() if module == "torch" else (
            importlib.util.find_spec(module) is not None)
        if not found:
            missing.append(MODULE_NAMES.get(module, module))
    return missing


class SDF_RECON_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    device: EnumProperty(name="Device", items=[tuple(d) for d in DEVICES], default="cpu",
                         description="Where the neural method trains and evaluates")
    model_dir: StringProperty(
        name="Model Folder", subtype="DIR_PATH", default="",
        description="Where trained decoders are saved; empty: next to the .blend file (or the "
                    "add-on's user folder for unsaved files)")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "device")
        layout.prop(self, "model_dir")
        if not torch_available():
            layout.label(text="PyTorch is not installed: the Neural method is unavailable.",
                         icon="INFO")


def get(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def device(context=None) -> str:
    prefs = get(context)
    return prefs.device if prefs is not None else "cpu"


CLASSES = [SDF_RECON_AP_preferences]
