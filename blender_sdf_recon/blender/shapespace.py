"""Shape spaces in Blender: a collection from the selected mesh objects, training a space, an
interpolation laid out as an animation, and new shapes drawn from a space's generator laid out
in a grid. Each is a :class:`~.background.BackgroundTask`
(numpy copies taken on the main thread, the heavy part in a worker, datablocks made at finish),
so the Shape Space panel's operators run them modally with progress and cancel, and scripts
run them blocking."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import bpy
import numpy as np

from ..core.errors import NoSurfaceError, SDFReconError
from ..core.progress import CheckOnly
from ..core.spaces import GenerationSettings, InterpolationSettings
from . import objects
from .background import BackgroundTask

#: the defaults, as on the command line
_INTERPOLATION, _GENERATION = InterpolationSettings(), GenerationSettings()

#: the job key of shape-space work (one at a time; the panel shows its progress)
JOB_KEY = "Shape Space"


class Outcome:
    """What a shape-space task returns: a summary line for the report and the values the
    finish step needs."""

    def __init__(self, summary: str, **values):
        self.text = summary
        self.values = values
        self.warnings: list[str] = []

    def summary(self) -> str:
        return self.text


def _mesh_arrays(obj) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices (float64) and triangles of ``obj``'s evaluated mesh (modifiers
    applied)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        verts = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
        mesh.vertices.foreach_get("co", verts)
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
    finally:
        evaluated.to_mesh_clear()
    m = np.array(obj.matrix_world, dtype=np.float64)
    verts = verts.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    return verts, tris.reshape(-1, 3)


def collection_from_objects(objs, out: str, test_fraction: float = 0.2,
                            seed: int = 0) -> BackgroundTask:
    """A shape collection in folder ``out`` from mesh objects (world space, modifiers applied):
    each normalised to the unit sphere and split, as ``collection import`` does."""
    from .. import core
    from ..core.data import collection

    meshes = []
    for obj in objs:
        if obj.type != "MESH":
            continue
        verts, tris = _mesh_arrays(obj)
        if not len(tris):
            raise SDFReconError(f"'{obj.name}' has no faces; a collection needs closed meshes "
                                "(point objects cannot be shapes).")
        meshes.append((obj.name, verts, tris))
    if len(meshes) < 2:
        raise SDFReconError("select at least two mesh objects to make a shape collection.")
    folder = Path(bpy.path.abspath(out))

    def work(progress):
        progress.set_phases({"exporting": 0.05, "importing": 0.95})
        with tempfile.TemporaryDirectory(prefix="sdf_recon_shapes_") as tmp:
            used: set[str] = set()
            for i, (name, verts, tris) in enumerate(meshes):
                progress.update("exporting", i / len(meshes))
                safe = base = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
                k = 1
                while safe.lower() in used:  # "Sofa A" and "Sofa_A"; case-blind file systems
                    k += 1
                    safe = f"{base}_{k}"
                used.add(safe.lower())
                core.write_mesh(Path(tmp) / f"{safe}.ply", core.Mesh(verts, tris))
            progress.update("importing", 0.0)
            coll = collection.import_folder(tmp, folder, test_fraction=test_fraction,
                                            seed=seed, progress=progress, overwrite=True)
        return Outcome(f"a collection of {len(coll)} shapes ({len(coll.train)} train, "
                       f"{len(coll.test)} test) in {folder}", folder=str(folder))

    def finish(outcome):
        bpy.context.scene.sdf_recon.space_collection = outcome.values["folder"]
        return None

    return BackgroundTask(JOB_KEY, "collection", work, finish)


def training(collection_dir: str, out: str, model_id: str = "deepsdf", preset: str = "fast",
             epochs: int = 0) -> BackgroundTask:
    """Train a shape space on a collection's training split; written to ``out``, which then
    becomes the panel's space (and the Prior method's)."""
    from ..core import spaces
    from ..core.data import collection

    model = spaces.get(model_id)
    missing = model.missing()
    if missing:
        raise SDFReconError(f"{model.label} needs {', '.join(missing)}, which is not installed "
                            "in Blender's Python.")
    settings = model.preset(preset, **({"epochs": epochs} if epochs else {}))
    coll = collection.load(bpy.path.abspath(collection_dir))
    path = Path(bpy.path.abspath(out))
    from ..core.io.pointio import check_output

    check_output(path, (".safetensors", ".pt"))

    def work(progress):
        space = model.train(coll, settings, progress=progress)
        space.save(path)
        return Outcome(f"a {model.label} space of {len(coll.train)} shapes saved to {path}",
                       path=str(path))

    def finish(outcome):
        st = bpy.context.scene.sdf_recon
        st.space_file = outcome.values["path"]
        st.prior.space = outcome.values["path"]
        return None

    return BackgroundTask(JOB_KEY, "training", work, finish)


def interpolation(space_file: str, source: str, target: str,
                  steps: int = _INTERPOLATION.steps, resolution: int = _INTERPOLATION.resolution,
                  frame_start: int | None = None) -> BackgroundTask:
    """Meshes along the line between two training shapes' codes, made at finish as one object
    per step in a new collection, each visible (viewport and render) on its own frame only, so
    the animation plays back step by step."""
    from ..core import spaces
    from ..core.spaces.deepsdf import model as autodecoder

    if steps < 2:
        raise SDFReconError("an interpolation needs at least 2 steps (the endpoints).")
    model, space = spaces.load(bpy.path.abspath(space_file))
    model.check_latent("interpolation")
    for name in (source, target):
        if name not in space.names:
            raise SDFReconError(f"'{name}' is not a training shape of this space; it has "
                                f"{', '.join(space.names[:6])}"
                                f"{'…' if len(space.names) > 6 else ''}.")
    codes = autodecoder.interpolate(space.code(source), space.code(target), steps)
    start = bpy.context.scene.frame_start if frame_start is None else frame_start

    def work(progress):
        progress.set_phases({"meshing": 1.0})
        meshes = []
        for i, code in enumerate(codes):
            progress.update("meshing", i / steps, detail=f"step {i + 1} of {steps}")
            meshes.append(spaces.mesh_of(model, space, code, resolution,
                                         progress=CheckOnly(progress)))
        pieces = [m.component_count() for m in meshes]
        return Outcome(f"{steps} steps from {source} to {target} (frames {start}-"
                       f"{start + steps - 1}); {sum(p == 1 for p in pieces)} of {steps} in one "
                       "piece", meshes=meshes)

    def finish(outcome):
        return _lay_out(outcome.values["meshes"], f"{source} to {target}", start)

    return BackgroundTask(JOB_KEY, "interpolation", work, finish)


def _lay_out(meshes, label: str, start: int):
    """One object per mesh in a new collection, keyed visible on its own frame only."""
    scene = bpy.context.scene
    with objects.all_or_nothing():
        coll = bpy.data.collections.new(f"Interpolation {label}")
        scene.collection.children.link(coll)
        made = []
        for i, mesh in enumerate(meshes):
            obj = objects.insert_mesh(f"{label} {i:03d}", mesh, collection=coll)
            obj["sdf_recon_interpolation"] = {"step": i, "t": i / max(1, len(meshes) - 1)}
            for frame, hidden in ((start + i - 1, True), (start + i, False),
                                  (start + i + 1, True)):
                if frame < start and i == 0:
                    continue
                if frame > start + len(meshes) - 1 and i == len(meshes) - 1:
                    continue
                obj.hide_viewport = obj.hide_render = hidden
                obj.keyframe_insert("hide_viewport", frame=frame)
                obj.keyframe_insert("hide_render", frame=frame)
            made.append(obj)
        scene.frame_start, scene.frame_end = start, start + len(meshes) - 1
        scene.frame_set(start)
    return made[0]


#: what is known of space files' generators: (absolute path, mtime_ns, size) -> whether the
#: file has one. Filled when a space is loaded for Generate, so the panel can say so without
#: reading model files while it draws
_GENERATOR_KNOWN: dict[tuple, bool] = {}


def _file_key(path: str) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (os.path.abspath(path), st.st_mtime_ns, st.st_size)


def known_generator(space_file: str) -> bool | None:
    """Whether the space file has a generator, as far as an earlier load found out; None when
    not known (never loaded, or changed since). Reads no file."""
    key = _file_key(bpy.path.abspath(space_file)) if space_file else None
    return _GENERATOR_KNOWN.get(key) if key is not None else None


#: cell spacing of a generated grid, in units of the largest extent of the shapes (a gap of a
#: quarter of a shape between neighbours)
GRID_GAP = 1.25


def grid_cells(count: int) -> tuple[int, int]:
    """(rows, columns) of a grid for ``count`` shapes, about square, columns >= rows."""
    cols = max(1, math.ceil(math.sqrt(count)))
    return math.ceil(count / cols), cols


def generation(space_file: str, count: int = _GENERATION.count, seed: int = _GENERATION.seed,
               resolution: int = _GENERATION.resolution, centre=None) -> BackgroundTask:
    """``count`` new shapes drawn (seeded) from the space's generator, meshed in the background
    and made at finish as one object each, laid out in a grid in a new collection centred at
    ``centre`` (default: the 3D cursor). A drawn feature with no surface is left out (and
    said); nothing is made when none has one, or the job fails or is cancelled."""
    from ..core import spaces

    path = bpy.path.abspath(space_file)
    count = int(count)
    if count < 1:
        raise SDFReconError("Generate needs at least 1 shape.")
    model, space = spaces.load(path)
    key = _file_key(path)
    can = bool(getattr(space, "can_generate", False))
    if key is not None:
        _GENERATOR_KNOWN[key] = can
    stem = Path(path).stem
    if not can:
        raise SDFReconError(f"{Path(path).name} ({model.label}) has no generator to draw new "
                            "shapes from; for an IM-NET space, train one with 'python -m "
                            "blender_sdf_recon space train-gan SPACE --out GAN' and choose "
                            "that file.")
    features = np.asarray(space.generate(count, seed))
    if centre is None:
        centre = bpy.context.scene.cursor.location
    centre = np.array(tuple(centre), dtype=np.float64)

    def work(progress):
        progress.set_phases({"meshing": 1.0})
        meshes, empty = [], []
        for i, code in enumerate(features):
            progress.update("meshing", i / count, detail=f"shape {i + 1} of {count}")
            try:
                meshes.append((i, spaces.mesh_of(model, space, code, resolution,
                                                 progress=CheckOnly(progress))))
            except NoSurfaceError:
                empty.append(i)
        if not meshes:
            raise NoSurfaceError(f"none of the {count} shapes drawn from {Path(path).name} "
                                 f"with seed {seed} has a surface; try another seed.")
        outcome = Outcome("", meshes=meshes)
        if empty:
            outcome.warnings.append(f"{len(empty)} of {count} drawn shapes had no surface and "
                                    "were left out")
        return outcome

    def finish(outcome):
        coll, made = _lay_out_grid(outcome.values["meshes"], f"Generated ({stem})", stem,
                                   centre, {"space": path, "seed": int(seed)})
        left_out = f"; {outcome.warnings[0]}" if outcome.warnings else ""
        outcome.text = (f"{len(made)} shapes drawn from {stem} (seed {seed}) in collection "
                        f"'{coll.name}'{left_out}")
        return made[0]

    return BackgroundTask(JOB_KEY, "generation", work, finish)


def _lay_out_grid(meshes, collection_name: str, label: str, centre, record: dict):
    """One object per ``(index, mesh)`` in a new collection, on a grid of rows x columns
    centred at ``centre``, cells far enough apart that no two shapes' boxes meet."""
    rows, cols = grid_cells(len(meshes))
    lo = np.min([m.vertices.min(axis=0) for _, m in meshes], axis=0)
    hi = np.max([m.vertices.max(axis=0) for _, m in meshes], axis=0)
    spacing = GRID_GAP * max(float((hi - lo).max()), 1e-6)
    scene = bpy.context.scene
    with objects.all_or_nothing():
        coll = bpy.data.collections.new(collection_name)
        scene.collection.children.link(coll)
        made = []
        for k, (i, mesh) in enumerate(meshes):
            row, col = divmod(k, cols)
            at = centre + spacing * np.array([col - (cols - 1) / 2, (rows - 1) / 2 - row, 0.0])
            matrix = np.eye(4)
            matrix[:3, 3] = at
            obj = objects.insert_mesh(f"{label} {i:03d}", mesh, matrix_world=matrix,
                                      collection=coll)
            obj["sdf_recon_generated"] = {**record, "index": i}
            made.append(obj)
    return coll, made
