"""Geometry-nodes based display of vertex-only meshes as point clouds.

Built from nodes and sockets that exist unchanged in every Blender from 4.2 to 5.3; the calls
that differ between them (modifier inputs, material node trees) go through :mod:`.compat`.

The node group built here turns a mesh that contains only vertices (plus a
``FLOAT_VECTOR`` point attribute named ``normal``) into:

* a point cloud (``Mesh to Points``), which is drawn in the viewport in object
  mode and renders as small spheres in Workbench and Cycles, and
* with ``Show Colours`` (switched on at import for a cloud with colours), drawn with a
  material whose Base Color is the points' ``Color`` attribute (``Mesh to Points`` carries
  the mesh's point attributes onto the cloud), which Cycles and EEVEE render and material
  preview shows. Workbench (solid mode) draws point clouds with their material's viewport
  colour only: its "Attribute" colouring works on meshes, not on point clouds.
* optionally (``Show Normals``) one short line segment per point along its
  ``normal`` attribute, built with ``Extrude Mesh`` in ``VERTICES`` mode.  The
  segments are mesh loose edges, so they are visible in the viewport.  Loose
  edges are not drawn by final renders; enable ``Render Normals`` to replace
  them with thin tubes (radius ``Normal Radius``) that Workbench and Cycles
  do render.

Public API: :func:`ensure_point_display_group`, :func:`add_point_display`.
"""

import bpy

from . import compat

GROUP_NAME = "SDF Recon Point Display"
MODIFIER_NAME = "SDF Recon Display"
MATERIAL_NAME = "SDF Recon Point Material"
NORMAL_ATTRIBUTE = "normal"
#: the FLOAT_COLOR point attribute holding a cloud's (linear) colours, as Blender names it
COLOR_ATTRIBUTE = "Color"
COLOR_MATERIAL_NAME = "SDF Recon Point Colour Material"

DEFAULT_RADIUS = 0.005
DEFAULT_NORMAL_LENGTH = 0.02
DEFAULT_NORMAL_RADIUS = 0.001
POINT_COLOR = (0.9, 0.45, 0.08, 1.0)
NORMAL_COLOR = (0.1, 0.35, 0.9, 1.0)
NORMAL_MATERIAL_NAME = "SDF Recon Normal Material"

# (name, socket type, default, min, subtype). Order defines the UI order.
_INPUTS = (
    ("Point Radius", "NodeSocketFloat", DEFAULT_RADIUS, 0.0, "DISTANCE"),
    ("Show Normals", "NodeSocketBool", False, None, None),
    ("Normal Length", "NodeSocketFloat", DEFAULT_NORMAL_LENGTH, None, "DISTANCE"),
    ("Render Normals", "NodeSocketBool", False, None, None),
    ("Normal Radius", "NodeSocketFloat", DEFAULT_NORMAL_RADIUS, 0.0, "DISTANCE"),
    ("Show Colours", "NodeSocketBool", False, None, None),
)
# Bumped whenever the layout of the generated tree changes, so stale groups in
# old .blend files are rebuilt instead of silently reused.
_GROUP_VERSION = 3
_VERSION_KEY = "sdf_recon_display_version"


# --------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------

def _ensure_material(name, color):
    """Material with the colour set for both Workbench and Cycles/EEVEE."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat  # the user may have changed it: keep their edits
    mat = bpy.data.materials.new(name)
    # Workbench (color type MATERIAL) and the solid viewport use diffuse_color.
    mat.diffuse_color = color
    mat.roughness = 0.6
    tree = compat.material_node_tree(mat)
    bsdf = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if bsdf is None:
        tree.nodes.clear()
        bsdf = tree.nodes.new("ShaderNodeBsdfPrincipled")
        out = tree.nodes.new("ShaderNodeOutputMaterial")
        out.location = (300, 0)
        tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    bsdf.inputs["Base Color"].default_value = color
    bsdf.inputs["Roughness"].default_value = 0.6
    return mat


def attribute_color_material(name, attribute=COLOR_ATTRIBUTE, fallback=POINT_COLOR):
    """A material whose Base Color is the geometry attribute ``attribute`` (meshes and point
    clouds alike: an Attribute node of type Geometry), with ``fallback`` as its viewport
    colour for Workbench's Material colouring."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = _ensure_material(name, fallback)
    tree = compat.material_node_tree(mat)
    bsdf = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    attr = tree.nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = attribute
    attr.location = (bsdf.location.x - 250, bsdf.location.y)
    tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


# --------------------------------------------------------------------------
# Node group
# --------------------------------------------------------------------------

def _input_items(tree):
    return {
        item.name: item
        for item in tree.interface.items_tree
        if item.item_type == "SOCKET" and item.in_out == "INPUT"
    }


def _group_is_current(tree):
    if tree.get(_VERSION_KEY) != _GROUP_VERSION:
        return False
    names = set(_input_items(tree))
    return {"Geometry"} | {spec[0] for spec in _INPUTS} <= names


def _build_interface(tree):
    tree.interface.clear()
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    for name, socket_type, default, min_value, subtype in _INPUTS:
        item = tree.interface.new_socket(name, in_out="INPUT", socket_type=socket_type)
        if subtype is not None:
            item.subtype = subtype
        item.default_value = default
        if min_value is not None:
            item.min_value = min_value
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")


def _build_nodes(tree):
    nodes, links = tree.nodes, tree.links
    nodes.clear()

    def node(idname, x, y, **props):
        n = nodes.new(idname)
        n.location = (x, y)
        for key, value in props.items():
            setattr(n, key, value)
        return n

    group_in = node("NodeGroupInput", -900, 0)
    group_out = node("NodeGroupOutput", 900, 0)
    gin = group_in.outputs  # socket names follow the interface item names

    # --- points -----------------------------------------------------------
    to_points = node("GeometryNodeMeshToPoints", -300, 250, mode="VERTICES")
    links.new(gin["Geometry"], to_points.inputs["Mesh"])
    links.new(gin["Point Radius"], to_points.inputs["Radius"])

    # a point cloud has one material (Set Material's selection cannot pick some points), so
    # the choice is the modifier's Show Colours input, not a field
    pick_mat = node("GeometryNodeSwitch", -150, 400, input_type="MATERIAL")
    pick_mat.inputs["False"].default_value = _ensure_material(MATERIAL_NAME, POINT_COLOR)
    pick_mat.inputs["True"].default_value = attribute_color_material(COLOR_MATERIAL_NAME)
    links.new(gin["Show Colours"], pick_mat.inputs["Switch"])
    point_mat = node("GeometryNodeSetMaterial", 0, 250)
    links.new(pick_mat.outputs["Output"], point_mat.inputs["Material"])
    links.new(to_points.outputs["Points"], point_mat.inputs["Geometry"])

    # --- normals ----------------------------------------------------------
    # Drop any edges/faces so the extrusion only yields the normal segments.
    verts_only = node("GeometryNodeDeleteGeometry", -600, -150, domain="EDGE", mode="EDGE_FACE")
    verts_only.inputs["Selection"].default_value = True
    links.new(gin["Geometry"], verts_only.inputs["Geometry"])

    normal_attr = node("GeometryNodeInputNamedAttribute", -900, -350, data_type="FLOAT_VECTOR")
    normal_attr.inputs["Name"].default_value = NORMAL_ATTRIBUTE

    # The normal is normalized so "Normal Length" is the segment length even
    # if the stored normals are not unit length.
    normalize = node("ShaderNodeVectorMath", -600, -350, operation="NORMALIZE")
    links.new(normal_attr.outputs["Attribute"], normalize.inputs[0])

    scale = node("ShaderNodeVectorMath", -400, -350, operation="SCALE")
    links.new(normalize.outputs["Vector"], scale.inputs[0])
    links.new(gin["Normal Length"], scale.inputs["Scale"])

    extrude = node("GeometryNodeExtrudeMesh", -150, -150, mode="VERTICES")
    extrude.inputs["Offset Scale"].default_value = 1.0
    links.new(verts_only.outputs["Geometry"], extrude.inputs["Mesh"])
    links.new(scale.outputs["Vector"], extrude.inputs["Offset"])

    # Optional renderable version.  Loose edges are never drawn by final
    # renders, and curves coming out of a *mesh* object's modifier are treated
    # like legacy curves (no bevel -> nothing rendered), so sweep a small
    # circle along each segment to get real tube geometry.
    to_curve = node("GeometryNodeMeshToCurve", 100, -350)
    links.new(extrude.outputs["Mesh"], to_curve.inputs["Mesh"])
    profile = node("GeometryNodeCurvePrimitiveCircle", 100, -550, mode="RADIUS")
    profile.inputs["Resolution"].default_value = 6
    links.new(gin["Normal Radius"], profile.inputs["Radius"])
    to_tube = node("GeometryNodeCurveToMesh", 300, -350)
    links.new(to_curve.outputs["Curve"], to_tube.inputs["Curve"])
    links.new(profile.outputs["Curve"], to_tube.inputs["Profile Curve"])
    tube_mat = node("GeometryNodeSetMaterial", 500, -350)
    tube_mat.inputs["Material"].default_value = _ensure_material(NORMAL_MATERIAL_NAME, NORMAL_COLOR)
    links.new(to_tube.outputs["Mesh"], tube_mat.inputs["Geometry"])

    render_switch = node("GeometryNodeSwitch", 650, -150, input_type="GEOMETRY")
    links.new(gin["Render Normals"], render_switch.inputs["Switch"])
    links.new(extrude.outputs["Mesh"], render_switch.inputs["False"])
    links.new(tube_mat.outputs["Geometry"], render_switch.inputs["True"])

    # Show Normals: the "False" input is left empty -> no geometry.  The
    # Switch is lazy, so the extrusion is not computed when it is off.
    show_switch = node("GeometryNodeSwitch", 650, 50, input_type="GEOMETRY")
    links.new(gin["Show Normals"], show_switch.inputs["Switch"])
    links.new(render_switch.outputs["Output"], show_switch.inputs["True"])

    join = node("GeometryNodeJoinGeometry", 750, 200)
    # Join Geometry has a single multi-input socket; link both into it.
    links.new(show_switch.outputs["Output"], join.inputs["Geometry"])
    links.new(point_mat.outputs["Geometry"], join.inputs["Geometry"])
    links.new(join.outputs["Geometry"], group_out.inputs["Geometry"])


def ensure_point_display_group():
    """Return the "SDF Recon Point Display" geometry node group, creating it (or replacing an
    outdated one) if necessary.

    A new group is built completely before anything uses it: if building fails, it is removed
    again and an existing group (and the objects using it) is left as it was."""
    old = bpy.data.node_groups.get(GROUP_NAME)
    if old is None or old.bl_idname != "GeometryNodeTree":
        # All node tree types share one name space; if a non-geometry tree
        # holds the name, ours got a ".001" suffix, so find it by its marker.
        old = next((t for t in bpy.data.node_groups
                    if t.bl_idname == "GeometryNodeTree" and _VERSION_KEY in t
                    and t.name.startswith(GROUP_NAME)), None)
    if old is not None and _group_is_current(old):
        return old
    tree = bpy.data.node_groups.new(GROUP_NAME, "GeometryNodeTree")
    try:
        # Groups created from Python are not flagged as modifiers; the flag only
        # controls whether the group is listed in the modifier's group selector.
        tree.is_modifier = True
        tree.description = "Display SDF reconstruction input points (and normals)"
        _build_interface(tree)
        _build_nodes(tree)
        tree[_VERSION_KEY] = _GROUP_VERSION
    except BaseException:
        bpy.data.node_groups.remove(tree)
        raise
    if old is not None:  # an outdated group from an older version: its users get the new one
        old.user_remap(tree)
        bpy.data.node_groups.remove(old)
        tree.name = GROUP_NAME
    return tree


# --------------------------------------------------------------------------
# Modifier
# --------------------------------------------------------------------------

def _set_modifier_input(mod, tree, name, value):
    compat.set_modifier_input(mod, _input_items(tree)[name].identifier, value)


def add_point_display(obj, radius=None, show_normals=False, normal_length=None,
                      render_normals=None, normal_radius=None, show_colours=None):
    """Add (or reuse) the "SDF Recon Display" Nodes modifier on ``obj``.

    ``None`` keeps the group's default for that input (or the value already
    set on a reused modifier); ``show_colours=None`` switches colours on exactly when the
    mesh has a :data:`COLOR_ATTRIBUTE`.  Returns the modifier.
    """
    if obj is None or obj.type != "MESH":
        raise TypeError("add_point_display expects a mesh object")
    tree = ensure_point_display_group()
    mod = obj.modifiers.get(MODIFIER_NAME)
    if mod is not None and mod.type != "NODES":
        obj.modifiers.remove(mod)
        mod = None
    if mod is None:
        mod = obj.modifiers.new(MODIFIER_NAME, "NODES")
    if mod.node_group != tree:
        mod.node_group = tree

    if radius is not None:
        _set_modifier_input(mod, tree, "Point Radius", max(0.0, float(radius)))
    _set_modifier_input(mod, tree, "Show Normals", bool(show_normals))
    if normal_length is not None:
        _set_modifier_input(mod, tree, "Normal Length", float(normal_length))
    if render_normals is not None:
        _set_modifier_input(mod, tree, "Render Normals", bool(render_normals))
    if normal_radius is not None:
        _set_modifier_input(mod, tree, "Normal Radius", max(0.0, float(normal_radius)))
    if show_colours is None:
        show_colours = COLOR_ATTRIBUTE in obj.data.attributes
    _set_modifier_input(mod, tree, "Show Colours", bool(show_colours))

    # ID-property writes do not tag the depsgraph by themselves.
    obj.update_tag()
    return mod
