"""What the operators do, as plain functions a script can call (blocking).

    import bpy
    from blender_sdf_recon import blender as sdf
    obj = sdf.import_points("bunny.pts")
    result_obj, result = sdf.reconstruct_object(obj, sdf.ReconstructionSettings())

The split into :func:`job_inputs` (main thread: copy what the worker needs out of bpy),
:func:`run_job` (any thread: no bpy) and :func:`finish_job` (main thread: build datablocks)
is what the modal operator uses to keep Blender responsive.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from .. import core
from ..core import methods
from ..core.errors import SDFReconError
from ..core.settings import ReconstructionSettings
from . import objects

RESULT_KEY = "sdf_recon"


def read_cloud(path, estimate_normals: bool = True):
    """Read and validate a point file; without normals it is refused unless
    ``estimate_normals`` (then ``cloud.normals`` is None)."""
    return core.read_points(path, require_normals=not estimate_normals)


def make_points_object(path, cloud, collection=None, estimate_now: bool = True,
                       neighbors: int = 8):
    """The point object for a read cloud, named after the file. A cloud without normals gets
    ``obj["sdf_recon_estimated_normals"] = True``, and estimated normals when ``estimate_now``
    (else the caller starts the estimation, e.g. in the background)."""
    normals = cloud.normals
    missing = normals is None
    if missing and estimate_now:
        from ..core.cloud import normals as normals_mod

        normals, _ = normals_mod.estimate_oriented(cloud.points, neighbors)
    obj = objects.create_points_object(Path(path).stem, cloud.points, normals,
                                       collection=collection, source=str(Path(path).resolve()))
    if missing:
        obj["sdf_recon_estimated_normals"] = True
    return obj


def import_points(path, collection=None, estimate_normals: bool = True, neighbors: int = 8):
    """Read a point file (.pts/.xyz/.ply) and create a point object named after the file
    (blocking). A file without normals gets estimated ones when ``estimate_normals``;
    otherwise it is refused with a message saying how to get normals."""
    return make_points_object(path, read_cloud(path, estimate_normals), collection,
                              estimate_now=True, neighbors=neighbors)


def export_points(obj, path, world: bool = True) -> int:
    """Write a mesh object's vertices and normals as ``x y z nx ny nz`` lines; returns count."""
    pts, normals = objects.read_points(obj, world=world)
    if normals is None:
        raise SDFReconError(f"'{obj.name}' has no normals to export (no 'normal' attribute and no "
                            "faces). Estimate normals first.")
    if len(pts) == 0:
        raise SDFReconError(f"'{obj.name}' has no vertices to export.")
    core.write_points(path, pts, normals)
    return len(pts)


@dataclass
class JobInputs:
    """Everything a reconstruction needs, copied out of bpy on the main thread."""

    object_name: str
    result_name: str
    points: np.ndarray
    normals: np.ndarray | None
    matrix_world: np.ndarray
    settings: ReconstructionSettings
    collection_name: str | None = None
    extra: dict = field(default_factory=dict)


def job_inputs(obj, settings: ReconstructionSettings) -> JobInputs:
    if obj is None:
        raise SDFReconError("choose a points object first (the SDF Recon panel's 'Points' field, "
                            "or make one active).")
    if obj.type != "MESH":
        raise SDFReconError(f"'{obj.name}' is a {obj.type.lower()} object; reconstruction needs a "
                            "mesh or point object (import a .pts file first).")
    pts, normals = objects.read_points(obj, world=False)
    if len(pts) == 0:
        raise SDFReconError(f"'{obj.name}' has no vertices.")
    needs = methods.get(settings.method).needs_normals
    if normals is None and settings.normals == "given" and needs:
        raise SDFReconError(f"'{obj.name}' has no normals (no 'normal' attribute and no faces). "
                            "Set Normals to 'Estimate' in the panel, or run Estimate Normals.")
    collection = obj.users_collection[0].name if obj.users_collection else None
    return JobInputs(object_name=obj.name, result_name=f"{obj.name}_{settings.method}",
                     points=pts.copy(), normals=None if normals is None else normals.copy(),
                     matrix_world=np.array([list(r) for r in obj.matrix_world]),
                     settings=copy.deepcopy(settings), collection_name=collection,
                     extra={"placement": objects.placement(obj)})


def run_job(inputs: JobInputs, progress: core.Progress | None = None) -> core.ReconstructionResult:
    """The heavy part: no bpy, safe in a worker thread."""
    return core.reconstruct(inputs.points, inputs.normals, inputs.settings, progress)


def results_collection(points_name: str, parent_name: str | None = None):
    """The collection ``<points> results`` that holds the reconstructions of one points object,
    inside the points object's own collection (made when missing)."""
    parent = bpy.data.collections.get(parent_name) if parent_name else None
    if parent is None:
        parent = bpy.context.scene.collection
    name = f"{points_name} results"
    found = parent.children.get(name)
    if found is None:
        found = bpy.data.collections.new(name)
        parent.children.link(found)
    return found


def hide_older_results(collection, points_name: str) -> list[str]:
    """Hide (in the viewport, as the eye icon does) the results of ``points_name`` already in
    ``collection``, so the newest is the one seen (two results of the same points sit on top of
    each other and z-fight). Returns the names hidden."""
    hidden = []
    for obj in collection.objects:
        record = result_record(obj)
        if record is None or record.get("source_object") != points_name:
            continue
        try:
            if not obj.hide_get():
                obj.hide_set(True)
                hidden.append(obj.name)
        except RuntimeError:
            pass  # not in this view layer
    return hidden


def finish_job(inputs: JobInputs, result: core.ReconstructionResult):
    """Create the result object in ``<points> results`` (main thread), hiding the older results
    of the same points unless ``inputs.extra["hide_older"]`` is False. Returns it."""
    collection = results_collection(inputs.object_name, inputs.collection_name)
    t0 = time.perf_counter()
    if inputs.extra.get("hide_older", True):
        hide_older_results(collection, inputs.object_name)
    name = objects.unique_name(inputs.result_name)
    obj = objects.insert_mesh(name, result.mesh, matrix_world=inputs.matrix_world,
                              collection=collection)
    for key, value in inputs.extra.get("placement", {}).items():
        obj[key] = value  # the result sits where its georeferenced points are, exactly
    result.timings["insert"] = time.perf_counter() - t0
    record = {
        "source_object": inputs.object_name,
        "method": inputs.settings.method,
        "settings": inputs.settings.to_dict(),
        "timings": {k: round(v, 4) for k, v in result.timings.items()},
        "stats": _jsonable(result.stats),
        "vertices": result.mesh.num_vertices,
        "faces": result.mesh.num_faces,
    }
    if result.model_path:
        record["model_path"] = result.model_path
    objects.store_json(obj, RESULT_KEY, record)
    return obj


def default_model_path(object_name: str, folder: str = "") -> str:
    """Where a newly trained decoder is saved: ``folder`` if given, else a ``sdf_models`` folder
    next to the .blend, else (unsaved file) the add-on's user folder or the temp folder."""
    import re
    import tempfile

    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", object_name) or "points"
    stamp = time.strftime("%y%m%d")
    if folder:
        base = Path(bpy.path.abspath(folder))
    elif bpy.data.filepath:
        base = Path(bpy.data.filepath).parent / "sdf_models"
    else:
        base = None
        package = __package__.rsplit(".", 1)[0]
        if package.startswith("bl_ext."):
            try:
                base = Path(bpy.utils.extension_path_user(package, path="models", create=True))
            except (ValueError, RuntimeError):
                base = None
        if base is None:
            base = Path(tempfile.gettempdir()) / "blender_sdf_recon_models"
    import uuid

    # safetensors: no pickle at all; short enough to read in the sidebar:
    # "bunny-1000_261216_4a8a.safetensors" (the day; the random part keeps names apart)
    return str(base / f"{safe}_{stamp}_{uuid.uuid4().hex[:4]}.safetensors")


def remesh_object(obj, resolution: int, adaptive: bool = True, progress=None,
                  device: str = "cpu", max_memory_gb: float = 8.0):
    """Re-extract a neural result's surface from its saved decoder at ``resolution`` and swap the
    new mesh into the object (same object, transform and name). Returns the core result."""
    record = result_record(obj)
    if not record or not record.get("model_path"):
        raise SDFReconError(f"'{obj.name if obj else None}' has no saved decoder to re-mesh "
                            "(only Neural results that were saved can be re-meshed).")
    padding = record.get("settings", {}).get("padding")
    result = core.remesh(record["model_path"], resolution=resolution, padding=padding,
                         adaptive=adaptive, progress=progress, device=device,
                         max_memory_gb=max_memory_gb)
    apply_remesh(obj, result, resolution)
    return result


def apply_remesh(obj, result, resolution: int) -> None:
    """Swap a re-meshed surface into a result object and note it in its record (main thread)."""
    record = result_record(obj) or {}
    replace_mesh(obj, result.mesh)  # a new mesh: the old error attributes went with the old one
    if record.pop("metrics", None) is not None:
        record["metrics_cleared"] = "re-meshed; run Evaluate again"
    record["resolution"] = resolution
    record["vertices"], record["faces"] = result.mesh.num_vertices, result.mesh.num_faces
    record.setdefault("remesh_timings", {})[str(resolution)] = {
        k: round(v, 4) for k, v in result.timings.items()}
    objects.store_json(obj, RESULT_KEY, record)


def replace_mesh(obj, mesh) -> None:
    """Give ``obj`` a new mesh datablock built from ``mesh`` (old one removed if unused)."""
    old = obj.data
    tmp = objects.insert_mesh(old.name, mesh, collection=None, link=False)
    new = tmp.data
    bpy.data.objects.remove(tmp)
    for mat in old.materials:
        new.materials.append(mat)
    obj.data = new
    if old.users == 0:
        bpy.data.meshes.remove(old)
    new.name = obj.name


def reconstruct_object(obj, settings: ReconstructionSettings | None = None,
                       progress: core.Progress | None = None):
    """Blocking reconstruction of a point object; returns (result object, ReconstructionResult)."""
    inputs = job_inputs(obj, settings or ReconstructionSettings())
    result = run_job(inputs, progress)
    return finish_job(inputs, result), result


def mesh_seconds(record: dict) -> tuple[float | None, str]:
    """(seconds, what) of the work that made a result's current mesh: its re-mesh when it was
    re-meshed (the training time belongs to the first mesh), else the reconstruction."""
    resolution = record.get("resolution")
    remeshed = record.get("remesh_timings", {}).get(str(resolution)) if resolution else None
    if remeshed and "total" in remeshed:
        return remeshed["total"], f"Re-meshed at {resolution}"
    total = record.get("timings", {}).get("total")
    return total, "Reconstructed"


def device_used(record: dict) -> str:
    """Where a result's learned steps ran, from its stats: 'CPU (1 thread)', 'CUDA (cuda:0)',
    'Apple MPS'; '' for a method that records none (the tangent plane)."""
    found = []

    def walk(value):
        if isinstance(value, dict):
            device = value.get("device")
            if isinstance(device, str) and device:
                found.append((device, value.get("threads")))
            for item in value.values():
                walk(item)

    walk(record.get("stats", {}))
    if not found:
        return ""
    device, threads = found[0]
    kind = device.split(":")[0]
    if kind == "cpu":
        return f"CPU ({threads} thread{'s' if threads != 1 else ''})" if threads else "CPU"
    if kind == "cuda":
        return f"CUDA ({device})"
    if kind == "mps":
        return "Apple MPS"
    return device


def result_record(obj) -> dict | None:
    """The settings, timings, stats (and metrics) stored on a result object."""
    return objects.load_json(obj, RESULT_KEY) if obj is not None else None


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def normals_task_inputs(obj):
    """Numpy copies of a point object's positions and normals (main thread)."""
    if obj is None or obj.type != "MESH":
        raise SDFReconError("choose a point object (or any mesh) first.")
    pts, normals = objects.read_points(obj, world=False)
    if len(pts) < 4:
        raise SDFReconError(f"'{obj.name}' has {len(pts)} vertices; at least 4 are needed.")
    return obj.name, pts.copy(), None if normals is None else normals.copy()


def save_blend(path, name: str, cloud, result: core.ReconstructionResult) -> None:
    """Write a .blend holding the point object and the result (for the CLI's --blend)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    points = result.points if result.points is not None else cloud.points
    normals = result.normals if result.normals is not None else cloud.normals
    obj = objects.create_points_object(name, points, normals, collection=scene.collection,
                                       source=cloud.path)
    # the result mesh is in the file's coordinates; in the scene it is local to the points
    # object, which sits at the cloud's local origin when the cloud is georeferenced
    offset = objects.exact_translation(obj)
    local = core.Mesh(result.mesh.vertices - offset, result.mesh.faces, dict(result.mesh.info))
    local_result = copy.copy(result)
    local_result.mesh = local
    inputs = JobInputs(object_name=obj.name, result_name=f"{obj.name}_{result.settings.method}",
                       points=points, normals=normals,
                       matrix_world=np.array([list(r) for r in obj.matrix_world]),
                       settings=result.settings, extra={"placement": objects.placement(obj)})
    finish_job(inputs, local_result)
    bpy.ops.wm.save_as_mainfile(filepath=str(Path(path).resolve()))
