"""Every difference between the Blender series we support, in one place.

Supported: Blender 4.2 LTS .. 4.5 LTS (Python 3.11) and 5.x (Python 3.13); tested on bpy 4.5.15 and
5.3.0 (tests/blender/test_foundation_compat.py runs each function on both). Callers never test
`bpy.app.version` themselves: they call a function here. Each function is small, documented with
what differs, and touches deprecated properties only on the series where they are not deprecated
(5.x emits DeprecationWarning for `Material.use_nodes`, `World.use_nodes`, `Scene.use_nodes`,
`Scene.compositing_node_group`).

Differences handled (measured with the pip bpy 4.5.15 and 5.3.0):
- `Material.use_nodes` / `World.use_nodes`: needed in 4.x (a new material has no node tree);
  deprecated in 5.x (always node-based).                       -> `set_material_use_nodes`
- Node-group interface: `tree.interface.new_socket(...)` in both (4.0+); one call site keeps the
  argument conventions (socket-type short names, default/min/max).  -> `new_group_socket`
- `oslquery` (Cycles' OSL compile helper imports it) is not on `sys.path` in the pip bpy.
                                                                 -> `ensure_oslquery_importable`
- EEVEE's engine id: `BLENDER_EEVEE_NEXT` (4.2-4.5), `BLENDER_EEVEE` (5.x).  -> `eevee_engine_id`
- Compositor: 4.x `scene.use_nodes` + embedded `scene.node_tree` with a Composite node;
  5.0-5.2 `scene.compositing_node_group` (a CompositorNodeTree data-block, Group Output instead of
  Composite); 5.3 `scene.compositor_effects[...].node_group`.    -> `ensure_compositor_tree`
- File Output node: 4.x `base_path` + `file_slots`/`layer_slots`; 5.x `directory` + `file_name` +
  `file_output_items`.                        -> `file_output_set_path`, `file_output_add_input`,
  `file_output_clear_inputs`
- Multilayer EXR: 4.x `file_format = 'OPEN_EXR_MULTILAYER'`; 5.x `media_type = 'MULTI_LAYER_IMAGE'`
  (the file_format enum no longer accepts OPEN_EXR_MULTILAYER directly). -> `set_format_multilayer_exr`

Other engineers may add a small, clearly named function here; leave a comment naming yourself and
add a test for it on both series to tests/blender/test_foundation_compat.py (foundation owns this).
"""
from __future__ import annotations

import os
import sys

import bpy

#: (major, minor, patch) of the running Blender / bpy.
BLENDER_VERSION: tuple[int, int, int] = tuple(bpy.app.version)  # type: ignore[assignment]

#: True on Blender 5.x and later (node-based materials always on, new compositor API).
IS_5X: bool = BLENDER_VERSION >= (5, 0, 0)


def version_at_least(major: int, minor: int = 0, patch: int = 0) -> bool:
    """True when the running Blender is at least `major.minor.patch`."""
    return BLENDER_VERSION >= (major, minor, patch)


# --- node-based materials and worlds -------------------------------------------------------------

def set_material_use_nodes(idblock):
    """Make a Material (or World) node-based and return its node tree (never None).

    4.x: a new material has `use_nodes = False` and `node_tree = None`, so set it. 5.x: always
    node-based, `use_nodes` is deprecated (touching it warns), so leave it alone.
    """
    if not IS_5X and not idblock.use_nodes:
        idblock.use_nodes = True
    tree = idblock.node_tree
    if tree is None:  # 5.x material created without a tree (not observed, but fail clearly)
        raise RuntimeError(f"{type(idblock).__name__} '{idblock.name}' has no node tree")
    return tree


# --- node-group interface ------------------------------------------------------------------------

_SOCKET_SHORT = {
    "FLOAT": "NodeSocketFloat", "INT": "NodeSocketInt", "BOOLEAN": "NodeSocketBool",
    "BOOL": "NodeSocketBool", "VECTOR": "NodeSocketVector", "COLOR": "NodeSocketColor",
    "RGBA": "NodeSocketColor", "SHADER": "NodeSocketShader", "STRING": "NodeSocketString",
}


def socket_idname(socket_type: str) -> str:
    """'FLOAT' / 'VECTOR' / ... or a full bl_idname ('NodeSocketFloat') -> the bl_idname."""
    if socket_type.startswith("NodeSocket"):
        return socket_type
    try:
        return _SOCKET_SHORT[socket_type.upper()]
    except KeyError:
        raise ValueError(f"unknown socket type {socket_type!r}; expected one of "
                         f"{sorted(_SOCKET_SHORT)} or a NodeSocket* bl_idname") from None


def new_group_socket(tree, name: str, in_out: str, socket_type: str, *, description: str = "",
                     default=None, min_value=None, max_value=None):
    """Add an input or output socket to a node group's interface and return the interface item.

    `in_out` is 'INPUT' or 'OUTPUT'; `socket_type` a short name ('FLOAT', 'VECTOR', 'COLOR',
    'SHADER', ...) or a bl_idname. `default`, `min_value`, `max_value` are set when given (inputs
    with a value). Same `tree.interface.new_socket` call on 4.2+ and 5.x, kept here so a future
    change is one edit.
    """
    if in_out not in ("INPUT", "OUTPUT"):
        raise ValueError(f"in_out must be 'INPUT' or 'OUTPUT', not {in_out!r}")
    item = tree.interface.new_socket(name=name, in_out=in_out, socket_type=socket_idname(socket_type),
                                     description=description)
    if min_value is not None:
        item.min_value = min_value
    if max_value is not None:
        item.max_value = max_value
    if default is not None:
        item.default_value = default
    return item


#: The name docs/architecture.md uses for `new_group_socket`.
interface_new_socket = new_group_socket


def group_sockets(tree, in_out: str) -> list:
    """The interface sockets of a node group with the given direction ('INPUT' / 'OUTPUT'), in order."""
    return [it for it in tree.interface.items_tree
            if it.item_type == "SOCKET" and it.in_out == in_out]


def clear_group_interface(tree) -> None:
    """Remove every socket and panel from a node group's interface (for an idempotent rebuild)."""
    tree.interface.clear()


# --- OSL -----------------------------------------------------------------------------------------

# Added first by the shaders engineer's brief; kept here as the one implementation.
def ensure_oslquery_importable() -> str | None:
    """Make `import oslquery` work (Cycles' OSL script compile helper needs it); return the directory
    added to `sys.path`, or None when it was importable already.

    Inside Blender's binary it already is. In the pip bpy it sits under
    `bpy.utils.resource_path('LOCAL')/python/lib/pythonX.Y/site-packages` (notes §1, Cycles facts),
    which is not on `sys.path`: append (never prepend) that directory. Raises RuntimeError if it
    cannot be found, naming where it looked.
    """
    try:
        import oslquery  # noqa: F401
        return None
    except ImportError:
        pass
    pyver = f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib", pyver, "site-packages")
    if not os.path.isdir(os.path.join(site, "oslquery")):
        raise RuntimeError(f"OSL scripts cannot compile: module 'oslquery' not found in {site}")
    if site not in sys.path:
        sys.path.append(site)
    import oslquery  # noqa: F401,F811
    return site


# --- render engines ------------------------------------------------------------------------------

def eevee_engine_id() -> str:
    """`scene.render.engine` value for EEVEE: 'BLENDER_EEVEE_NEXT' on 4.2-4.5, 'BLENDER_EEVEE' on 5.x."""
    return "BLENDER_EEVEE" if IS_5X else "BLENDER_EEVEE_NEXT"


# --- compositor ----------------------------------------------------------------------------------

def ensure_compositor_tree(scene, name: str = "SSMC Compositor"):
    """Return the compositor node tree that renders of `scene` run through, creating it if needed.

    4.x: switches `scene.use_nodes` on and returns the embedded `scene.node_tree` (it starts with
    Render Layers + Composite nodes; `name` is unused). 5.x: a CompositorNodeTree data-block named
    `name` is reused or created (no `.001` copies) and attached through `scene.compositor_effects`
    (5.3+) or `scene.compositing_node_group` (5.0-5.2); its final image goes to a Group Output node
    with a 'Image' colour output, created here when new.
    """
    if not IS_5X:
        if not scene.use_nodes:
            scene.use_nodes = True
        return scene.node_tree
    tree = bpy.data.node_groups.get(name)
    if tree is None or tree.bl_idname != "CompositorNodeTree":
        tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
        new_group_socket(tree, "Image", "OUTPUT", "COLOR")
        rl = tree.nodes.new("CompositorNodeRLayers")
        out = tree.nodes.new("NodeGroupOutput")
        out.location = (400, 0)
        tree.links.new(rl.outputs["Image"], out.inputs["Image"])
    effects = getattr(scene, "compositor_effects", None)
    if effects is not None:  # 5.3+
        for eff in effects:
            if eff.node_group == tree:
                return tree
        eff = effects.new(name)
        eff.node_group = tree
    else:  # 5.0 - 5.2
        scene.compositing_node_group = tree
    return tree


def file_output_set_path(node, directory: str, file_name: str = "") -> None:
    """Set where a Compositor File Output node writes: 4.x one `base_path` (directory + prefix),
    5.x separate `directory` and `file_name`."""
    if hasattr(node, "file_output_items"):
        node.directory = directory
        node.file_name = file_name
    else:
        node.base_path = os.path.join(directory, file_name) if file_name else directory.rstrip("/\\") + os.sep


def file_output_clear_inputs(node) -> None:
    """Remove all inputs (slots / layers / items) of a File Output node."""
    if hasattr(node, "file_output_items"):
        node.file_output_items.clear()
    else:
        node.file_slots.clear()  # layer_slots views the same inputs in multilayer mode


def file_output_add_input(node, name: str, socket_type: str = "FLOAT"):
    """Add an input to a File Output node and return the node's new input socket.

    `name` becomes the file-slot path (single-layer formats) or the EXR layer name (multilayer).
    `socket_type` is 'FLOAT', 'VECTOR' or 'RGBA' on 5.x (4.x slots accept any colour/float link).
    """
    if hasattr(node, "file_output_items"):
        node.file_output_items.new(socket_type.upper().replace("COLOR", "RGBA"), name)
    elif node.format.file_format == "OPEN_EXR_MULTILAYER":
        node.layer_slots.new(name)
    else:
        node.file_slots.new(name)
    sockets = [s for s in node.inputs if s.name == name]
    if not sockets:
        raise RuntimeError(f"File Output node '{node.name}': input '{name}' was not created")
    return sockets[-1]


def set_format_multilayer_exr(image_format, *, color_depth: str = "32", codec: str = "ZIP") -> None:
    """Make an ImageFormatSettings (render output or File Output node `format`) write multilayer
    float OpenEXR. 4.x: file_format 'OPEN_EXR_MULTILAYER'; 5.x: media_type 'MULTI_LAYER_IMAGE'."""
    if hasattr(image_format, "media_type"):
        image_format.media_type = "MULTI_LAYER_IMAGE"
    else:
        image_format.file_format = "OPEN_EXR_MULTILAYER"
    image_format.color_depth = color_depth
    image_format.exr_codec = codec
