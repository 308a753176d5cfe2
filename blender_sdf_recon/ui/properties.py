"""PropertyGroups generated from the core settings dataclasses, so the panel cannot drift from the
CLI and the Python API. ``Scene.sdf_recon`` holds the settings of the next reconstruction."""

from __future__ import annotations

from dataclasses import fields

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..core import methods
from ..core import settings as S
from ..core.eval.metrics import (
    ERROR_LEGEND_STOPS,
    EVALUATION,
    EvaluationSettings,
    error_legend,
)
from ..core.spaces import GenerationSettings, InterpolationSettings

_INT32 = 2**31 - 1
_applying_preset = False


#: options of a path property: "//" (relative to the .blend) is supported from Blender 4.5 on,
#: which warns for a relative path in a property that does not say so (4.2 knows no such flag)
_PATH = {"options": {"PATH_SUPPORTS_BLEND_RELATIVE"}} if bpy.app.version >= (4, 5, 0) else {}


def _label(f, meta) -> str:
    return meta.get("label") or f.name.replace("_", " ").title()


def _float_precision(default: float) -> int:
    if default == 0 or abs(default) >= 0.1:
        return 3
    digits = 0
    value = abs(default)
    while value < 0.1 and digits < 8:
        value *= 10
        digits += 1
    return min(digits + 2, 8)


def make_property(f, meta, update=None):
    """The bpy property for one dataclass field."""
    kw = {"name": _label(f, meta), "description": meta.get("help", "")}
    if update is not None:
        kw["update"] = update
    default = f.default
    if meta.get("choices"):
        return EnumProperty(items=[tuple(c) for c in meta["choices"]], default=default, **kw)
    if isinstance(default, bool):
        return BoolProperty(default=default, **kw)
    if isinstance(default, int):
        lo = max(-_INT32, int(meta["min"])) if meta.get("min") is not None else -_INT32
        hi = min(_INT32, int(meta["max"])) if meta.get("max") is not None else _INT32
        return IntProperty(default=default, min=lo, max=hi, **kw)
    if isinstance(default, float):
        extra = {}
        if meta.get("min") is not None:
            extra["min"] = float(meta["min"])
        if meta.get("max") is not None:
            extra["max"] = float(meta["max"])
        return FloatProperty(default=default, precision=_float_precision(default), **extra, **kw)
    if isinstance(default, str):
        subtype = meta.get("subtype") or "NONE"
        extra = _PATH if subtype in ("FILE_PATH", "DIR_PATH") else {}
        return StringProperty(default=default, subtype=subtype, **extra, **kw)
    raise TypeError(f"no property type for field {f.name}")


def _presets_of(pg) -> dict:
    """The presets of the method whose settings group ``pg`` is."""
    owner = getattr(type(pg), "sdf_recon_method", None)
    method = methods.REGISTRY.get(owner)
    return method.presets if method is not None else {}


def _edited(self, context):
    """Editing a hyperparameter by hand makes the recipe Custom."""
    if _applying_preset or self.preset == "custom":
        return
    if values_differ(self, _presets_of(self).get(self.preset, {})):
        self.preset = "custom"


def _preset_changed(self, context):
    if self.preset in _presets_of(self):
        apply_preset(self, self.preset)


def values_differ(pg, values: dict) -> bool:
    for key, value in values.items():
        current = getattr(pg, key)
        if isinstance(value, float):
            if abs(current - value) > 1e-9 * max(1.0, abs(value)):
                return True
        elif current != value:
            return True
    return False


def apply_preset(pg, name: str) -> None:
    global _applying_preset
    _applying_preset = True
    try:
        for key, value in _presets_of(pg)[name].items():
            setattr(pg, key, value)
    finally:
        _applying_preset = False


def _group_class(method):
    """The PropertyGroup of ``method``'s settings (``scene.sdf_recon.<id>``); with presets, a
    ``preset`` field applies one and editing any other value switches it to custom."""
    annotations = {}
    for f, meta in S.iter_fields(method.settings):
        if not meta.get("ui", True):
            continue
        update = None
        if method.presets:
            update = _preset_changed if f.name == "preset" else _edited
        annotations[f.name] = make_property(f, meta, update)
    return type(f"SDF_RECON_PG_{method.id}", (bpy.types.PropertyGroup,),
                {"__annotations__": annotations, "__module__": __name__,
                 "sdf_recon_method": method.id})


_SPACE_ITEMS: list = []


def _space_models():
    """The enum items of the registered shape-space models (kept alive: Blender needs the
    strings of a dynamic enum to outlive the call)."""
    from ..core import spaces

    _SPACE_ITEMS[:] = [(m.id, m.label, m.description) for m in spaces.REGISTRY.values()]
    return _SPACE_ITEMS


def _is_mesh(self, obj):
    return obj.type == "MESH"


def _field_property(cls, name: str):
    """The bpy property of one field of a settings dataclass."""
    f = cls.__dataclass_fields__[name]
    return make_property(f, f.metadata)


#: the panel's own state beside the settings
_top = {}
_top.update({
    "points_object": PointerProperty(
        type=bpy.types.Object, name="Points", poll=_is_mesh,
        description="The point object (or any mesh) to reconstruct; empty: the active object"),
    "reference_object": PointerProperty(
        type=bpy.types.Object, name="Reference", poll=_is_mesh,
        description="Ground-truth mesh to score a reconstruction against"),
    "show_advanced": BoolProperty(name="Advanced", default=False),
    "hide_older_results": BoolProperty(
        name="Hide Older Results", default=True,
        description="Hide the earlier results of the same points when a new one appears "
                    "(they sit on top of each other); each points object's results are in "
                    "its own '<points> results' collection"),
    "reference_kind": EnumProperty(
        name="Reference", default="OBJECT",
        items=[("OBJECT", "Object", "A mesh object in the scene (world space)"),
               ("SPHERE", "Sphere", "An exact sphere (centre and radius)"),
               ("FILE", "File", "A .ply or .obj mesh file")],
        description="The ground truth to score a reconstruction against"),
    "sphere_center": FloatVectorProperty(name="Centre", size=3, default=(0.0, 0.0, 0.0),
                                         subtype="TRANSLATION"),
    "sphere_radius": FloatProperty(name="Radius", default=1.0, min=1e-9),
    "reference_file": StringProperty(name="File", subtype="FILE_PATH", **_PATH, default="",
                                     description="A .ply or .obj mesh to score against"),
    "tau_percent": FloatProperty(
        name="F-score τ %", default=100 * EVALUATION.tau_rel, min=0.001, max=100.0,
        description="F-score distance threshold, in percent of the reference's bounding-box "
                    "diagonal"),
    "metric_samples": _field_property(EvaluationSettings, "samples"),
    "emd_samples": _field_property(EvaluationSettings, "emd_samples"),
    "figure_path": StringProperty(name="Figure", subtype="FILE_PATH", **_PATH, default="",
                                  description="Where Render Comparison writes its PNG"),
    "figure_engine": EnumProperty(name="Engine", default="WORKBENCH",
                                  items=[("WORKBENCH", "Workbench", "Fast, no GPU needed"),
                                         ("CYCLES", "Cycles", "Path traced on the CPU")]),
    "figure_cell_size": IntProperty(name="Cell Size", default=400, min=64, max=2048,
                                    subtype="PIXEL"),
    "figure_colours": BoolProperty(name="Colours", default=True,
                                   description="Draw points and results that carry colours "
                                               "in them (off: the plain materials). Error "
                                               "colours from Evaluate come first"),
    "space_collection": StringProperty(
        name="Collection", subtype="DIR_PATH", **_PATH, default="",
        description="A shape collection folder (collection.json and its meshes): made from "
                    "the selected objects, or by 'collection generate' / 'collection import'"),
    "space_file": StringProperty(
        name="Space", subtype="FILE_PATH", **_PATH, default="",
        description="The shape-space file: written by Train, read by Interpolate and Generate "
                    "(and by the Prior method)"),
    "space_model": EnumProperty(
        name="Model", default=0,
        items=lambda self, context: _space_models(),
        description="The kind of shape space to train"),
    "space_preset": EnumProperty(
        name="Preset", default="fast",
        items=[("fast", "Fast", "Sized for a laptop's CPU: minutes"),
               ("reference", "Reference", "The paper's hyperparameters (hours to days on a "
                                          "CPU)")],
        description="The training recipe"),
    "space_epochs": IntProperty(name="Epochs", default=0, min=0, max=100000,
                                description="Passes over the collection; 0: the preset's"),
    "interp_from": StringProperty(name="From", default="",
                                  description="A training shape of the space, by name"),
    "interp_to": StringProperty(name="To", default="",
                                description="Another training shape of the space"),
    # the command line's defaults and ranges (space interpolate / generate)
    "interp_steps": _field_property(InterpolationSettings, "steps"),
    "interp_resolution": _field_property(InterpolationSettings, "resolution"),
    "gen_count": _field_property(GenerationSettings, "count"),
    "gen_seed": _field_property(GenerationSettings, "seed"),
    "gen_resolution": _field_property(GenerationSettings, "resolution"),
    "remesh_resolution": IntProperty(
        name="Re-mesh Resolution", default=256, min=8, max=2048,
        description="Resolution for re-extracting a Neural result from its saved decoder"),
})


def _legend_color(stop: float):
    color = error_legend(1.0, (stop,))[0][1]
    return lambda self: color


#: the swatches of the error-colour key (read-only: each shows its fixed colour)
SDF_RECON_PG_legend = type("SDF_RECON_PG_legend", (bpy.types.PropertyGroup,), {
    "__annotations__": {
        f"c{i}": FloatVectorProperty(name=f"Error colour {i}", subtype="COLOR", size=4,
                                     get=_legend_color(stop), min=0.0, max=1.0)
        for i, stop in enumerate(ERROR_LEGEND_STOPS)},
    "__module__": __name__})


def build_classes() -> list:
    """The PropertyGroup classes, made from the method registry as it is now: one group per
    method with settings, and ``SDF_RECON_PG_settings`` (the common fields, a pointer per
    method, and the panel's own state). Registration calls this, so a method registered
    before the add-on is enabled has its settings in the panel."""
    groups = [_group_class(m) for m in methods.REGISTRY.values() if m.settings is not None]
    annotations = {f.name: make_property(f, meta)
                   for f, meta in S.iter_fields(S.ReconstructionSettings)}
    annotations.update({g.sdf_recon_method: PointerProperty(type=g) for g in groups})
    annotations.update(_top)
    settings = type("SDF_RECON_PG_settings", (bpy.types.PropertyGroup,),
                    {"__annotations__": annotations, "__module__": __name__})
    return [SDF_RECON_PG_legend, *groups, settings]


#: the classes of the current registration (``registration.register`` rebuilds them)
CLASSES = build_classes()


def _value(pg, name):
    value = getattr(pg, name)
    if isinstance(value, float):
        # Blender stores floats in single precision: 0.1 comes back as 0.10000000149; keep the
        # value the user typed so settings (and their JSON record) read as entered
        value = float(f"{value:.7g}")
    return value


def settings_from_props(pg, device: str | None = None) -> S.ReconstructionSettings:
    """The core settings the panel describes (``device`` comes from the preferences)."""
    top = {f.name: _value(pg, f.name) for f, _ in S.iter_fields(S.ReconstructionSettings)}
    groups = {}
    for group, cls in S.GROUPS.items():
        sub = getattr(pg, group, None)
        if sub is None:  # a method registered after the panel's properties were made
            continue
        values = {}
        for f, meta in S.iter_fields(cls):
            if not meta.get("ui", True):
                continue
            value = _value(sub, f.name)
            if meta.get("subtype") in ("FILE_PATH", "DIR_PATH") and value:
                value = bpy.path.abspath(value)  # "//model.safetensors" next to the .blend
            values[f.name] = value
        groups[group] = cls(**values)
    if device:
        # the preference reaches every method with a device, as far as it can run there
        for sub in groups.values():
            meta = {f.name: f.metadata for f in fields(type(sub))}.get("device")
            if meta is not None and meta.get("choices"):
                sub.device = device if device in [c[0] for c in meta["choices"]] else "cpu"
    return S.ReconstructionSettings(**top, **groups)


def props_from_settings(pg, settings: S.ReconstructionSettings) -> None:
    """Write core settings into the panel (e.g. to re-run a stored result)."""
    global _applying_preset
    for f, _ in S.iter_fields(S.ReconstructionSettings):
        setattr(pg, f.name, getattr(settings, f.name))
    _applying_preset = True
    try:
        for group, cls in S.GROUPS.items():
            sub_settings = settings.group(group)
            sub = getattr(pg, group, None)
            if sub is None:
                continue
            for f, meta in S.iter_fields(cls):
                if meta.get("ui", True):
                    setattr(sub, f.name, getattr(sub_settings, f.name))
    finally:
        _applying_preset = False


def register_properties():
    bpy.types.Scene.sdf_recon = PointerProperty(type=CLASSES[-1])
    bpy.types.WindowManager.sdf_recon_legend = PointerProperty(type=SDF_RECON_PG_legend)


def unregister_properties():
    del bpy.types.WindowManager.sdf_recon_legend
    del bpy.types.Scene.sdf_recon

