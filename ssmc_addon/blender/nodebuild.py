"""Idempotent node building, and the Cycles SVM back end of the shading programs.

Rules (mitsuba-blender's `ensure_node_type`, docs/architecture.md):
- Node groups and nodes are found by NAME and reused; a node is replaced only when its type
  differs; nodes not in the declaration are removed; links are rewired from the declaration.
  Building twice gives an identical tree and never leaves `.001` copies.
- A group's interface is kept when it already matches the declaration (so links from group nodes
  in materials survive a rebuild); otherwise it is rebuilt.

`build_svm_group(name, program, images=None) -> bpy.types.ShaderNodeTree` turns a compiled
`core.shading.shaderexpr.Program` into a shader node group (Math / Vector Math / Mix / Geometry / Image
Texture nodes). Inputs declared `float` become Float sockets, `vec`/`band`/`dir` Vector sockets;
outputs are Color sockets (band -> RGB channels).
"""
from __future__ import annotations

import hashlib
import math
from collections import Counter

import bpy

from ..core.shading.shaderexpr import FLOAT, VEC, Program
from . import compat

# DAG op -> (Math operation, Vector Math operation or None)
_MATH = {
    "add": ("ADD", "ADD"), "sub": ("SUBTRACT", "SUBTRACT"), "mul": ("MULTIPLY", "MULTIPLY"),
    "div": ("DIVIDE", "DIVIDE"), "pow": ("POWER", "POWER"), "min": ("MINIMUM", "MINIMUM"),
    "max": ("MAXIMUM", "MAXIMUM"), "abs": ("ABSOLUTE", "ABSOLUTE"), "sin": ("SINE", "SINE"),
    "cos": ("COSINE", "COSINE"), "tan": ("TANGENT", "TANGENT"), "floor": ("FLOOR", "FLOOR"),
    "sqrt": ("SQRT", None), "exp": ("EXPONENT", None), "log": ("LOGARITHM", None),
    "asin": ("ARCSINE", None), "acos": ("ARCCOSINE", None), "atan": ("ARCTANGENT", None),
    "atan2": ("ARCTAN2", None), "lt": ("LESS_THAN", None), "gt": ("GREATER_THAN", None),
}
_VEC_FUNC = {"dot": ("DOT_PRODUCT", "Value"), "cross": ("CROSS_PRODUCT", "Vector"),
             "normalize": ("NORMALIZE", "Vector"), "length": ("LENGTH", "Value")}



# ---- generic idempotent helpers ---------------------------------------------------------------
def ensure_node_group(name: str, tree_type: str = "ShaderNodeTree"):
    """Get the node group `name` (of `tree_type`), creating it if missing. Never makes a copy."""
    ng = bpy.data.node_groups.get(name)
    if ng is not None and ng.bl_idname != tree_type:
        bpy.data.node_groups.remove(ng)
        ng = None
    if ng is None:
        ng = bpy.data.node_groups.new(name, tree_type)
        if ng.name != name:  # a name clash with another ID type cannot happen in node_groups
            raise RuntimeError(f"could not create node group '{name}' (got '{ng.name}')")
    return ng


def ensure_node(tree, name: str, bl_idname: str, *, location=None, label=None):
    """The node called `name` in `tree`, replaced only when its type differs."""
    node = tree.nodes.get(name)
    if node is not None and node.bl_idname != bl_idname:
        tree.nodes.remove(node)
        node = None
    if node is None:
        node = tree.nodes.new(bl_idname)
        node.name = name
    if label is not None:
        node.label = label
    if location is not None:
        node.location = location
    return node


def remove_nodes_except(tree, keep_names) -> int:
    keep = set(keep_names)
    gone = [n for n in tree.nodes if n.name not in keep]
    for n in gone:
        tree.nodes.remove(n)
    return len(gone)


def clear_links(tree) -> None:
    for link in list(tree.links):
        tree.links.remove(link)


def ensure_interface(tree, inputs, outputs) -> bool:
    """Make the group interface equal to `inputs` / `outputs`: lists of (name, socket_idname,
    default, description). Returns True when it had to be rebuilt."""
    want = [("INPUT", n, compat.socket_idname(t)) for n, t, _, _ in inputs] + \
        [("OUTPUT", n, compat.socket_idname(t)) for n, t, _, _ in outputs]
    have = [(it.in_out, it.name, it.bl_socket_idname) for it in compat.group_sockets(tree, "INPUT")] + \
        [(it.in_out, it.name, it.bl_socket_idname) for it in compat.group_sockets(tree, "OUTPUT")]
    rebuilt = have != want
    if rebuilt:
        compat.clear_group_interface(tree)
        for n, t, d, doc in outputs:
            compat.new_group_socket(tree, n, "OUTPUT", t, description=doc)
        for n, t, d, doc in inputs:
            compat.new_group_socket(tree, n, "INPUT", t, description=doc)
    # defaults and descriptions are (re)set every time: same declaration -> same tree
    items = {(it.in_out, it.name): it for it in tree.interface.items_tree if it.item_type == "SOCKET"}
    for n, t, d, doc in inputs:
        it = items[("INPUT", n)]
        it.description = doc
        if d is not None:
            if hasattr(it, "min_value"):
                it.min_value, it.max_value = -3.4e38, 3.4e38
            it.default_value = d
    for n, t, d, doc in outputs:
        items[("OUTPUT", n)].description = doc
    return rebuilt


def ensure_float_image(name, table, what, *, pack=True):
    """Float RGBA image holding table[j (v, bottom row first), i (u), channel] (3 or 4 channels;
    alpha 1 when 3), for lookup tables read by Image Texture nodes. Idempotent: reused under the
    same name (recreated only when the size changes), pixels rewritten; Non-Color, alpha
    channel-packed (data, never (un)premultiplied); packed (float EXR, lossless) so that a saved
    .blend renders the same."""
    import numpy as np
    table = np.asarray(table, dtype=np.float32)
    h, w, c = table.shape
    img = bpy.data.images.get(name)
    if img is not None and (tuple(img.size) != (w, h) or not img.is_float):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    img.alpha_mode = "CHANNEL_PACKED"
    px = np.ones((h, w, 4), dtype=np.float32)
    px[..., :c] = table
    img.pixels.foreach_set(px.ravel())
    img.update()
    if pack:
        img.file_format = "OPEN_EXR"
        img.pack()
    img["ssmc_table"] = what
    return img


def sky_view_attribute(node):
    """Make `node` (a ShaderNodeAttribute) read the terrain's sky-view factor V_d (the mesh's
    POINT attribute core.shading.shaderparams.SKY_VIEW_ATTRIBUTE); returns its Fac output (0 where the
    mesh has no such attribute)."""
    from ..core.shading.shaderparams import SKY_VIEW_ATTRIBUTE
    node.attribute_type = "GEOMETRY"
    node.attribute_name = SKY_VIEW_ATTRIBUTE
    return node.outputs["Fac"]


def set_socket_value(sock, value) -> None:
    """Set an input socket's default value from a float or a 3-sequence (vector/colour sockets)."""
    dv = sock.default_value
    if isinstance(value, (int, float)):
        if hasattr(dv, "__len__"):
            n = len(dv)
            sock.default_value = [float(value)] * min(n, 3) + [1.0] * (n - 3)
        else:
            sock.default_value = float(value)
    else:
        vals = [float(v) for v in value]
        if hasattr(dv, "__len__"):
            n = len(dv)
            sock.default_value = (vals + [1.0] * n)[:n] if n > len(vals) else vals[:n]
        else:
            raise TypeError(f"socket '{sock.name}' takes a float, not {value!r}")


# ---- SVM back end ---------------------------------------------------------------------------
class _SVMEmitter:
    def __init__(self, tree, program: Program, images):
        self.tree, self.p, self.images = tree, program, dict(images or {})
        self.names: list[str] = []
        self.links: list = []
        self.src: dict[int, object] = {}   # DAG id -> socket or ('const', value)
        self.depth: dict[int, int] = {}
        self.rows: dict[int, int] = {}
        self.fused, self.absorbed = _fma_fusions(program)
        self.clamps = _unit_clamps(program, self.absorbed)
        self.absorbed |= {self.clamps[k][2] for k in self.clamps}
        self.clamps = {k: v[:2] for k, v in self.clamps.items()}

    # a node at layout column `col`
    def node(self, name, idname, col, **props):
        row = self.rows.get(col, 0)
        self.rows[col] = row + 1
        n = ensure_node(self.tree, name, idname, location=(col * 200.0, -row * 160.0))
        for k, v in props.items():
            setattr(n, k, v)
        self.names.append(name)
        return n

    def feed(self, sock, k, as_vec=False):
        """Connect DAG value k to input socket `sock` (link, or set a constant default)."""
        s = self.src[k]
        if isinstance(s, tuple):
            set_socket_value(sock, s[1])
        else:
            self.links.append((s, sock))

    def col(self, k):
        return self.depth.get(k, 0)

    def emit(self):
        p = self.p
        gin = self.node("Group Input", "NodeGroupInput", -2)
        gout = self.node("Group Output", "NodeGroupOutput", 0)
        geom = None
        for n in p.used():
            args = [a for a in n.args if isinstance(a, int)] if n.op not in ("const", "input", "geom") else []
            d = 1 + max((self.depth.get(a, 0) for a in args), default=0)
            self.depth[n.id] = d
            nm = f"e{n.id:04d}_{n.op}"
            if n.op == "const":
                self.src[n.id] = ("const", n.args[0])
            elif n.op == "input":
                self.src[n.id] = gin.outputs[n.args[0]]
            elif n.op == "geom":
                if geom is None:
                    geom = self.node("Geometry", "ShaderNodeNewGeometry", -1)
                self.src[n.id] = geom.outputs["Normal" if n.args[0] == "normal" else "Incoming"]
            elif n.op == "ao" and p.flags.get("SKY_VIEW") == "dem":
                self.src[n.id] = sky_view_attribute(self.node("Sky View", "ShaderNodeAttribute", -1))
            elif n.op == "ao":
                samples = int(p.flags.get("AO_SAMPLES", 16))
                ao = self.node("Ambient Occlusion", "ShaderNodeAmbientOcclusion", -1,
                               samples=samples, inside=False, only_local=False)
                set_socket_value(ao.inputs["Distance"], float(p.flags.get("AO_DISTANCE", 1000.0)))
                self.src[n.id] = ao.outputs["AO"]
            elif n.op in _VEC_FUNC:
                op, out = _VEC_FUNC[n.op]
                vm = self.node(nm, "ShaderNodeVectorMath", d, operation=op)
                for i, a in enumerate(n.args):
                    self.feed(vm.inputs[i], a)
                self.src[n.id] = vm.outputs[out]
            elif n.op in ("x_of", "y_of", "z_of"):
                sep = self.separate(n.args[0])
                self.src[n.id] = sep.outputs["XYZ".index(n.op[0].upper())]
            elif n.op == "vec3":
                c = self.node(nm, "ShaderNodeCombineXYZ", d)
                for i, a in enumerate(n.args):
                    self.feed(c.inputs[i], a)
                self.src[n.id] = c.outputs[0]
            elif n.op == "where":
                self.emit_where(n, nm, d)
            elif n.op == "htable":
                self.emit_htable(n, nm, d)
            elif n.op == "smithf":
                self.emit_smithf(n, nm, d)
            elif n.id in self.clamps:
                x, lo = self.clamps[n.id]         # clamp(x, lo, 1), 0 <= lo: MAXIMUM + Clamp option
                m = self.node(nm, "ShaderNodeMath", d, operation="MAXIMUM", use_clamp=True)
                self.feed(m.inputs[0], x)
                m.inputs[1].default_value = lo
                self.src[n.id] = m.outputs[0]
            elif n.id in self.absorbed:
                continue                            # a product emitted inside its MULTIPLY_ADD
            elif n.id in self.fused:
                a, b, c = self.fused[n.id]
                idname = "ShaderNodeMath" if n.type == FLOAT else "ShaderNodeVectorMath"
                m = self.node(nm, idname, d, operation="MULTIPLY_ADD")
                for i, x in enumerate((a, b, c)):
                    self.feed(m.inputs[i], x)
                self.src[n.id] = m.outputs[0]
            elif n.type == FLOAT:
                m = self.node(nm, "ShaderNodeMath", d, operation=_MATH[n.op][0], use_clamp=False)
                for i, a in enumerate(n.args):
                    self.feed(m.inputs[i], a)
                _log_base(m, n.op)
                self.src[n.id] = m.outputs[0]
            elif n.op == "mul" and self._scale_args(n) is not None:
                v, f = self._scale_args(n)          # vec x float: SCALE (no float->vector convert)
                vm = self.node(nm, "ShaderNodeVectorMath", d, operation="SCALE")
                self.feed(vm.inputs[0], v)
                self.feed(vm.inputs["Scale"], f)
                self.src[n.id] = vm.outputs["Vector"]
            elif n.op in ("exp", "sqrt"):
                # one Vector Math POWER for 3 bands: exp(x) = e^x, sqrt(x) = x^0.5 (safe_powf: a
                # negative base with a non-integer exponent gives 0, as Math SQRT does)
                vm = self.node(nm, "ShaderNodeVectorMath", d, operation="POWER")
                if n.op == "exp":
                    set_socket_value(vm.inputs[0], (math.e,) * 3)
                    self.feed(vm.inputs[1], n.args[0])
                else:
                    self.feed(vm.inputs[0], n.args[0])
                    set_socket_value(vm.inputs[1], (0.5,) * 3)
                self.src[n.id] = vm.outputs["Vector"]
            elif _MATH[n.op][1] is not None:
                vm = self.node(nm, "ShaderNodeVectorMath", d, operation=_MATH[n.op][1])
                for i, a in enumerate(n.args):
                    self.feed(vm.inputs[i], a)
                self.src[n.id] = vm.outputs["Vector"]
            else:
                self.emit_componentwise(n, nm, d)
        # outputs
        gcol = 2 + max(self.depth.values(), default=0)
        gout.location = (gcol * 200.0, 0.0)
        for o in p.outputs:
            s = self.src[o.node]
            if isinstance(s, tuple):
                v = self.node(f"const_{o.name}", "ShaderNodeValue", gcol - 1)
                v.outputs[0].default_value = s[1]
                s = v.outputs[0]
            self.links.append((s, gout.inputs[o.name]))
        return self.names, self.links

    def _scale_args(self, n):
        """(vec arg, float arg) of a vec x float product whose float factor is not a constant."""
        a, b = n.args
        ta, tb = self.p.nodes[a].type, self.p.nodes[b].type
        if ta == VEC and tb == FLOAT and not isinstance(self.src[b], tuple):
            return a, b
        if tb == VEC and ta == FLOAT and not isinstance(self.src[a], tuple):
            return b, a
        return None

    def separate(self, k):
        name = f"sep{k:04d}"
        if name in self.names:
            return self.tree.nodes[name]
        sep = self.node(name, "ShaderNodeSeparateXYZ", self.col(k) + 1)
        self.feed(sep.inputs[0], k)
        return sep

    def comp(self, k, c):
        """Component c (0..2) of DAG value k: a socket or ('const', v)."""
        if self.p.nodes[k].type == FLOAT:
            return self.src[k]
        s = self.src[k]
        if isinstance(s, tuple):
            return s
        return self.separate(k).outputs[c]

    def emit_componentwise(self, n, nm, d):
        comb = self.node(nm, "ShaderNodeCombineXYZ", d + 1)
        for c in range(3):
            m = self.node(f"{nm}_{'xyz'[c]}", "ShaderNodeMath", d, operation=_MATH[n.op][0], use_clamp=False)
            _log_base(m, n.op)
            for i, a in enumerate(n.args):
                s = self.comp(a, c)
                if isinstance(s, tuple):
                    set_socket_value(m.inputs[i], s[1])
                else:
                    self.links.append((s, m.inputs[i]))
            self.links.append((m.outputs[0], comb.inputs[c]))
        self.src[n.id] = comb.outputs[0]

    def emit_where(self, n, nm, d):
        vec = n.type == VEC
        mix = self.node(nm, "ShaderNodeMix", d, data_type="VECTOR" if vec else "FLOAT", clamp_factor=True)
        if vec:
            mix.factor_mode = "UNIFORM"
        suffix = "Vector" if vec else "Float"
        ins = {s.identifier: s for s in mix.inputs}
        self.feed(ins["Factor_Float"], n.args[0])
        self.feed(ins[f"A_{suffix}"], n.args[2])   # factor 0 -> A = the 'else' value
        self.feed(ins[f"B_{suffix}"], n.args[1])
        outs = {s.identifier: s for s in mix.outputs}
        self.src[n.id] = outs[f"Result_{suffix}"]

    def image_lookup(self, img, vector, tex_name, sep_name, d):
        """The table image `img` read at the coordinate socket `vector` (an Image Texture node,
        'Linear' interpolation, 'EXTEND', at depth d + 2) and its colour split into x, y, z (a
        Separate XYZ node at d + 3); returns the Separate XYZ node. Shared by the H and Smith tables."""
        tex = self.node(tex_name, "ShaderNodeTexImage", d + 2, interpolation="Linear",
                        extension="EXTEND", projection="FLAT")
        tex.image = img
        self.links.append((vector, tex.inputs["Vector"]))
        sep = self.node(sep_name, "ShaderNodeSeparateXYZ", d + 3)
        self.links.append((tex.outputs["Color"], sep.inputs[0]))
        return sep

    def emit_htable(self, n, nm, d):
        """Bilinear lookup of the exact-H ratio table: texel centres at (k + 0.5)/N (Cycles
        'Linear' interpolation, 'EXTEND'); grid node k sits at a = k/(N-1)."""
        img = self.images.get("htable")
        if img is None:
            raise RuntimeError("program uses htable() but no H table image was given")
        size = img.size[0]
        scale, off = (size - 1) / size, 0.5 / size
        a_k, g_k = n.args
        ua = self.node(f"{nm}_u", "ShaderNodeMath", d, operation="MULTIPLY_ADD", use_clamp=False)
        self.feed(ua.inputs[0], a_k)
        ua.inputs[1].default_value, ua.inputs[2].default_value = scale, off
        comb = self.node(nm, "ShaderNodeCombineXYZ", d + 3)
        for c in range(3):
            vg = self.node(f"{nm}_v{c}", "ShaderNodeMath", d, operation="MULTIPLY_ADD", use_clamp=False)
            s = self.comp(g_k, c)
            if isinstance(s, tuple):
                vg.inputs[0].default_value = s[1]
            else:
                self.links.append((s, vg.inputs[0]))
            vg.inputs[1].default_value, vg.inputs[2].default_value = scale, off
            uv = self.node(f"{nm}_uv{c}", "ShaderNodeCombineXYZ", d + 1)
            self.links.append((ua.outputs[0], uv.inputs[0]))
            self.links.append((vg.outputs[0], uv.inputs[1]))
            sep = self.image_lookup(img, uv.outputs[0], f"{nm}_tex{c}", f"{nm}_sep{c}", d)
            self.links.append((sep.outputs[0], comb.inputs[c]))
        self.src[n.id] = comb.outputs[0]


    def emit_smithf(self, n, nm, d):
        """Linear lookup of the 1-D Smith table (an N x 1 image; v = 0.5 is its only row)."""
        img = self.images.get("smithf")
        if img is None:
            raise RuntimeError("program uses smithf() but no Smith table image was given")
        size = img.size[0]
        ua = self.node(f"{nm}_u", "ShaderNodeMath", d, operation="MULTIPLY_ADD", use_clamp=False)
        self.feed(ua.inputs[0], n.args[0])
        ua.inputs[1].default_value, ua.inputs[2].default_value = (size - 1) / size, 0.5 / size
        # the float coordinate goes straight in (-> (u, u, u)): with one row and EXTEND any v reads
        # that row, so no Combine XYZ (3 SVM nodes) is needed
        sep = self.image_lookup(img, ua.outputs[0], f"{nm}_tex", f"{nm}_sep", d)
        self.src[n.id] = sep.outputs[0]
        self.depth[n.id] = d + 3


def _uses(program: Program):
    """(the nodes the outputs use, in order; how many nodes take each node id as an argument; the
    ids of the output nodes): what the two fusions below check before merging nodes."""
    used = program.used()
    uses = Counter()
    for n in used:
        if n.op not in ("const", "input", "geom", "ao"):
            uses.update(a for a in n.args if isinstance(a, int))
    return used, uses, {o.node for o in program.outputs}


def _fma_fusions(program: Program):
    """add(mul(a, b), c) -> one MULTIPLY_ADD node (Math or Vector Math) where the product has no
    other use and the same type as the sum: one SVM node instead of two, same float arithmetic.
    Returns ({add id: (a, b, c)}, {absorbed mul ids})."""
    used, uses, outs = _uses(program)
    fused, absorbed = {}, set()
    for n in used:
        if n.op != "add":
            continue
        for k, other in ((n.args[0], n.args[1]), (n.args[1], n.args[0])):
            m = program.nodes[k]
            if (m.op == "mul" and uses[k] == 1 and k not in outs and k not in absorbed
                    and m.type == n.type):
                fused[n.id] = (m.args[0], m.args[1], other)
                absorbed.add(k)
                break
    return fused, absorbed


def _unit_clamps(program: Program, absorbed):
    """min(max(x, lo), 1) with a constant 0 <= lo <= 1 on floats, the max used only there: one Math
    MAXIMUM with use_clamp (Cycles clamps the result to [0, 1]), same value.
    Returns {min id: (x, lo, max id)}."""
    used, uses, outs = _uses(program)
    cval = lambda k: program.nodes[k].args[0] if program.nodes[k].op == "const" else None  # noqa: E731
    out = {}
    for n in used:
        if n.op != "min" or n.type != FLOAT or n.id in absorbed:
            continue
        for k, one in ((n.args[0], n.args[1]), (n.args[1], n.args[0])):
            m = program.nodes[k]
            if cval(one) != 1.0 or m.op != "max" or uses[k] != 1 or k in outs or k in absorbed:
                continue
            for x, lo in ((m.args[0], m.args[1]), (m.args[1], m.args[0])):
                c = cval(lo)
                if c is not None and 0.0 <= c <= 1.0 and cval(x) is None:
                    out[n.id] = (x, c, k)
                    break
            if n.id in out:
                break
    return out


def _log_base(node, op):
    """Cycles' Math LOGARITHM is log(a)/log(base): natural log needs base e on the 2nd input."""
    if op == "log":
        node.inputs[1].default_value = math.e


def program_interface(program: Program):
    ins = [(i.name, "FLOAT" if i.type == FLOAT else "VECTOR", i.default,
            f"{i.doc} [{i.unit}]" if i.unit else i.doc) for i in program.inputs]
    outs = [(o.name, "COLOR", None, f"{o.doc} [{o.unit}]" if o.unit else o.doc) for o in program.outputs]
    return ins, outs


def program_digest(program: Program, images=None) -> str:
    """Identity of what a group is built from: program text, flags and the table images."""
    h = hashlib.sha1()
    h.update(program.source.encode())
    h.update(repr(sorted(program.flags.items())).encode())
    for k, img in sorted((images or {}).items()):
        h.update(f"{k}={getattr(img, 'name', None)}:{tuple(getattr(img, 'size', ()))}".encode())
    return h.hexdigest()[:16]


def _is_current(tree, digest) -> bool:
    if tree.get("ssmc_digest") != digest or tree.get("ssmc_nodes") != len(tree.nodes):
        return False
    return all(n.image is not None for n in tree.nodes if n.bl_idname == "ShaderNodeTexImage")


def build_svm_group(name: str, program: Program, images=None, *, force: bool = False):
    """Build (or rebuild in place) the shader node group `name` from `program`. Idempotent; a group
    already built from the same program, flags and tables is left as it is (unless `force`)."""
    tree = ensure_node_group(name)
    digest = program_digest(program, images)
    if not force and _is_current(tree, digest):
        return tree
    ins, outs = program_interface(program)
    ensure_interface(tree, ins, outs)
    clear_links(tree)
    em = _SVMEmitter(tree, program, images)
    names, links = em.emit()
    remove_nodes_except(tree, names)
    for a, b in links:
        tree.links.new(a, b)
    tree["ssmc_program"] = program.name
    tree["ssmc_flags"] = repr(sorted(program.flags.items()))
    tree["ssmc_digest"] = digest
    tree["ssmc_nodes"] = len(tree.nodes)
    return tree


def tree_signature(tree) -> list:
    """A comparable description of a node tree (nodes, key properties, defaults, links), used by
    tests to show that building twice gives an identical tree."""
    sig = []
    for n in sorted(tree.nodes, key=lambda n: n.name):
        props = tuple(getattr(n, k, None) for k in ("operation", "data_type", "interpolation"))
        vals = []
        for s in n.inputs:
            if hasattr(s, "default_value") and not s.is_linked:
                dv = s.default_value
                vals.append((s.identifier, tuple(dv) if hasattr(dv, "__len__") else dv))
        sig.append((n.name, n.bl_idname, props, tuple(vals),
                    getattr(getattr(n, "node_tree", None), "name", None)))
    links = sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier)
                   for l in tree.links)
    return [sig, links]
