"""Shading programs: one declaration, three back ends (Cycles SVM nodes, OSL source, numpy).

A shading program (``nodes/groups/*.ssmc``) is written in a small subset of Python syntax. It is
PARSED with :mod:`ast` and compiled to a typed expression DAG; it is never executed. The same DAG
is emitted as a Cycles node group (``blender.nodebuild``), as OSL source (``blender.osl``) and is
evaluated here with numpy using Cycles' *safe* maths semantics (division by 0 -> 0, sqrt/log of
a non-positive number -> 0, acos/asin clamp), so tests can check the program against the physics
core without Blender, and renders can be checked against this evaluator and the core.

Language
--------
- Types: ``float`` (scalar) and ``vec`` (3-vector). ``band`` is a ``vec`` holding one spectral band
  per component (R, G, B = band 0, 1, 2); ``dir`` a world-space direction. Scalars broadcast.
- Top-level ``name: band = input(default, unit="...", doc="...")`` declares a group input.
- ``output("name", expr, unit="...", doc="...")`` declares an output (its type is inferred).
- Names given in ``flags`` (UPPERCASE by convention) are build-time flags (``H``, ``ROUGH``, ...); ``if`` statements whose test
  only uses flags and literals are resolved at compile time (the branch not taken is dropped).
- ``def f(a, b): ...; return expr`` defines a function that is inlined at each call.
- Built-ins: ``+ - * / **``, unary ``-``, ``a < b`` / ``a > b`` (1.0 or 0.0), ``where(c, a, b)``,
  ``sqrt exp log sin cos tan asin acos atan atan2 abs min max clamp floor`` (component-wise on
  vec), ``dot cross normalize length vec3 x_of y_of z_of``, ``normal()`` and ``incoming()``
  (Geometry node: shading normal, unit vector towards the viewer), ``htable(x, w)`` (exact
  H ratio table at (sqrt(mu), gamma) -> band; see ``blender.materials``), ``smithf(u)`` (Smith
  masking integral F(b) at u = b/(1+b), 1-D table),
  ``ao()`` (ambient occlusion, cosine-weighted unoccluded fraction), ``pi``.
Identical sub-expressions are shared (hash-consing), so the node count is that of the DAG.
"""
from __future__ import annotations

import ast
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

FLOAT, VEC = "float", "vec"
_DECL_TYPES = {"float": FLOAT, "vec": VEC, "band": VEC, "dir": VEC}

# Ops with a native vector form in Cycles' Vector Math node; others are expanded per component.
VECTOR_NATIVE = {"add", "sub", "mul", "div", "pow", "min", "max", "abs", "sin", "cos", "tan", "floor"}
UNARY = {"sqrt", "exp", "log", "sin", "cos", "tan", "asin", "acos", "atan", "abs", "floor"}
BINARY = {"add", "sub", "mul", "div", "pow", "min", "max", "atan2", "lt", "gt"}


@dataclass(frozen=True)
class Node:
    """One operation of the DAG. ``args`` are Node ids (ints) or, for 'const', the value."""
    op: str
    args: tuple
    type: str
    id: int = field(compare=False, default=-1)


@dataclass
class InputDecl:
    name: str
    type: str
    default: tuple | float
    unit: str = ""
    doc: str = ""
    kind: str = "band"


@dataclass
class OutputDecl:
    name: str
    node: int
    type: str
    unit: str = ""
    doc: str = ""


@dataclass
class Program:
    """A compiled shading program: DAG nodes in topological order, inputs, outputs, flags."""
    name: str
    nodes: list[Node]
    inputs: list[InputDecl]
    outputs: list[OutputDecl]
    flags: dict
    source: str = ""

    def used(self) -> list[Node]:
        """Nodes reachable from the outputs, in topological order."""
        keep = set()
        stack = [o.node for o in self.outputs]
        while stack:
            k = stack.pop()
            if k in keep:
                continue
            keep.add(k)
            n = self.nodes[k]
            if n.op not in ("const", "input", "geom", "ao"):
                stack.extend(a for a in n.args if isinstance(a, int))
        return [n for n in self.nodes if n.id in keep]

    def input_names(self) -> list[str]:
        return [i.name for i in self.inputs]

    def uses(self, op: str) -> bool:
        return any(n.op == op for n in self.used())


class _Compiler:
    def __init__(self, name, source, flags, filename):
        self.name, self.source, self.flags, self.filename = name, source, dict(flags), filename
        self.nodes: list[Node] = []
        self.index: dict = {}
        self.inputs: list[InputDecl] = []
        self.outputs: list[OutputDecl] = []
        self.funcs: dict[str, ast.FunctionDef] = {}

    # -- errors ---------------------------------------------------------------------------
    def err(self, node, msg):
        line = getattr(node, "lineno", "?")
        return SSMCInputError(f"line {line}: {msg}", file=self.filename, entry=self.name)

    # -- DAG construction (hash-consed) ---------------------------------------------------
    def mk(self, op, args, typ):
        key = (op, tuple(args), typ)
        if key in self.index:
            return self.index[key]
        n = Node(op, tuple(args), typ, len(self.nodes))
        self.nodes.append(n)
        self.index[key] = n.id
        return n.id

    def const(self, v):
        return self.mk("const", (float(v),), FLOAT)

    def t(self, k):
        return self.nodes[k].type

    def cval(self, k):
        n = self.nodes[k]
        return n.args[0] if n.op == "const" else None

    def op(self, op, *args):
        """Typed construction with constant folding of all-constant scalar expressions."""
        types = [self.t(a) for a in args]
        if op in ("dot", "length"):
            if any(t != VEC for t in types):
                raise SSMCInputError(f"{op}() needs vec arguments", file=self.filename)
            return self.mk(op, args, FLOAT)
        if op in ("cross", "normalize"):
            return self.mk(op, args, VEC)
        if op in ("x_of", "y_of", "z_of"):
            if types[0] != VEC:
                return args[0]
            return self.mk(op, args, FLOAT)
        if op == "vec3":
            return self.mk(op, args, VEC)
        if op in ("lt", "gt") and VEC in types:
            raise SSMCInputError(f"comparison '{op}' is defined for float operands only", file=self.filename)
        if op == "where":
            if self.t(args[0]) != FLOAT:
                raise SSMCInputError("where() condition must be a float", file=self.filename)
            typ = VEC if VEC in types[1:] else FLOAT
            return self.mk(op, args, typ)
        typ = VEC if VEC in types else FLOAT
        if typ == FLOAT and all(self.cval(a) is not None for a in args):
            return self.const(eval_scalar(op, *[self.cval(a) for a in args]))
        # algebraic identities that keep generated graphs small
        if op == "mul":
            for a, b in (args, args[::-1]):
                if self.cval(a) == 1.0:
                    return b
        if op in ("add", "sub") and self.cval(args[1]) == 0.0:
            return args[0]
        if op == "add" and self.cval(args[0]) == 0.0:
            return args[1]
        if op == "div" and self.cval(args[1]) == 1.0:
            return args[0]
        return self.mk(op, args, typ)

    # -- statements -----------------------------------------------------------------------
    def compile(self):
        try:
            tree = ast.parse(self.source, filename=str(self.filename))
        except SyntaxError as e:
            raise SSMCInputError(f"line {e.lineno}: syntax error: {e.msg}", file=self.filename,
                                 entry=self.name) from None
        env: dict = {}
        self.globals = env          # functions see the top-level names (inputs) defined so far
        self.block(tree.body, env, top=True)
        if not self.outputs:
            raise self.err(tree, "the program declares no output(...)")
        return Program(self.name, self.nodes, self.inputs, self.outputs, self.flags, self.source)

    def block(self, stmts, env, top=False):
        for s in stmts:
            r = self.stmt(s, env, top)
            if r is not None:
                return r
        return None

    def stmt(self, s, env, top):
        if isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant) and isinstance(s.value.value, str):
            return None  # docstring
        if isinstance(s, ast.FunctionDef):
            if not top:
                raise self.err(s, "functions must be defined at top level")
            self.funcs[s.name] = s
            return None
        if isinstance(s, ast.AnnAssign):
            if not top:
                raise self.err(s, "inputs are declared at top level")
            return self.decl_input(s, env)
        if isinstance(s, ast.Assign):
            if len(s.targets) != 1 or not isinstance(s.targets[0], ast.Name):
                raise self.err(s, "only 'name = expression' assignments are allowed")
            name = s.targets[0].id
            if name in self.flags:
                raise self.err(s, f"'{name}' is a build-time flag and cannot be assigned")
            env[name] = self.expr(s.value, env)
            return None
        if isinstance(s, ast.If):
            take = self.flag_test(s.test)
            return self.block(s.body if take else s.orelse, env, top)
        if isinstance(s, ast.Return):
            if top:
                raise self.err(s, "return outside a function")
            return self.expr(s.value, env)
        if isinstance(s, ast.Expr) and isinstance(s.value, ast.Call) and _fname(s.value) == "output":
            return self.decl_output(s.value, env)
        if isinstance(s, ast.Pass):
            return None
        raise self.err(s, f"statement {type(s).__name__} is not part of the shading language")

    def decl_input(self, s, env):
        if not isinstance(s.target, ast.Name) or not isinstance(s.annotation, ast.Name):
            raise self.err(s, "input declaration must read 'name: type = input(default, ...)'")
        typ = _DECL_TYPES.get(s.annotation.id)
        if typ is None:
            raise self.err(s, f"unknown type '{s.annotation.id}' (float, vec, band, dir)")
        call = s.value
        if not (isinstance(call, ast.Call) and _fname(call) == "input"):
            raise self.err(s, "input declaration must call input(default, unit=..., doc=...)")
        default = self.literal(call.args[0]) if call.args else 0.0
        kw = {k.arg: self.literal(k.value) for k in call.keywords}
        if typ == VEC:
            default = tuple(float(x) for x in default) if isinstance(default, (tuple, list)) else (float(default),) * 3
        else:
            default = float(default)
        name = s.target.id
        self.inputs.append(InputDecl(name, typ, default, kw.get("unit", ""), kw.get("doc", ""),
                                     s.annotation.id))
        env[name] = self.mk("input", (name,), typ)
        return None

    def decl_output(self, call, env):
        if len(call.args) != 2:
            raise self.err(call, "output(name, expression, unit=..., doc=...)")
        name = self.literal(call.args[0])
        k = self.expr(call.args[1], env)
        kw = {x.arg: self.literal(x.value) for x in call.keywords}
        self.outputs.append(OutputDecl(name, k, self.t(k), kw.get("unit", ""), kw.get("doc", "")))
        return None

    def literal(self, node):
        try:
            return ast.literal_eval(node)
        except ValueError:
            raise self.err(node, "expected a literal") from None

    def flag_test(self, node):
        if isinstance(node, ast.Name):
            if node.id not in self.flags:
                raise self.err(node, f"'if' tests build-time flags only ('{node.id}' is not a set flag)")
            return self.flags[node.id]
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            return not self.flag_test(node.operand)
        if isinstance(node, ast.BoolOp):
            vals = [bool(self.flag_test(v)) for v in node.values]
            return all(vals) if isinstance(node.op, ast.And) else any(vals)
        if isinstance(node, ast.Compare) and len(node.ops) == 1:
            a, b = self.flag_test(node.left), self.flag_test(node.comparators[0])
            o = node.ops[0]
            if isinstance(o, ast.Eq):
                return a == b
            if isinstance(o, ast.NotEq):
                return a != b
            if isinstance(o, ast.In):
                return a in b
        if isinstance(node, ast.Tuple):
            return tuple(self.flag_test(e) for e in node.elts)
        raise self.err(node, "unsupported build-time test")

    # -- expressions ----------------------------------------------------------------------
    def expr(self, e, env):
        if isinstance(e, ast.Constant) and isinstance(e.value, (int, float)) and not isinstance(e.value, bool):
            return self.const(e.value)
        if isinstance(e, ast.Name):
            if e.id in env:
                return env[e.id]
            if e.id == "pi":
                return self.const(math.pi)
            if e.id in self.flags and isinstance(self.flags[e.id], (int, float)):
                return self.const(float(self.flags[e.id]))
            raise self.err(e, f"unknown name '{e.id}'")
        if isinstance(e, ast.BinOp):
            ops = {ast.Add: "add", ast.Sub: "sub", ast.Mult: "mul", ast.Div: "div", ast.Pow: "pow"}
            o = ops.get(type(e.op))
            if o is None:
                raise self.err(e, f"operator {type(e.op).__name__} not supported")
            return self.op(o, self.expr(e.left, env), self.expr(e.right, env))
        if isinstance(e, ast.UnaryOp) and isinstance(e.op, ast.USub):
            return self.op("mul", self.const(-1.0), self.expr(e.operand, env))
        if isinstance(e, ast.Compare) and len(e.ops) == 1:
            o = {ast.Lt: "lt", ast.Gt: "gt"}.get(type(e.ops[0]))
            if o is None:
                raise self.err(e, "only < and > comparisons are supported")
            return self.op(o, self.expr(e.left, env), self.expr(e.comparators[0], env))
        if isinstance(e, ast.IfExp):
            return self.expr(e.body if self.flag_test(e.test) else e.orelse, env)
        if isinstance(e, ast.Call):
            return self.call(e, env)
        raise self.err(e, f"expression {type(e).__name__} not supported")

    def call(self, e, env):
        f = _fname(e)
        if e.keywords:
            raise self.err(e, f"{f}(): keyword arguments are not supported here")
        if f in self.funcs:
            fd = self.funcs[f]
            params = [a.arg for a in fd.args.args]
            if len(params) != len(e.args):
                raise self.err(e, f"{f}() takes {len(params)} arguments")
            local = dict(self.globals)
            local.update({p: self.expr(a, env) for p, a in zip(params, e.args)})
            r = self.block(fd.body, local)
            if r is None:
                raise self.err(fd, f"function {f}() has no return")
            return r
        args = [self.expr(a, env) for a in e.args]
        if f == "normal" or f == "incoming":
            return self.mk("geom", (f,), VEC)
        if f == "ao":
            return self.mk("ao", (), FLOAT)
        if f == "where":
            return self.op("where", *args)
        if f == "clamp":
            return self.op("min", self.op("max", args[0], args[1]), args[2])
        if f == "htable":
            if len(args) != 2 or self.t(args[0]) != FLOAT:
                raise self.err(e, "htable(sqrt_mu: float, gamma: band)")
            return self.mk("htable", tuple(args), VEC)
        if f == "smithf":
            if len(args) != 1 or self.t(args[0]) != FLOAT:
                raise self.err(e, "smithf(u: float)")
            return self.mk("smithf", tuple(args), FLOAT)
        if f in UNARY and len(args) == 1 or f in BINARY and len(args) == 2:
            return self.op(f, *args)
        if f in ("dot", "cross") and len(args) == 2 or f in ("normalize", "length", "x_of", "y_of", "z_of") \
                and len(args) == 1 or f == "vec3" and len(args) == 3:
            return self.op(f, *args)
        raise self.err(e, f"unknown function {f}() with {len(args)} arguments")


def _fname(call):
    if isinstance(call.func, ast.Name):
        return call.func.id
    raise SSMCInputError("only plain function calls are allowed")


def compile_program(source: str, flags: dict, *, name="program", filename=None) -> Program:
    """Parse and compile a shading program with the given build-time flags."""
    return _Compiler(name, source, flags, filename or name).compile()


def load_program(path, flags: dict) -> Program:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SSMCInputError(f"cannot read shading program: {e.strerror}", file=path) from None
    return compile_program(text, flags, name=path.stem, filename=path)


# ---- numpy evaluation with Cycles' safe semantics ---------------------------------------------
def _safe_div(a, b):
    b = np.asarray(b, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(b != 0, np.divide(a, np.where(b != 0, b, 1.0)), 0.0)


def _safe_pow(a, b):
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    bad = (a < 0) & (b != np.round(b))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = np.power(np.where(bad, 1.0, a), b)
    return np.where(bad, 0.0, r)


def _safe_log(a):
    a = np.asarray(a, float)
    return np.where(a > 0, np.log(np.where(a > 0, a, 1.0)), 0.0)


def _safe_sqrt(a):
    a = np.asarray(a, float)
    return np.sqrt(np.maximum(a, 0.0))


_NP = {
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "div": _safe_div, "pow": _safe_pow,
    "min": np.minimum, "max": np.maximum, "atan2": np.arctan2,
    "lt": lambda a, b: (np.asarray(a) < b).astype(float), "gt": lambda a, b: (np.asarray(a) > b).astype(float),
    "sqrt": _safe_sqrt, "exp": lambda a: np.exp(np.minimum(a, 88.0)), "log": _safe_log,
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "abs": np.abs, "floor": np.floor, "atan": np.arctan,
    "asin": lambda a: np.arcsin(np.clip(a, -1, 1)), "acos": lambda a: np.arccos(np.clip(a, -1, 1)),
}


def eval_scalar(op, *args):
    return float(_NP[op](*[np.float64(a) for a in args]))


def evaluate(program: Program, inputs: dict, geom: dict, *, htable=None, smithf=None, ao=None, shape=()):
    """Evaluate the program with numpy (float64). Vectors carry a trailing axis of 3.

    ``geom`` maps 'normal' and 'incoming' to arrays (..., 3); ``inputs`` maps input names to
    values (scalars or length-3); ``htable(x, w)`` evaluates the exact-H lookup (x (...,),
    w (..., 3)) -> (..., 3); ``ao`` is the ambient-occlusion factor (default 1).
    Returns {output name: array}.
    """
    vals: dict[int, np.ndarray] = {}
    decl = {i.name: i for i in program.inputs}
    for n in program.used():
        if n.op == "const":
            v = np.float64(n.args[0])
        elif n.op == "input":
            d = decl[n.args[0]]
            v = np.asarray(inputs.get(n.args[0], d.default), dtype=float)
            if n.type == VEC:
                v = np.broadcast_to(v, (3,)) if v.ndim == 0 else v
        elif n.op == "geom":
            v = np.asarray(geom[n.args[0]], dtype=float)
        elif n.op == "ao":
            v = np.float64(1.0) if ao is None else np.asarray(ao, float)
        else:
            a = [vals[x] for x in n.args]
            vec = [program.nodes[x].type == VEC for x in n.args]
            a = [x if isv or n.op in ("where", "vec3", "htable", "smithf") else
                 (np.asarray(x)[..., None] if n.type == VEC else x) for x, isv in zip(a, vec)]
            if n.op == "dot":
                v = np.sum(a[0] * a[1], axis=-1)
            elif n.op == "cross":
                v = np.cross(a[0], a[1])
            elif n.op == "length":
                v = np.sqrt(np.sum(a[0] ** 2, axis=-1))
            elif n.op == "normalize":
                ln = np.sqrt(np.sum(a[0] ** 2, axis=-1, keepdims=True))
                v = _safe_div(a[0], ln)
            elif n.op in ("x_of", "y_of", "z_of"):
                v = a[0][..., "xyz".index(n.op[0])]
            elif n.op == "vec3":
                v = np.stack(np.broadcast_arrays(*a), axis=-1)
            elif n.op == "where":
                c = a[0][..., None] if n.type == VEC else a[0]
                b1 = a[1] if (n.type == FLOAT or vec[1]) else np.asarray(a[1])[..., None]
                b2 = a[2] if (n.type == FLOAT or vec[2]) else np.asarray(a[2])[..., None]
                v = np.where(np.asarray(c) > 0.5, b1, b2)
            elif n.op == "htable":
                if htable is None:
                    raise ValueError("program uses htable(); pass htable=")
                v = htable(a[0], a[1])
            elif n.op == "smithf":
                if smithf is None:
                    raise ValueError("program uses smithf(); pass smithf=")
                v = smithf(a[0])
            else:
                with np.errstate(over="ignore", invalid="ignore"):
                    v = _NP[n.op](*a)
        vals[n.id] = v
    return {o.name: vals[o.node] for o in program.outputs}
