"""PyTorch in this Blender: is it there, from where, which devices, and the background jobs of
Preferences' *Install PyTorch*, *Install from File…* and *Remove* (core:
``core/runtime/install.py``).

The add-on's own torch lives in its extension user folder
(``bpy.utils.extension_path_user(<package>, path="python")``), which Blender keeps across add-on
updates, one ``site`` folder per Python version. :func:`start` (called by register) finishes
what an interrupted install or removal left and puts that folder on ``sys.path``, so torch
imports from it; an install does the same when it finishes, so the methods light up in the
same session.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..core.errors import SDFReconError
from ..core.runtime import install as T
from .background import BackgroundTask

#: the add-on package: "blender_sdf_recon", or "bl_ext.<repo>.blender_sdf_recon"
PACKAGE = __package__.rsplit(".", 1)[0]
ADDON_DIR = Path(__file__).resolve().parent.parent
#: the background job's key (one install at a time)
JOB_KEY = "PyTorch"
#: what needs torch, for the messages
NEEDED_BY = "Neural, Occupancy, Shape As Points, Prior and the shape spaces"

#: torch was removed while it was loaded: it stays unavailable until Blender restarts
_removed_while_loaded = False


def user_root() -> Path:
    """The add-on's own folder for torch: the extension user folder when installed as an
    extension, else a folder in Blender's user resources (the add-on run from a folder)."""
    if PACKAGE.startswith("bl_ext."):
        try:
            return Path(bpy.utils.extension_path_user(PACKAGE, path="python", create=True))
        except (ValueError, RuntimeError, OSError):
            pass
    base = bpy.utils.user_resource("DATAFILES", path="blender_sdf_recon", create=True)
    if base:
        return Path(base) / "python"
    return Path(tempfile.gettempdir()) / "blender_sdf_recon" / "python"


def folder() -> T.Folder:
    return T.Folder(user_root())


def pip_command() -> list[str]:
    """pip for this Blender: the pip wheel the zip carries in ``vendor/`` (Debian's and some
    other Blenders have no pip), else Blender's Python's own."""
    return T.pip_command(sys.executable, [ADDON_DIR / "vendor"])


def start() -> None:
    """At register: tidy the folder and put it on sys.path (nothing is imported), and keep a
    CUDA build's triton from loading into Blender (:func:`core.runtime.install.hide_triton`)."""
    T.hide_triton()
    f = folder()
    try:
        f.tidy()
    except OSError as exc:
        print(f"SDF Recon: could not tidy {f.base}: {exc}")
    f.activate()


def stop() -> None:
    """At unregister."""
    T.unhide_triton()


def bundled_info() -> dict:
    """What the zip says it bundles (``bundled_torch.json``, written by build_addon.py
    --with-torch): {"version", "pythons": ["3.11", …], "missing": {python: reason}}; {} for
    a zip without torch or the source folder."""
    path = ADDON_DIR / "bundled_torch.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


@dataclass(frozen=True)
class Status:
    """Everything the panels say about torch."""

    info: T.TorchInfo | None  #: the torch Python would import, or None
    removed_while_loaded: bool  #: Remove ran after torch was imported (restart to finish)
    installed_here: bool  #: the add-on's folder holds a torch for this Python

    @property
    def available(self) -> bool:
        return self.info is not None and not self.removed_while_loaded

    def line(self) -> str:
        if self.removed_while_loaded and self.installed_here:
            return "PyTorch installed: restart Blender to use it"
        if self.removed_while_loaded:
            return "PyTorch was removed; restart Blender to finish"
        if self.info is None:
            return "PyTorch is not installed"
        return f"PyTorch {self.info.version}, {T.SOURCE_LABELS[self.info.source]}"


def status() -> Status:
    f = folder()
    info = T.find_torch(f.site)
    return Status(info=info, removed_while_loaded=_removed_while_loaded,
                  installed_here=f.installed())


def available() -> bool:
    """Whether the methods that need torch can run (cheap: no import)."""
    return status().available


def why_missing() -> str:
    """The one line a greyed-out control shows, with the cure."""
    st = status()
    if st.removed_while_loaded:
        return "PyTorch was removed in this session: restart Blender to use it again"
    if not T.builds():
        return f"PyTorch is not installed, and {T.no_build_reason()}"
    return ("PyTorch is not installed: Edit > Preferences > Add-ons > SDF Reconstruction > "
            "Install PyTorch")


# ---------------------------------------------------------------------------------------------
# devices

_probe_thread: threading.Thread | None = None


def probe_devices() -> None:
    """Find the devices torch can use, in a thread (importing torch takes seconds); the
    preferences' device menu offers CUDA and MPS once it has."""
    global _probe_thread
    if T.devices_known() is not None or (_probe_thread is not None and _probe_thread.is_alive()):
        return
    if not available():
        return
    _probe_thread = threading.Thread(target=T.devices, name="sdf-recon-devices", daemon=True)
    _probe_thread.start()
    if not bpy.app.background:
        bpy.app.timers.register(_redraw_when_probed, first_interval=0.5)


def _redraw_when_probed():
    """Timer: redraw the preferences once the device probe has finished (the thread cannot)."""
    if _probe_thread is not None and _probe_thread.is_alive():
        return 0.5
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in ("PREFERENCES", "VIEW_3D"):
                area.tag_redraw()
    return None


def device_choices() -> list[T.Device] | None:
    """The probed devices (CPU first), or None while they are unknown."""
    return T.devices_known() if available() else [T.Device("cpu", "CPU")]


# ---------------------------------------------------------------------------------------------
# jobs


def _finished(result: T.Installed):
    """Main thread, after a successful install: torch imports from the folder from now on."""
    global _removed_while_loaded
    f = folder()
    f.activate()
    T.forget_devices()
    if "torch" not in sys.modules:
        _removed_while_loaded = False
    return None


def install_task(build_id: str = "", version: str = T.TORCH_VERSION, index_url: str = "",
                 wheel: str = "") -> BackgroundTask:
    """The background job of *Install PyTorch* (``wheel`` empty: from the index of the build
    ``build_id``, or ``index_url`` when given) or *Install from File…* (``wheel``: a .whl;
    its folder is searched for the dependencies too, and the index only with online access)."""
    f = folder()
    online = bool(getattr(bpy.app, "online_access", True))
    pip = pip_command()
    if wheel:
        path = Path(bpy.path.abspath(wheel))
        T.check_wheel_file(path)
        requirements = [str(path)]
        kwargs = {"find_links": [path.parent], "no_index": not online}
    else:
        if not online:
            raise SDFReconError("Blender's online access is off: allow it in Preferences > "
                                "System > Network, or use Install from File.")
        offered = {b.id: b for b in T.builds()}
        if not offered:
            raise SDFReconError(T.no_build_reason())
        build = offered.get(build_id) or next(iter(offered.values()))
        version = (version or T.TORCH_VERSION).strip()
        requirements = [f"torch=={version}"]
        kwargs = {"index_url": index_url.strip() or build.index_url}

    def work(progress):
        return T.install(f, requirements, pip=pip, python=sys.executable, progress=progress,
                         **kwargs)

    def describe(result: T.Installed):
        where = "CUDA" if result.cuda else ("Apple MPS" if result.mps else "CPU")
        then = ("Restart Blender to use it (the one removed before is still loaded)."
                if _removed_while_loaded else "The learned methods are available.")
        return (f"installed PyTorch {result.version} ({result.megabytes:.0f} MB, "
                f"{result.seconds:.0f} s; {where}). {then}")

    return BackgroundTask(JOB_KEY, "install", work, _finished, describe)


def remove() -> str:
    """Delete the add-on's torch; a one-line outcome for the report."""
    global _removed_while_loaded
    f = folder()
    if not f.site.exists():
        return "The add-on has not installed PyTorch; nothing to remove."
    loaded = sys.modules.get("torch")
    from_here = loaded is not None and str(getattr(loaded, "__file__", "")).startswith(
        str(f.site))
    outcome = f.remove()
    if from_here:
        _removed_while_loaded = True
    if outcome == "at restart":
        return "PyTorch's files are in use: they are removed when Blender restarts."
    if from_here:
        return "Removed PyTorch; it stays loaded in this session until Blender restarts."
    return "Removed PyTorch."


def log_path() -> Path:
    return folder().log
