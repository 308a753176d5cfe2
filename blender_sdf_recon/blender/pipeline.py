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
from . import compat, display, objects, render

RESULT_KEY = "sdf_recon"
#: the material of a result mesh with colours: Principled Base Color from its colour attribute
RESULT_COLOR_MATERIAL = "SDF Recon Result Colour"
#: its viewport colour (Workbench's Material colouring) and a result's look without colours
RESULT_COLOR = (0.62, 0.70, 0.82, 1.0)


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
                                       collection=collection, source=str(Path(path).resolve()),
                                       attributes=getattr(cloud, "attributes", None))
    if missing:
        obj["sdf_recon_estimated_normals"] = True
    return obj


def import_points(path, collection=None, estimate_normals: bool = True, neighbors: int = 8):
    """Read a point file (.pts/.xyz/.ply/.las/.laz/.e57) and create a point object named after
    the file, with the file's colour and intensity (blocking). A file without normals gets
    estimated ones when ``estimate_normals``; otherwise it is refused with a message saying
    how to get normals."""
    return make_points_object(path, read_cloud(path, estimate_normals), collection,
                              estimate_now=True, neighbors=neighbors)


def export_points(obj, path, world: bool = True) -> int:
    """Write a mesh object's vertices and normals: ``x y z nx ny nz`` lines (.pts/.xyz), or a
    binary PLY, which also holds its colours (8-bit sRGB ``red green blue``) and intensity.
    Returns the count."""
    pts, normals = objects.read_points(obj, world=world)
    if normals is None:
        raise SDFReconError(f"'{obj.name}' has no normals to export (no 'normal' attribute and no "
                            "faces). Estimate normals first.")
    if len(pts) == 0:
        raise SDFReconError(f"'{obj.name}' has no vertices to export.")
    attributes = objects.read_attributes(obj)
    if attributes and Path(path).suffix.lower() == ".ply":
        from ..core.io import pointio

        pointio.write_points_ply(path, pts, normals, binary=True, attributes=attributes)
    else:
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
    #: per-point colour and intensity (core.cloud.attributes) read from the points object
    attributes: dict = field(default_factory=dict)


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
    attributes = objects.read_attributes(obj) if getattr(settings, "colour", True) else {}
    return JobInputs(object_name=obj.name, result_name=f"{obj.name}_{settings.method}",
                     points=pts.copy(), normals=None if normals is None else normals.copy(),
                     matrix_world=np.array([list(r) for r in obj.matrix_world]),
                     settings=copy.deepcopy(settings), collection_name=collection,
                     extra={"placement": objects.placement(obj)}, attributes=attributes)


def run_job(inputs: JobInputs, progress: core.Progress | None = None) -> core.ReconstructionResult:
    """The heavy part: no bpy, safe in a worker thread."""
    linear = world_linear(inputs)
    if linear is None:
        return _reconstruct(inputs.points, inputs.normals, inputs, progress)
    # the Prior's pose is found in the scene's frame (its up axis is the scene's +Z, and the
    # object's own turn and scale are part of what is fitted): the points go in turned and
    # scaled as the scene shows them (no translation, so no digits are lost) and the mesh
    # comes back into the object's frame, where the result object shares its transform
    inverse = np.linalg.inv(linear)
    normals = None
    if inputs.normals is not None:
        normals = inputs.normals @ inverse  # directions: the inverse transpose
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    result = _reconstruct(inputs.points @ linear.T, normals, inputs, progress)
    result.mesh.vertices = result.mesh.vertices @ inverse.T
    result.points = result.points @ inverse.T
    result.origin = np.asarray(result.origin) @ inverse.T
    if result.normals is not None:
        n = result.normals @ linear
        result.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    result.stats.setdefault("prior", {})["object_transform"] = [[float(v) for v in row]
                                                                for row in linear]
    return result


def world_linear(inputs: JobInputs) -> np.ndarray | None:
    """The object's turn and scale (3, 3) when the job fits a pose in the scene's frame and
    the object has one; None otherwise."""
    st = inputs.settings
    if st.method != "prior" or st.group("prior").frame != "pose":
        return None
    linear = np.asarray(inputs.matrix_world, dtype=np.float64)[:3, :3]
    if np.allclose(linear, np.eye(3), rtol=0.0, atol=1e-12) or \
            not abs(np.linalg.det(linear)) > 1e-12:
        return None
    return linear


def _reconstruct(points, normals, inputs: JobInputs, progress):
    if inputs.attributes:
        return core.reconstruct(points, normals, inputs.settings, progress,
                                attributes=inputs.attributes)
    return core.reconstruct(points, normals, inputs.settings, progress)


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
    if objects.COLOR_ATTRIBUTE in obj.data.color_attributes:
        render.assign_material(obj, result_color_material())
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


def result_color_material():
    """The material that shows a result's colours: Principled Base Color from a Color
    Attribute node reading :data:`objects.COLOR_ATTRIBUTE` (rendered in Cycles and EEVEE,
    seen in material preview; solid mode's Attribute colouring reads the attribute itself)."""
    mat = bpy.data.materials.get(RESULT_COLOR_MATERIAL)
    if mat is not None:
        return mat
    mat = display._ensure_material(RESULT_COLOR_MATERIAL, RESULT_COLOR)
    tree = compat.material_node_tree(mat)
    bsdf = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    attr = tree.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = objects.COLOR_ATTRIBUTE
    attr.location = (bsdf.location.x - 250, bsdf.location.y)
    tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def carried_attributes(record: dict | None) -> list[str]:
    """The per-point attributes a result carries from its points, from its record: e.g.
    ``["color", "intensity"]`` (empty when none, or for a result made before colours)."""
    stats = (record or {}).get("stats", {})
    carried = stats.get("attributes", {}).get("carried", []) if isinstance(stats, dict) else []
    return [str(n) for n in carried]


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
    """Give ``obj`` a new mesh datablock built from ``mesh`` (old one removed if unused). A
    result with colours keeps them: a new mesh without attributes of its own gets the old
    mesh's, carried from its nearest old vertices (:func:`..core.cloud.attributes.transfer`)."""
    old = obj.data
    carried = objects.read_attributes(obj) if not mesh.attributes else {}
    if carried and len(old.vertices) and mesh.num_vertices:
        from ..core.cloud import attributes as attrs

        n = len(old.vertices)
        old_verts = np.empty(n * 3, dtype=np.float32)
        old.attributes["position"].data.foreach_get("vector", old_verts)
        old_verts = old_verts.reshape(n, 3).astype(np.float64)
        spacing = float(np.linalg.norm(np.ptp(old_verts, axis=0))) / max(np.sqrt(n), 1.0)
        mesh = copy.copy(mesh)
        mesh.attributes = attrs.transfer(old_verts, carried, mesh.vertices, spacing)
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


#: the job key of Reconstruct Selected (one batch at a time, whatever its objects): the name
#: its progress shows in the panel and the status bar
BATCH_KEY = "Reconstruct Selected"
#: the scene's custom property holding the last batch's outcome per object (JSON), for the panel
BATCH_SUMMARY_KEY = "sdf_recon_batch"
#: what the line under a batch's progress bar may hold (the sidebar's full-line room, less a
#: margin; ui.panels.FULL_LINE_CHARS measures it): a long object name is shortened to fit
BATCH_DETAIL_CHARS = 32


@dataclass
class BatchItem:
    """One object of a Reconstruct Selected: its inputs, copied on the main thread (None when
    the object was refused before the job started), and what became of it."""

    object_name: str
    inputs: JobInputs | None = None
    #: waiting, done, failed, cancelled (it was running), not started (a cancel came first)
    status: str = "waiting"
    error: str = ""
    faces: int = 0
    seconds: float = 0.0
    result_name: str = ""

    def line(self) -> str:
        """'ball: 1,234 faces, 0.4 s' / 'flat: no surface found …' / 'cube: cancelled'."""
        if self.status == "done":
            return f"{self.object_name}: {self.faces:,} faces, {self.seconds:.1f} s"
        if self.status == "failed":
            return f"{self.object_name}: {self.error}"
        return f"{self.object_name}: {self.status}"

    def to_dict(self) -> dict:
        out = {"object": self.object_name, "status": self.status, "line": self.line()}
        if self.status == "done":
            out.update(faces=self.faces, seconds=round(self.seconds, 3), result=self.result_name)
        elif self.status == "failed":
            out["error"] = self.error
        return out


def batch_items(objs, settings: ReconstructionSettings, prepare=None,
                hide_older: bool = True) -> list[BatchItem]:
    """Numpy copies for each of ``objs`` (main thread), each with its own copy of ``settings``
    (``prepare(obj, settings)`` may change it, e.g. where a trained model is saved). An object
    refused here (no vertices, no normals) is a failed item; the others go on."""
    items = []
    for obj in objs:
        item = BatchItem(obj.name)
        try:
            own = copy.deepcopy(settings)
            if prepare is not None:
                prepare(obj, own)
            item.inputs = job_inputs(obj, own)
            item.inputs.extra["hide_older"] = hide_older
        except SDFReconError as exc:
            item.status, item.error = "failed", str(exc)
        items.append(item)
    return items


class ItemProgress:
    """One object's progress inside a batch: its phases fill the object's 1/n of the batch's
    bar; the bar says which object (``training, 2 of 3``) and the line under it its name."""

    def __init__(self, batch: core.Progress, index: int, count: int, name: str):
        self._batch, self._index, self._count, self._name = batch, index, count, name
        self._weights: dict[str, float] = {}
        self._phase, self._detail, self._fraction = "starting", "", 0.0
        batch.update(self._phase_text(), index / count, detail=self._detail_text(),
                     train_loss=None, val_loss=None)

    def _phase_text(self) -> str:
        return f"{self._phase}, {self._index + 1} of {self._count}"

    def _detail_text(self) -> str:
        inner = f": {self._detail}" if self._detail else ""
        room = max(BATCH_DETAIL_CHARS - len(inner), 8)
        name = self._name if len(self._name) <= room else self._name[:room - 1] + "…"
        return name + inner

    def set_phases(self, phase_weights: dict[str, float]) -> None:
        total = sum(phase_weights.values()) or 1.0
        self._weights = {k: v / total for k, v in phase_weights.items()}

    def update(self, phase: str | None = None, fraction: float = 0.0, detail: str | None = None,
               **losses) -> None:
        phase = phase or self._phase
        if detail is not None:
            self._detail = detail
        elif phase != self._phase:
            self._detail = ""
        fraction = min(max(fraction, 0.0), 1.0)
        if phase in self._weights:
            done = 0.0
            for name, weight in self._weights.items():
                if name == phase:
                    self._fraction = max(self._fraction, done + weight * fraction)
                    break
                done += weight
        elif not self._weights:
            self._fraction = max(self._fraction, fraction)
        self._phase = phase
        self._batch.update(self._phase_text(), (self._index + self._fraction) / self._count,
                           detail=self._detail_text(), **losses)

    def check(self) -> None:
        self._batch.check()

    def cancel(self) -> None:
        self._batch.cancel()

    @property
    def cancelled(self) -> bool:
        return self._batch.cancelled


def run_batch(items: list[BatchItem], progress: core.Progress | None, deliver) -> None:
    """The heavy part of a batch (any thread; no bpy): the items' reconstructions one after
    another, each handed to ``deliver(index, result, error, seconds)`` as it ends (``error``
    a sentence when it failed, else None). A failure does not stop the others; a cancel raises
    :class:`~..core.errors.Cancelled` out of the one running, which is not delivered."""
    import traceback

    from ..core.errors import Cancelled
    from ..core.progress import ensure

    progress = ensure(progress)
    count = len(items)
    for index, item in enumerate(items):
        progress.check()
        if item.inputs is None:
            continue  # refused before the job started: its error is already on the item
        item_progress = ItemProgress(progress, index, count, item.object_name)
        t0 = time.perf_counter()
        result, error = None, None
        try:
            result = run_job(item.inputs, item_progress)
        except Cancelled:
            raise
        except SDFReconError as exc:
            error = str(exc)
        except MemoryError:
            error = "ran out of memory; lower the resolution."
        except Exception as exc:  # a bug: the traceback for the console, a line for the user
            traceback.print_exc()
            error = f"internal error: {type(exc).__name__}: {exc}"
        deliver(index, result, error, time.perf_counter() - t0)
    progress.update(f"done, {count} of {count}", 1.0, detail="")


def finish_batch_item(item: BatchItem, result, error: str | None, seconds: float):
    """Insert one finished item's result into its ``<points> results`` (main thread), all or
    nothing; returns the new object, or None when the item failed (noted on the item)."""
    item.seconds = seconds
    if error is not None:
        item.status, item.error = "failed", error
        return None
    try:
        with objects.all_or_nothing():
            obj = finish_job(item.inputs, result)
    except SDFReconError as exc:
        item.status, item.error = "failed", str(exc)
        return None
    except MemoryError:
        item.status, item.error = "failed", "ran out of memory while inserting the mesh."
        return None
    item.status, item.faces, item.result_name = "done", result.mesh.num_faces, obj.name
    return obj


def mark_unfinished(items: list[BatchItem], error: str | None = None) -> int:
    """After a batch stopped early: the first item still waiting was running ('cancelled'),
    the rest 'not started'; with ``error`` (the job itself failed) each of them failed.
    Returns how many were marked."""
    waiting = [item for item in items if item.status == "waiting"]
    for i, item in enumerate(waiting):
        if error is not None:
            item.status, item.error = "failed", error
        else:
            item.status = "cancelled" if i == 0 else "not started"
    return len(waiting)


def batch_summary_of(items: list[BatchItem], cancelled: bool = False) -> dict:
    """The outcome of a batch: a headline and one entry per object."""
    done = sum(i.status == "done" for i in items)
    failed = sum(i.status == "failed" for i in items)
    headline = f"Reconstructed {done} of {len(items)}"
    if failed:
        headline += f", {failed} failed"
    if cancelled:
        headline += ", cancelled"
    return {"headline": headline, "done": done, "failed": failed, "cancelled": cancelled,
            "items": [i.to_dict() for i in items]}


def store_batch_summary(scene, summary: dict) -> None:
    objects.store_json(scene, BATCH_SUMMARY_KEY, summary)


def batch_summary(scene) -> dict | None:
    """The last Reconstruct Selected's outcome kept on ``scene`` (None before the first)."""
    return objects.load_json(scene, BATCH_SUMMARY_KEY) if scene is not None else None


def reconstruct_objects(objs, settings: ReconstructionSettings | None = None,
                        progress: core.Progress | None = None, hide_older: bool = True):
    """Blocking Reconstruct Selected: each of ``objs`` in turn, its result inserted as it
    finishes; a failing object does not stop the others, a cancel through ``progress`` keeps
    the ones finished. Returns the items (the outcome of each)."""
    from ..core.errors import Cancelled

    items = batch_items(objs, settings or ReconstructionSettings(), hide_older=hide_older)
    try:
        run_batch(items, progress, lambda i, r, e, s: finish_batch_item(items[i], r, e, s))
    except Cancelled:
        mark_unfinished(items)
    return items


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
    point_attributes = (getattr(result, "attributes", None) if result.points is not None
                        else getattr(cloud, "attributes", None))
    obj = objects.create_points_object(name, points, normals, collection=scene.collection,
                                       source=cloud.path, attributes=point_attributes)
    # the result mesh is in the file's coordinates; in the scene it is local to the points
    # object, which sits at the cloud's local origin when the cloud is georeferenced
    offset = objects.exact_translation(obj)
    local = core.Mesh(result.mesh.vertices - offset, result.mesh.faces, dict(result.mesh.info),
                      dict(result.mesh.attributes))
    local_result = copy.copy(result)
    local_result.mesh = local
    inputs = JobInputs(object_name=obj.name, result_name=f"{obj.name}_{result.settings.method}",
                       points=points, normals=normals,
                       matrix_world=np.array([list(r) for r in obj.matrix_world]),
                       settings=result.settings, extra={"placement": objects.placement(obj)})
    finish_job(inputs, local_result)
    bpy.ops.wm.save_as_mainfile(filepath=str(Path(path).resolve()))
