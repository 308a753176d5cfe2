"""Arrays <-> Blender objects: point objects with normals, and result meshes. No UI.

Everything here runs on the main thread; bulk data goes through ``foreach_get``/``foreach_set``
on attributes (no Python loop over vertices or faces).

Per-point attributes (``core.cloud.attributes``: ``"color"`` linear RGB, ``"intensity"``) live
on meshes as POINT attributes :data:`COLOR_ATTRIBUTE` (FLOAT_COLOR, the active and render
colour, which Blender treats as linear, so the values go in unchanged) and
:data:`INTENSITY_ATTRIBUTE` (FLOAT): :func:`write_attributes`, :func:`read_attributes`.
"""

from __future__ import annotations

import contextlib
import json

import bpy
import numpy as np

from ..core.meshing.mesh import Mesh
from . import display

NORMAL_ATTRIBUTE = "normal"
COLOR_ATTRIBUTE = display.COLOR_ATTRIBUTE
INTENSITY_ATTRIBUTE = "intensity"
#: custom property marking an object made by the importer (value: source file)
SOURCE_KEY = "sdf_recon_source"
#: georeferenced clouds: the exact (float64) world position of the object's origin, and the
#: location Blender stored for it (float32, which cannot hold x = 5e5 + 0.123456 exactly)
ORIGIN_KEY = "sdf_recon_origin"
ORIGIN_AT_KEY = "sdf_recon_origin_at"
#: a cloud this many times its own size away from the world origin is imported around a local
#: origin (float32 vertices would lose more than a millionth of its size)
FAR_FROM_ORIGIN = 16.0


def _matrix_to_numpy(matrix) -> np.ndarray:
    return np.array([list(row) for row in matrix], dtype=np.float64)


def world_matrix(obj) -> np.ndarray:
    """``obj.matrix_world`` as float64, its translation made exact for a georeferenced object
    (see :func:`exact_translation`)."""
    m = _matrix_to_numpy(obj.matrix_world)
    m[:3, 3] = exact_translation(obj, m[:3, 3])
    return m


def exact_translation(obj, stored=None) -> np.ndarray:
    """Where ``obj``'s origin is in the world, in float64: for an object imported around a
    local origin, that origin exactly, plus however far the object was moved since."""
    stored = _matrix_to_numpy(obj.matrix_world)[:3, 3] if stored is None else stored
    origin, at = obj.get(ORIGIN_KEY), obj.get(ORIGIN_AT_KEY)
    if origin is None or at is None or obj.parent is not None:
        return stored
    return stored + (np.asarray(origin, dtype=np.float64) - np.asarray(at, dtype=np.float64))


def local_origin(points: np.ndarray) -> np.ndarray | None:
    """The local origin a cloud needs in Blender (the centre of its bounding box), or None when
    float32 vertices hold it as it is."""
    points = np.asarray(points, dtype=np.float64)
    if not len(points):
        return None
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    if float(np.abs(points).max()) > FAR_FROM_ORIGIN * max(size, 1e-30):
        return 0.5 * (lo + hi)
    return None


def place_at(obj, origin: np.ndarray | None) -> None:
    """Put ``obj`` at the exact float64 ``origin`` (location as near as float32 gets, the rest
    in custom properties read by :func:`world_matrix`)."""
    if origin is None:
        return
    obj.location = tuple(float(v) for v in origin)
    obj[ORIGIN_KEY] = [float(v) for v in origin]
    obj[ORIGIN_AT_KEY] = [float(v) for v in obj.location]


def placement(obj) -> dict:
    """The custom properties that hold ``obj``'s exact origin (empty for most objects), to give
    a result made from it: ``target[key] = value`` for each."""
    return {k: list(obj[k]) for k in (ORIGIN_KEY, ORIGIN_AT_KEY) if obj.get(k) is not None}


#: the datablock kinds an import or a reconstruction may create, in the order they are removed
#: again when it fails (users before what they use)
_MADE_KINDS = ("objects", "meshes", "node_groups", "materials", "collections", "actions")


@contextlib.contextmanager
def all_or_nothing():
    """Undo what the block created if it raises: every object, mesh, node group and material
    made inside is removed again, so a failed import leaves the file as it was. (Changes to
    datablocks that existed before are the block's own business: build new ones instead.)"""
    before = {kind: {idb.session_uid for idb in getattr(bpy.data, kind)} for kind in _MADE_KINDS}
    try:
        yield
    except BaseException:
        for kind in _MADE_KINDS:
            datablocks = getattr(bpy.data, kind)
            for idb in [d for d in datablocks if d.session_uid not in before[kind]]:
                datablocks.remove(idb)
        raise


def write_attributes(mesh, attributes: dict | None) -> list[str]:
    """Store core per-point ``attributes`` on ``mesh`` (one value per vertex): colour as the
    FLOAT_COLOR point attribute :data:`COLOR_ATTRIBUTE` (alpha 1), made the active and the
    render colour, intensity as the FLOAT point attribute :data:`INTENSITY_ATTRIBUTE`.
    Existing ones are replaced. Returns the names written."""
    written = []
    n = len(mesh.vertices)
    color = (attributes or {}).get("color")
    if color is not None:
        rgb = np.asarray(color, dtype=np.float32).reshape(n, 3)
        rgba = np.ones((n, 4), dtype=np.float32)
        rgba[:, :3] = rgb
        _remove_attribute(mesh, COLOR_ATTRIBUTE)
        attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
        attr.data.foreach_set("color", rgba.ravel())
        mesh.color_attributes.active_color = attr
        names = [a.name for a in mesh.color_attributes]
        mesh.color_attributes.render_color_index = names.index(COLOR_ATTRIBUTE)
        written.append(COLOR_ATTRIBUTE)
    intensity = (attributes or {}).get("intensity")
    if intensity is not None:
        _remove_attribute(mesh, INTENSITY_ATTRIBUTE)
        attr = mesh.attributes.new(INTENSITY_ATTRIBUTE, "FLOAT", "POINT")
        attr.data.foreach_set("value", np.asarray(intensity, dtype=np.float32).reshape(n))
        written.append(INTENSITY_ATTRIBUTE)
    return written


def _remove_attribute(mesh, name: str) -> None:
    attr = mesh.attributes.get(name)
    if attr is not None:
        mesh.attributes.remove(attr)


def read_attributes(obj) -> dict:
    """The core per-point attributes of a mesh object: ``"color"`` (N, 3) linear float32 from
    its :data:`COLOR_ATTRIBUTE` and ``"intensity"`` (N,) float32 from
    :data:`INTENSITY_ATTRIBUTE`, each only when it is there on the point domain (a colour
    attribute on face corners, as a paint tool may make, is not a per-point colour)."""
    mesh = obj.data
    n = len(mesh.vertices)
    out = {}
    color = mesh.color_attributes.get(COLOR_ATTRIBUTE)
    if color is not None and color.domain == "POINT":
        buf = np.empty(n * 4, dtype=np.float32)
        color.data.foreach_get("color", buf)  # BYTE_COLOR reads back as linear floats too
        out["color"] = np.clip(buf.reshape(n, 4)[:, :3], 0.0, 1.0)
    intensity = mesh.attributes.get(INTENSITY_ATTRIBUTE)
    if intensity is not None and intensity.domain == "POINT" and intensity.data_type == "FLOAT":
        buf = np.empty(n, dtype=np.float32)
        intensity.data.foreach_get("value", buf)
        out["intensity"] = buf
    return out


def create_points_object(name: str, points: np.ndarray, normals: np.ndarray | None,
                         collection=None, source: str | None = None,
                         point_radius: float | None = None, attributes: dict | None = None):
    """A mesh object with vertices only, normals in the FLOAT_VECTOR point attribute ``normal``,
    colour and intensity from ``attributes`` (:func:`write_attributes`), and a geometry-nodes
    display so the points are visible (and render, in their colours) in object mode.

    A cloud far from the world origin (georeferenced: x ~ 5e5, y ~ 4e6) is placed at the
    centre of its bounding box with local vertex coordinates, since Blender stores vertices in
    float32; the exact float64 origin is kept on the object (:func:`place_at`).

    All or nothing: the object is linked into the scene only once it is complete, and if any
    step fails nothing it made is left behind."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    origin = local_origin(points)
    local = points if origin is None else points - origin
    points = np.ascontiguousarray(local, dtype=np.float32)
    with all_or_nothing():
        mesh = bpy.data.meshes.new(name)
        mesh.vertices.add(len(points))
        mesh.attributes["position"].data.foreach_set("vector", points.ravel())
        if normals is not None:
            attr = mesh.attributes.new(NORMAL_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
            attr.data.foreach_set("vector",
                                  np.ascontiguousarray(normals, dtype=np.float32).ravel())
        write_attributes(mesh, attributes)
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        place_at(obj, origin)
        if source:
            obj[SOURCE_KEY] = source
        if point_radius is None:
            point_radius = default_point_radius(points)
        display.add_point_display(obj, radius=point_radius,
                                  normal_length=max(4.0 * point_radius, 1e-6))
        (collection or bpy.context.collection).objects.link(obj)
    return obj


def default_point_radius(points: np.ndarray) -> float:
    """A radius that makes points visible but not blobby: a fraction of the typical spacing."""
    points = np.asarray(points, dtype=np.float64)
    diag = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 1.0
    # spacing of N points spread over a surface of size ~diag^2
    spacing = diag / max(np.sqrt(len(points)), 1.0)
    return max(0.25 * spacing, 1e-5 * max(diag, 1e-9))


def set_normals(obj, normals: np.ndarray) -> None:
    """Write (N, 3) normals into the object's ``normal`` point attribute (created if needed)."""
    mesh = obj.data
    attr = mesh.attributes.get(NORMAL_ATTRIBUTE)
    if attr is not None and (attr.data_type != "FLOAT_VECTOR" or attr.domain != "POINT"):
        mesh.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.attributes.new(NORMAL_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", np.ascontiguousarray(normals, dtype=np.float32).ravel())
    mesh.update()
    obj.update_tag()


def read_points(obj, world: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals) of a mesh object, in local (default) or world coordinates.

    Normals come from the ``normal`` point attribute when there is one; otherwise from the mesh's
    vertex normals if it has faces; otherwise None.
    """
    if obj is None or obj.type != "MESH":
        raise TypeError("expected a mesh object")
    mesh = obj.data
    n = len(mesh.vertices)
    pts = np.empty(n * 3, dtype=np.float32)
    mesh.attributes["position"].data.foreach_get("vector", pts)
    pts = pts.reshape(n, 3).astype(np.float64)
    normals = None
    attr = mesh.attributes.get(NORMAL_ATTRIBUTE)
    if attr is not None and attr.domain == "POINT" and attr.data_type == "FLOAT_VECTOR":
        buf = np.empty(n * 3, dtype=np.float32)
        attr.data.foreach_get("vector", buf)
        normals = buf.reshape(n, 3).astype(np.float64)
    elif len(mesh.polygons):
        buf = np.empty(n * 3, dtype=np.float32)
        mesh.vertex_normals.foreach_get("vector", buf)
        normals = buf.reshape(n, 3).astype(np.float64)
    if world:
        m = world_matrix(obj)
        pts = pts @ m[:3, :3].T + m[:3, 3]
        if normals is not None:
            normals = normals @ np.linalg.inv(m[:3, :3])  # inverse transpose, row vectors
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = normals / np.maximum(length, 1e-300)
    return pts, normals


def read_mesh(obj, world: bool = True) -> Mesh:
    """The object's evaluated mesh (modifiers applied), triangulated, as a core Mesh."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    eval_obj = obj.evaluated_get(depsgraph)
    mesh = eval_obj.to_mesh()
    try:
        mesh.calc_loop_triangles()
        nv, nt = len(mesh.vertices), len(mesh.loop_triangles)
        verts = np.empty(nv * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", verts)
        tris = np.empty(nt * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
    finally:
        eval_obj.to_mesh_clear()
    result = Mesh(verts.reshape(-1, 3), tris.reshape(-1, 3))
    return result.transformed(world_matrix(obj)) if world else result


def insert_mesh(name: str, mesh: Mesh, matrix_world=None, collection=None, smooth: bool = True,
                validate: bool = True, link: bool = True):
    """Create an object holding ``mesh`` (bulk attribute writes, then ``validate``), with its
    per-vertex ``mesh.attributes`` (:func:`write_attributes`); linked to ``collection``
    (default: the active one) unless ``link`` is False."""
    verts = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(verts))
    me.attributes["position"].data.foreach_set("vector", verts.ravel())
    me.loops.add(faces.size)
    me.attributes[".corner_vert"].data.foreach_set("value", faces.ravel())
    me.polygons.add(len(faces))
    me.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    me.update(calc_edges=True)
    if validate:
        # validate() may merge or drop vertices only in a broken mesh; attributes are
        # written after it, and only while they still have one value per vertex
        me.validate(verbose=False)
    if getattr(mesh, "attributes", None) and len(me.vertices) == len(verts):
        write_attributes(me, mesh.attributes)
    if smooth:
        me.shade_smooth()
    obj = bpy.data.objects.new(name, me)
    if matrix_world is not None:
        obj.matrix_world = _to_blender_matrix(matrix_world)
    if link:
        (collection or bpy.context.collection).objects.link(obj)
    return obj


def _to_blender_matrix(m):
    from mathutils import Matrix

    if isinstance(m, Matrix):
        return m.copy()
    return Matrix([list(map(float, row)) for row in np.asarray(m, dtype=np.float64)])


def unique_name(base: str) -> str:
    """``base`` if no object has it, else ``base.001`` style like Blender, decided up front so
    reports can name the result."""
    if base not in bpy.data.objects:
        return base
    i = 1
    while f"{base}.{i:03d}" in bpy.data.objects:
        i += 1
    return f"{base}.{i:03d}"


def store_json(idblock, key: str, data: dict) -> None:
    """Store a JSON-serialisable dict as a string custom property (readable in the UI)."""
    idblock[key] = json.dumps(data, sort_keys=True, default=float)


def load_json(idblock, key: str) -> dict | None:
    text = idblock.get(key)
    if not text:
        return None
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return None
