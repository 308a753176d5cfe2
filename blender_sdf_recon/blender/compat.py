"""The calls whose Blender API differs between the versions we support (4.2 LTS to 5.3).

Everything else in the add-on calls these and never looks at ``bpy.app.version``: each function
asks the running Blender for the feature it needs (an attribute, a socket) rather than deciding
from a version number, so a Blender that backports or renames something keeps working.

What differs, and where it was measured (bpy modules from PyPI, Debian's Blender 4.3):

* Geometry-nodes modifier inputs: 4.2 to 5.0 store them as ID properties on the modifier
  (``mod["Socket_1"] = 0.5``); 5.3 refuses that ("id properties not supported for this type")
  and exposes ``mod.properties.inputs.Socket_1.value`` instead.
* View layers: from 5.3 a new scene's view layer builds its layer collections lazily
  (``layer_collection`` is None until the layer is synced); before, they exist at once.
* Materials: 4.2 to 4.5 create new materials without a node tree (``use_nodes`` must be switched
  on); 5.0+ always have one and deprecate ``use_nodes`` (to be removed in 6.0).
"""

from __future__ import annotations


def _rna_input(mod, identifier: str):
    """The RNA struct holding one modifier input's value (5.3+), or None where inputs are ID
    properties of the modifier (4.2 to 5.0)."""
    props = getattr(mod, "properties", None)
    inputs = getattr(props, "inputs", None) if props is not None else None
    if inputs is None:
        return None
    return getattr(inputs, identifier, None)


def set_modifier_input(mod, identifier: str, value) -> None:
    """Set the geometry-nodes modifier input ``identifier`` (a socket identifier such as
    ``Socket_1``, not its display name) to ``value``."""
    rna = _rna_input(mod, identifier)
    if rna is not None:
        rna.value = value
    else:
        mod[identifier] = value


def get_modifier_input(mod, identifier: str):
    """The value of the geometry-nodes modifier input ``identifier``."""
    rna = _rna_input(mod, identifier)
    return rna.value if rna is not None else mod[identifier]


def material_node_tree(mat):
    """``mat``'s shader node tree, switching nodes on where a new material has none."""
    if mat.node_tree is None:
        mat.use_nodes = True
    return mat.node_tree


def layer_collection(view_layer):
    """``view_layer``'s root layer collection, synced with the scene's collections first (a
    new scene's view layer has none yet in 5.3)."""
    if view_layer.layer_collection is None or len(view_layer.layer_collection.children) != \
            len(view_layer.id_data.collection.children):
        view_layer.update()
    return view_layer.layer_collection
