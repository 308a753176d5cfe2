"""Add-on preferences: PyTorch (what is installed, its devices, the installer), where to keep
trained decoders."""

from __future__ import annotations

import importlib.util
import sys

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..blender import torchsetup
from ..core import jobs
from ..core.runtime import install as T
from .drawing import draw_job, wrapped

#: the add-on's module name: "blender_sdf_recon", or "bl_ext.<repo>.blender_sdf_recon" when
#: installed as an extension
ADDON_ID = __package__.rsplit(".", 1)[0]


def torch_available() -> bool:
    """Whether the methods that need PyTorch can run (the panels' and operators' polls)."""
    return torchsetup.available()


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


# ---------------------------------------------------------------------------------------------
# the device menu: only what the installed torch can use

#: the stored numbers of the device items: a dynamic menu stores an item's number, so each
#: keeps its own whatever else the menu offers
_DEVICE_NUMBERS = {"cpu": 0, "cuda": 1, "mps": 2, "auto": 3}
#: Blender needs the item strings kept alive while the menu is open
_DEVICE_ITEMS: list = []


def _device_items(self, context):
    found = torchsetup.device_choices()
    items = []
    for d in found or [T.Device("cpu", "CPU")]:
        desc = "Train and evaluate on the processor" if d.id == "cpu" else f"Use {d.label}"
        label = {"cuda": "CUDA", "mps": "Apple MPS"}.get(d.id, d.label)
        items.append((d.id, label, desc, _DEVICE_NUMBERS[d.id]))
    items.append(("auto", "Automatic", "CUDA, then Apple MPS, else the CPU", 3))
    _DEVICE_ITEMS[:] = items
    return _DEVICE_ITEMS


def _get_device(self) -> int:
    """The menu shows the stored choice where this torch offers it, else the CPU (the choice
    is kept in ``device_id``, so a GPU chosen before shows again once it is found)."""
    offered = {item[0]: item[3] for item in _device_items(self, None)}
    return offered.get(self.device_id, 0)


def _set_device(self, value: int) -> None:
    self.device_id = next((k for k, v in _DEVICE_NUMBERS.items() if v == value), "cpu")


def _build_items(self, context):
    items = [(b.id, b.label, b.description, i) for i, b in enumerate(T.builds())]
    _BUILD_ITEMS[:] = items or [("none", "None", T.no_build_reason(), 0)]
    return _BUILD_ITEMS


_BUILD_ITEMS: list = []


class SDF_RECON_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    device: EnumProperty(name="Device", items=_device_items, get=_get_device, set=_set_device,
                         description="Where the learned methods train and evaluate: only the "
                                     "devices the installed PyTorch can use are offered")
    device_id: StringProperty(name="Device Choice", default="cpu", options={"HIDDEN"},
                              description="The chosen device, kept while it is not offered")
    model_dir: StringProperty(
        name="Model Folder", subtype="DIR_PATH", default="",
        description="Where trained decoders are saved; empty: next to the .blend file (or the "
                    "add-on's user folder for unsaved files)")
    torch_build: EnumProperty(name="Build", items=_build_items,
                              description="Which PyTorch build Install PyTorch gets")
    torch_version: StringProperty(name="Version", default=T.TORCH_VERSION,
                                  description="The PyTorch release to install (the add-on is "
                                              f"tested with {T.TORCH_VERSION})")
    torch_index_url: StringProperty(name="Index URL", default="",
                                    description="Install from this package index instead of "
                                                "the build's (a mirror, say); empty: the "
                                                "build's")
    show_torch_options: BoolProperty(name="More Options", default=False)

    def draw(self, context):
        layout = self.layout
        draw_torch(layout, self, context)
        layout.separator()
        col = layout.column()
        col.use_property_split = True
        row = col.row()
        row.prop(self, "device")
        if not torch_available():
            row.enabled = False
            col.label(text="The device is chosen once PyTorch is installed.", icon="INFO")
        else:
            torchsetup.probe_devices()
            known = T.devices_known()
            if known is None:
                col.label(text="Checking which GPUs PyTorch can use…", icon="TIME")
            elif len(known) > 1:
                col.label(text=", ".join(d.label for d in known), icon="CHECKMARK")
            else:
                col.label(text="This PyTorch can use the CPU only (no CUDA or MPS device).",
                          icon="INFO")
            if known is not None and self.device_id in ("cuda", "mps") and \
                    self.device_id not in {d.id for d in known}:
                col.label(text=f"{self.device_id.upper()} was chosen but is not available: "
                               "jobs run on the CPU.", icon="ERROR")
        col.prop(self, "model_dir")


def draw_torch(layout, prefs, context) -> None:
    """The PyTorch box: what is installed, the installer, its progress, its last outcome."""
    box = layout.box()
    st = torchsetup.status()
    if st.available:
        box.label(text=st.line(), icon="CHECKMARK")
        box.label(text=st.info.location, icon="FILE_FOLDER")
    else:
        wrapped(box, f"{st.line()}: {torchsetup.NEEDED_BY} need it.", icon="ERROR")
    bundled = torchsetup.bundled_info()
    mine = f"{sys.version_info[0]}.{sys.version_info[1]}"
    if bundled and mine not in bundled.get("pythons", []) and not st.available:
        reason = bundled.get("missing", {}).get(mine, "no wheel was bundled for it")
        wrapped(box, f"This zip carries PyTorch for Python {', '.join(bundled['pythons'])}; "
                     f"this Blender runs Python {mine} ({reason}). Install it here.",
                icon="INFO")
    job = jobs.get(torchsetup.JOB_KEY)
    if job is not None and job.running:
        draw_job(box.column(), job)
        return
    if LAST_OUTCOME:
        icon, text = LAST_OUTCOME[-1]
        wrapped(box, text, icon=icon)
    builds = T.builds()
    if not builds:
        wrapped(box, T.no_build_reason(), icon="ERROR")
    else:
        row = box.row()
        row.prop(prefs, "torch_build", expand=True)
        build = next((b for b in builds if b.id == prefs.torch_build), builds[0])
        box.label(text=build.description, icon="BLANK1")
    row = box.row()
    row.operator("sdf_recon.torch_install", icon="IMPORT",
                 text="Reinstall PyTorch" if st.installed_here else "Install PyTorch")
    row.operator("sdf_recon.torch_install_file", icon="FILE_FOLDER")
    row = box.row()
    row.operator("sdf_recon.torch_remove", icon="TRASH")
    row.operator("sdf_recon.torch_log", icon="TEXT")
    if not getattr(bpy.app, "online_access", True):
        wrapped(box, "Online access is off (Preferences > System > Network): Install PyTorch "
                     "needs it; Install from File works offline with the wheels in one folder.",
                icon="INTERNET_OFFLINE")
    box.prop(prefs, "show_torch_options", icon="DOWNARROW_HLT" if prefs.show_torch_options
             else "RIGHTARROW")
    if prefs.show_torch_options:
        col = box.column()
        col.use_property_split = True
        col.prop(prefs, "torch_version")
        col.prop(prefs, "torch_index_url")
        col.label(text=f"Folder: {torchsetup.folder().base}")


#: the last install or removal's outcome, (icon, text), shown in the PyTorch box
LAST_OUTCOME: list = []


def note(icon: str, text: str) -> None:
    LAST_OUTCOME[:] = [(icon, text)]


def get(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def device(context=None) -> str:
    """The device a job uses: the preference, where this torch can use it; else the CPU."""
    prefs = get(context)
    chosen = prefs.device_id if prefs is not None else "cpu"
    if chosen not in _DEVICE_NUMBERS:
        return "cpu"
    known = T.devices_known()
    # unprobed (the probe imports torch: seconds on the UI thread), the job checks the device
    # itself and says so if this torch cannot use it
    if chosen in ("cuda", "mps") and known is not None and chosen not in {d.id for d in known}:
        return "cpu"
    return chosen


CLASSES = [SDF_RECON_AP_preferences]
