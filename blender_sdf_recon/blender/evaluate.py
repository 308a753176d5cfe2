"""Scoring a reconstruction object against a reference, and showing where it is wrong.

The work (sampling, distances, EMD) runs on numpy copies, so the operator can run it in the
background; :func:`apply_evaluation` then writes, on the main thread, the metrics into the
object's record, a per-vertex ``error`` attribute (distance to the reference, world units) and an
``error_color`` colour attribute for the viewport.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from .. import core
from ..core.eval import metrics as M
from . import objects, pipeline

ERROR_ATTRIBUTE = "error"
COLOR_ATTRIBUTE = "error_color"


def reference_from_scene(settings):
    """(reference, label, world): an object (compared in world space), the analytic sphere (in
    world space), or a mesh file (in the cloud's own coordinates, as the files it was made
    from are)."""
    kind = settings.reference_kind
    if kind == "OBJECT":
        obj = settings.reference_object
        if obj is None:
            raise core.SDFReconError("choose a reference object (a mesh) in the Evaluate "
                                     "section, or pick Sphere or File.")
        return objects.read_mesh(obj, world=True), obj.name, True
    if kind == "SPHERE":
        return M.Sphere(tuple(settings.sphere_center), float(settings.sphere_radius)), \
            "analytic sphere", True
    path = bpy.path.abspath(settings.reference_file)
    if not path:
        raise core.SDFReconError("choose a reference mesh file (.ply or .obj).")
    return core.read_mesh(path), Path(path).name, False


def evaluation_inputs(obj, reference, world: bool = True):
    """Numpy copies of what scoring ``obj`` needs (main thread); ``world``: compare in world
    space, else in the object's local coordinates."""
    if obj is None or obj.type != "MESH" or len(obj.data.polygons) == 0:
        raise core.SDFReconError("make the reconstruction (a mesh with faces) active to "
                                 "evaluate it.")
    mesh = objects.read_mesh(obj, world=world)
    # vertex errors are written per mesh vertex, so score the unevaluated mesh's vertices
    verts, _ = objects.read_points(obj, world=world)
    record = pipeline.result_record(obj) or {}
    source = bpy.data.objects.get(record.get("source_object", "")) if record else None
    input_points = None
    if source is not None:
        input_points = objects.read_points(source, world=world)[0]
    return {"name": obj.name, "mesh": mesh, "vertices": verts, "reference": reference,
            "input_points": input_points}


def run_evaluation(inputs, samples=M.EVALUATION.samples, tau_rel=M.EVALUATION.tau_rel,
                   emd_samples=M.EVALUATION.emd_samples, seed=M.EVALUATION.seed,
                   progress=None) -> dict:
    """The heavy part (any thread): metrics and per-vertex errors."""
    if progress is not None:
        progress.set_phases({"scoring": 0.8, "vertex errors": 0.2})
        progress.update("scoring", 0.0)
    m = M.evaluate(inputs["mesh"], inputs["reference"], samples=samples, tau_rel=tau_rel,
                   emd_samples=emd_samples, seed=seed, input_points=inputs["input_points"])
    if progress is not None:
        progress.update("vertex errors", 0.0)
    errors = M.as_surface(inputs["reference"]).distance(inputs["vertices"])[0]
    return {"metrics": m, "errors": errors}


def apply_evaluation(obj, output: dict, reference_label: str) -> None:
    """Write metrics, the error attribute and its colours (main thread)."""
    mesh = obj.data
    errors = output["errors"].astype(np.float32)
    if len(errors) != len(mesh.vertices):
        raise core.SDFReconError(f"'{obj.name}' changed while it was being evaluated; run "
                                 "Evaluate again.")
    attr = mesh.attributes.get(ERROR_ATTRIBUTE)
    if attr is not None:
        mesh.attributes.remove(attr)
    attr = mesh.attributes.new(ERROR_ATTRIBUTE, "FLOAT", "POINT")
    attr.data.foreach_set("value", errors)
    m = output["metrics"]
    scale = error_scale(m)
    colors = M.error_colors(errors, scale=scale)
    col = mesh.color_attributes.get(COLOR_ATTRIBUTE)
    if col is not None:
        mesh.color_attributes.remove(col)
    col = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", colors.ravel())
    mesh.color_attributes.active_color = col
    mesh.update()
    record = pipeline.result_record(obj) or {}
    record["metrics"] = {k: v for k, v in m.items()}
    record.pop("metrics_cleared", None)
    record["reference"] = reference_label
    # the key to the colours: the distance at which they turn fully red, and the diagonal
    # the percentages of the legend are of
    record["error_scale"] = scale
    record["error_scale_rel"] = 2.0 * m["tau_rel"]
    objects.store_json(obj, pipeline.RESULT_KEY, record)


def error_scale(metrics: dict) -> float:
    """The distance at which the error colours are fully red: twice the F-score's τ (white is
    τ, the F-score's own threshold)."""
    return 2.0 * float(metrics["tau"])


def legend(record: dict) -> list[tuple[str, tuple]]:
    """[(label, rgba)] of the error colours of an evaluated result: '0', '0.5 τ', …, '≥ 2 τ'
    with the distances in percent of the reference's diagonal; [] when not evaluated."""
    scale_rel = record.get("error_scale_rel")
    if not record.get("metrics") or scale_rel is None:
        return []
    rows = []
    for (distance, color), stop in zip(M.error_legend(float(scale_rel)), M.ERROR_LEGEND_STOPS,
                                       strict=True):
        text = f"{100 * distance:.3g}% of diagonal"
        if stop == 1.0:
            text = "≥ " + text
        elif stop == 0.5:
            text += " (τ)"
        rows.append((text, color))
    return rows


def show_error_colors(context) -> None:
    """Switch solid-mode viewports to show the active colour attribute."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for space in area.spaces:
                if space.type == "VIEW_3D":
                    space.shading.color_type = "VERTEX"


def evaluate_object(obj, reference, label="reference", world: bool = True, **kw) -> dict:
    """Blocking: score ``obj`` against ``reference`` and write the results onto it."""
    output = run_evaluation(evaluation_inputs(obj, reference, world), **kw)
    apply_evaluation(obj, output, label)
    return output["metrics"]
