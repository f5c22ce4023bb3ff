"""Elaboration: classes + modifiers → a flat model with resolved names and checked units.

Steps: instantiate the class tree (extends flattened, modifiers merged outer-first,
replaceable components redeclared), then resolve every expression in the scope where it was
written and check its dimensions. Independent errors are collected and raised together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Note, Span, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import arrays, connections, objectives, tables, units
from hessdsl.model.arrays import Arr, ElementOf
from hessdsl.model.evaluate import evaluate, out_of_bounds, references
from hessdsl.model.flat import FlatAssert, FlatEquation, FlatModel, FlatVar, Sweep
from hessdsl.model.library import ClassEntry, Library

ATTRIBUTES = ("start", "min", "max", "unit", "fixed", "nominal")
FUNCTIONS_SAME_DIMS = ("abs", "min", "max", "ceil", "floor")
FUNCTIONS_DIMENSIONLESS = ("exp", "log", "log10", "sin", "cos", "tan", "asin", "acos", "atan",
                           "sinh", "cosh", "tanh", "asinh")
FUNCTIONS_ARRAY = ("sum", "size", "zeros", "ones", "fill")
FUNCTIONS = ("der", "sqrt", "sign", *FUNCTIONS_SAME_DIMS, *FUNCTIONS_DIMENSIONLESS,
             *FUNCTIONS_ARRAY)
# min/max of one argument: the least/greatest element of an array
ARITY = {"der": (1, 1), "min": (1, 2), "max": (1, 2), "size": (1, 2), "zeros": (1, 2),
         "ones": (1, 2), "fill": (2, 3)}
MAX_INSTANCES = 5_000  # component instances in one flat model
ANY = "any"  # dims of a bare literal 0: fits every unit
STRING = "string"
BOOLEAN = "boolean"


# ---- modifier trees ----------------------------------------------------------------------


@dataclass
class Bound:
    """An expression and where its names are looked up."""

    expr: ast.Expr
    instance: Instance  # variable names
    scope: ClassEntry  # class names


@dataclass
class ModNode:
    value: Bound | None = None
    redeclare: tuple[ClassEntry, ModTree] | None = None
    sub: ModTree = field(default_factory=dict)
    span: Span | None = None
    used: bool = False
    description: str | None = None  # `max = motor.P_max "motor power limit"`: names a limit


ModTree = dict[str, ModNode]


def merge(outer: ModTree, inner: ModTree) -> ModTree:
    """Outer modifiers win; sub-modifiers merge recursively."""
    out: ModTree = dict(inner)
    for name, node in outer.items():
        if name in out:
            base = out[name]
            out[name] = ModNode(
                value=node.value if node.value is not None else base.value,
                redeclare=node.redeclare if node.redeclare is not None else base.redeclare,
                sub=merge(node.sub, base.sub),
                span=node.span or base.span,
                description=node.description or base.description,
            )
        else:
            out[name] = node
    return out


# ---- instances ---------------------------------------------------------------------------


@dataclass(eq=False)
class Instance:
    path: tuple[str, ...]
    entry: ClassEntry
    elements: dict[str, Instance | VarSlot] = field(default_factory=dict)
    equations: list[tuple[ast.Equation | ast.Connect, ClassEntry]] = field(default_factory=list)
    initial: list[tuple[ast.Equation | ast.Connect, ClassEntry]] = field(default_factory=list)
    objectives: list[tuple[ast.Objective, ClassEntry]] = field(default_factory=list)
    bases: list[ClassEntry] = field(default_factory=list)
    broken: set[str] = field(default_factory=set)  # elements that failed (already reported)
    # a replaceable component is seen from outside through its constraining class only:
    interface: ClassEntry | None = None
    interface_names: frozenset[str] | None = None


@dataclass(eq=False)
class VarSlot:
    decl: ast.Declaration
    owner: Instance
    scope: ClassEntry
    base_type: str
    unit_text: str
    dims: units.Dims | None
    binding: Bound | None
    attrs: dict[str, Bound]
    flat: FlatVar | None = None
    label: str | None = None  # `v[2]` for an element of an array, else the declared name
    notes: dict[str, str] = field(default_factory=dict)  # descriptions of attributes


@dataclass(eq=False)
class ArraySlot:
    """`Real v[3]`, `Packs.Pack p[n]`: the elements (VarSlots or Instances), row-major."""

    decl: ast.Declaration
    shape: tuple[int, ...]
    items: list


def _element_mods(tree: ModTree, position: int, shape: tuple[int, ...], target: str) -> ModTree:
    """The modifiers of one element of an array declaration: an array value gives each
    element its own (`p[2](E = {1, 2} [kW*h])`), a scalar applies to every one."""
    out: ModTree = {}
    for key, node in tree.items():
        value = node.value
        if value is not None and not isinstance(value.expr, ast.Str):
            value = Bound(ElementOf(value.expr, position, shape, False, target,
                                    span=value.expr.span), value.instance, value.scope)
        out[key] = ModNode(value, node.redeclare, _element_mods(node.sub, position, shape,
                                                                target), node.span,
                           description=node.description)
    return out


class Elaborator:
    """Builds FlatModels from a Library; collects diagnostics instead of stopping at the first."""

    def __init__(self, library: Library):
        self.lib = library
        self.errors: list[Diagnostic] = []
        self._open: list[tuple[str, ...]] = []  # classes being instantiated, outermost first
        self._instances = 0  # instances made by the current flatten (a budget, see below)
        self._root_span: Span | None = None
        self._root_partial = False
        # replaceable components left at a partial class (reported once per component)
        self._unreplaced: list[tuple[tuple[str, ...], ClassEntry, ClassEntry,
                                     ast.Declaration]] = []
        self._top_spans: dict[str, Span] = {}  # where the root's own components are declared
        self.structural: set[int] = set()  # ids of VarSlots that set a size or an index

    # -- error collection
    def report(self, err: HessError) -> None:
        for d in err.diagnostics:
            if d not in self.errors:
                self.errors.append(d)

    def fail_if_errors(self) -> None:
        if self.errors:
            errors, self.errors = self.errors, []
            raise HessError(errors)

    # -- modifiers
    def mod_tree(self, mods, instance: Instance, scope: ClassEntry) -> ModTree:
        tree: ModTree = {}
        for m in mods:
            if isinstance(m, ast.Redeclaration):
                target = self.lib.resolve(scope, m.class_name, m.span)
                if not isinstance(target, ClassEntry):
                    raise HessError(Diagnostic(m.span, "redeclare needs a model class"))
                node = ModNode(redeclare=(target, self.mod_tree(m.mods, instance, scope)),
                               span=m.span)
            else:
                node = ModNode(value=Bound(m.value, instance, scope) if m.value else None,
                               sub=self.mod_tree(m.mods, instance, scope), span=m.span,
                               description=m.description)
            # a.b.c = v  →  a(b(c = v))
            for name in reversed(m.path[1:]):
                node = ModNode(sub={name: node}, span=m.span)
            head = m.path[0]
            tree = merge({head: node}, tree) if head not in tree else merge(tree, {head: node})
        return tree

    # -- instantiation
    def instantiate(self, entry: ClassEntry, path: tuple[str, ...], mods: ModTree,
                    depth: int = 0) -> Instance:
        if depth > 64:
            raise HessError(Diagnostic(entry.node.span if entry.node else Span(entry.name),
                                       f"components nest more than 64 deep in '{entry.name}'",
                                       ("does a model contain itself?",)))
        self._instances += 1
        if self._instances > MAX_INSTANCES:  # components of components …: exponential growth
            root = self._open[0] if self._open else entry.qname
            raise HessError(Diagnostic(self._root_span or Span(entry.name),
                                       f"'{'.'.join(root)}' has more than {MAX_INSTANCES} "
                                       "component instances",
                                       ("do components contain several components each, many "
                                        "levels deep?",)))
        self._open.append(entry.qname)
        try:
            return self._instantiate(entry, path, mods, depth)
        finally:
            self._open.pop()

    def _instantiate(self, entry: ClassEntry, path: tuple[str, ...], mods: ModTree,
                     depth: int) -> Instance:
        inst = Instance(path, entry)
        decls: list[tuple[ast.Declaration, ClassEntry]] = []
        inherited_mods: ModTree = {}
        self._collect(entry, inst, decls, (), lambda t: inherited_mods.update(
            merge(inherited_mods, t)))
        effective = merge(mods, inherited_mods)
        seen: dict[str, ast.Declaration] = {}
        for decl, scope in decls:
            if decl.name in seen:
                self.report(HessError(Diagnostic(
                    decl.span, f"'{decl.name}' is declared twice in '{entry.name}'",
                    (f"first declared at {seen[decl.name].span}",))))
                continue
            seen[decl.name] = decl
            node = effective.get(decl.name)
            if node is not None:
                node.used = True
            try:
                inst.elements[decl.name] = self._element(decl, scope, inst, node, depth)
            except HessError as err:
                self.report(err)
                inst.broken.add(decl.name)
        if entry.kind == "connector":
            for name, el in inst.elements.items():
                if isinstance(el, Instance) or (isinstance(el, ArraySlot) and el.items and
                                                isinstance(el.items[0], Instance)):
                    self.report(HessError(Diagnostic(
                        seen[name].span, f"connector '{entry.name}' holds a component "
                                         f"'{name}'; a connector holds variables only",
                        ("nested connectors are not supported: declare the variables "
                         "themselves",))))
            potential, flow = connections.variables(inst)
            if len(potential) != len(flow):
                self.report(HessError(Diagnostic(
                    entry.node.span, f"connector '{entry.name}' is unbalanced: {len(flow)} flow "
                                     f"and {len(potential)} potential variables",
                    ("Modelica needs as many flow as potential variables, e.g. a Pin with "
                     "Voltage v and flow Current i",))))
        for name, node in effective.items():
            if not node.used and name not in inst.elements:
                self.report(HessError(Diagnostic(
                    node.span or Span(entry.name),
                    f"'{entry.name}' has no element '{name}' to modify",
                    (did_you_mean(name, list(seen)),))))
        return inst

    def _collect(self, entry: ClassEntry, inst: Instance, decls, chain, add_mods) -> None:
        """Gather declarations and equations of ``entry`` and its bases (extends flattened)."""
        node = entry.node
        if node is None or node.kind == "package":
            raise HessError(Diagnostic(node.span if node else Span(entry.name),
                                       f"'{entry.name}' is a package, not a model"))
        if entry.qname in chain:
            cycle = " -> ".join(".".join(q) for q in (*chain, entry.qname))
            raise HessError(Diagnostic(node.span, f"extends cycle: {cycle}",
                                       ("a class cannot extend itself, directly or indirectly",)))
        if len(chain) >= 64:  # each level recurses: a long chain would hit the recursion limit
            raise HessError(Diagnostic(node.span, f"classes extend each other more than 64 deep"
                                                  f" above '{entry.name}'"))
        inst.bases.append(entry)
        for ext in node.extends:
            try:
                base = self.lib.resolve(entry, ext.base, ext.span)
                if not isinstance(base, ClassEntry):
                    raise HessError(Diagnostic(ext.span, f"cannot extend builtin type "
                                                         f"'{base.name}' in a model"))
                # modifiers of this extends clause win over those deeper in the chain
                own = self.mod_tree(ext.mods, inst, entry)
                inner: ModTree = {}
                self._collect(base, inst, decls, (*chain, entry.qname),
                              lambda t, inner=inner: inner.update(merge(inner, t)))
                add_mods(merge(own, inner))
            except HessError as err:
                self.report(err)
        decls.extend((d, entry) for d in node.declarations)
        inst.equations.extend((e, entry) for e in node.equations)
        inst.initial.extend((e, entry) for e in node.initial_equations)
        inst.objectives.extend((o, entry) for o in node.objectives)

    def _element(self, decl: ast.Declaration, scope: ClassEntry, owner: Instance,
                 node: ModNode | None, depth: int):
        own_mods = self.mod_tree(decl.mods, owner, scope)
        outer_sub = node.sub if node else {}
        mods = merge(outer_sub, own_mods)
        binding = node.value if node and node.value else (
            Bound(decl.value, owner, scope) if decl.value is not None else None)
        declared = self.lib.resolve(scope, decl.type_name,
                                    decl.type_span if decl.type_span.line else decl.span)
        if not owner.path:
            self._top_spans[decl.name] = decl.span
        if decl.constraint is not None and "replaceable" not in decl.prefixes:
            raise HessError(Diagnostic(decl.constraint_span, "constrainedby belongs to a "
                                                             "replaceable declaration",
                                       (f"write 'replaceable {'.'.join(decl.type_name)} "
                                        f"{decl.name} constrainedby …'",)))
        component = isinstance(declared, ClassEntry) and declared.kind != "type"
        if decl.constraint is not None and not component:
            raise HessError(Diagnostic(decl.constraint_span, "constrainedby applies to "
                                                             "components of a model class, "
                                                             f"not to a {declared.name}"))
        if not decl.subscripts:
            return self._one(decl, decl.name, scope, owner, declared, node, mods, binding,
                             depth, component)
        if owner.entry.kind == "function" and not component and binding is None and any(
                isinstance(sub, ast.Colon) for sub in decl.subscripts):
            # `input Real x[:]`: any size; one element stands for the declared type
            return ArraySlot(decl, None, [self._one(decl, decl.name, scope, owner, declared,
                                                    node, mods, None, depth, False)])
        shape = self._shape(decl, owner, scope, None if component else binding)
        items = []
        for k, index in enumerate(arrays.indices(shape)):
            item_binding = binding
            if binding is not None and not component:
                item_binding = Bound(ElementOf(binding.expr, k, shape, True, decl.name,
                                               span=binding.expr.span),
                                     binding.instance, binding.scope)
            items.append(self._one(decl, arrays.label(decl.name, index), scope, owner,
                                   declared, node, _element_mods(mods, k, shape, decl.name),
                                   item_binding, depth, component))
        return ArraySlot(decl, shape, items)

    def _one(self, decl, label: str, scope, owner, declared, node, mods, binding, depth,
             component: bool):
        if component:
            return self._component(decl, label, scope, owner, declared, node, mods, binding,
                                   depth)
        slot = self._variable(decl, scope, owner, declared, mods, binding)
        slot.label = label
        return slot

    def _shape(self, decl: ast.Declaration, owner: Instance, scope: ClassEntry,
               binding: Bound | None) -> tuple[int, ...]:
        """The sizes of an array declaration: parameters known when the model is built, or
        `:` for the size of the value."""
        shape = []
        for dim, sub in enumerate(decl.subscripts):
            if isinstance(sub, ast.Colon):
                if binding is None:
                    raise HessError(Diagnostic(sub.span, f"'{decl.name}' has a size ':' but "
                                                         "no value to take it from",
                                               (f"give the size, e.g. {decl.name}[3]",)))
                value_shape = self.value_shape(binding.expr, binding.instance, binding.scope)
                if dim >= len(value_shape):
                    raise HessError(Diagnostic(binding.expr.span, f"the value of "
                                                                  f"'{decl.name}' has "
                                                                  f"{len(value_shape)} "
                                                                  "dimensions, fewer than "
                                                                  "its declaration"))
                shape.append(value_shape[dim])
                continue
            n = self.structural_value(sub, owner, scope, {}, "the size of an array")
            if n != int(n) or n < 0:
                raise HessError(Diagnostic(sub.span, f"the size of '{decl.name}' must be a "
                                                     f"whole number >= 0, found {n:g}"))
            shape.append(int(n))
        arrays.check_size(tuple(shape), decl.span, f"'{decl.name}'")
        return tuple(shape)

    def value_shape(self, e: ast.Expr, inst: Instance, scope: ClassEntry) -> tuple[int, ...]:
        """The shape of an array value, known before names are resolved: a literal, a range,
        or another array."""
        if isinstance(e, ast.SetLit):
            if not e.items:
                return (0,)
            inner = self.value_shape(e.items[0], inst, scope) if isinstance(
                e.items[0], (ast.SetLit, ast.Range)) else ()
            return (len(e.items), *inner)
        if isinstance(e, ast.Range):
            return (len(self.range_of(e, inst, scope, {})),)
        if isinstance(e, ast.Call) and e.func == ("readColumn",):
            return (len(self.read_column(e)),)
        if isinstance(e, (ast.Binary, ast.Unary)):  # an array scaled: readColumn(…)*(1 [V])
            for part in (getattr(e, "left", None), getattr(e, "right", None),
                         getattr(e, "operand", None)):
                if part is not None:
                    try:
                        return self.value_shape(part, inst, scope)
                    except HessError:
                        continue
        if isinstance(e, ast.Call) and e.func in (("fill",), ("zeros",), ("ones",)):
            sizes = e.args[1:] if e.func == ("fill",) else e.args
            return tuple(int(self.structural_value(a, inst, scope, {}, "a size")) for a in sizes)
        if isinstance(e, ast.Ref):
            el = self._element_at(e, inst, scope, {})
            if isinstance(el, ArraySlot):
                return el.shape
        raise HessError(Diagnostic(e.span, "the size of this value is not known when the "
                                           "model is built",
                                   ("write the size in the declaration, e.g. v[3]",)))

    def range_of(self, e: ast.Range, inst: Instance, scope: ClassEntry, loop) -> list[float]:
        what = "a range"
        start = self.structural_value(e.start, inst, scope, loop, what)
        step = 1.0 if e.step is None else self.structural_value(e.step, inst, scope, loop, what)
        stop = self.structural_value(e.stop, inst, scope, loop, what)
        return arrays.range_values(start, step, stop, e.span)

    def _element_at(self, e: ast.Ref, inst: Instance, scope: ClassEntry, loop):
        """The element a reference names (a VarSlot, Instance or ArraySlot), subscripts
        applied; for sizes and indices, before the flat model exists."""
        cur = inst
        subs = e.subscripts or ((),) * len(e.name)
        el = None
        for i, part in enumerate(e.name):
            if not isinstance(cur, Instance):
                raise HessError(Diagnostic(e.span, f"'{'.'.join(e.name[:i])}' is not a "
                                                   "component"))
            el = cur.elements.get(part)
            if el is None:
                if part in cur.broken:
                    raise HessError([])
                raise HessError(Diagnostic(e.span, f"unknown name '{'.'.join(e.name[:i + 1])}'",
                                           (did_you_mean(part, list(cur.elements)) or
                                            "a size can use the parameters declared before it",
                                            )))
            if subs[i]:
                if not isinstance(el, ArraySlot):
                    raise HessError(Diagnostic(e.span, f"'{part}' is not an array"))
                picks = self.picks(el, subs[i], e, inst, scope, loop)
                if None in picks:
                    raise HessError(Diagnostic(e.span, "':' selects several elements; one "
                                                       "is needed here"))
                el = arrays.select(el.items, el.shape, picks)[0][0]
            cur = el
        return el

    def picks(self, el: ArraySlot, subs, e: ast.Ref, inst, scope, loop) -> list[int | None]:
        """0-based indices (None for `:`) of subscripts, each checked against its size."""
        if len(subs) != len(el.shape):
            raise HessError(Diagnostic(e.span, f"'{el.decl.name}' has {len(el.shape)} "
                                               f"dimension{'s' if len(el.shape) != 1 else ''}, "
                                               f"found {len(subs)} subscripts"))
        out: list[int | None] = []
        for sub, n in zip(subs, el.shape, strict=True):
            if isinstance(sub, ast.Colon):
                out.append(None)
                continue
            k = self.structural_value(sub, inst, scope, loop, "an index")
            if k != int(k):
                raise HessError(Diagnostic(sub.span, f"an index must be a whole number, "
                                                     f"found {k:g}"))
            if not 1 <= k <= n:
                raise HessError(Diagnostic(sub.span, f"index {int(k)} is out of range 1..{n} "
                                                     f"of '{el.decl.name}'"))
            out.append(int(k) - 1)
        return out

    def structural_value(self, e: ast.Expr, inst: Instance, scope: ClassEntry, loop,
                         what: str, guard: tuple = ()) -> float:
        """The number a size, an index or a for range stands for, known when the model is
        built: literals, for-loop iterators and parameters with values (those parameters
        cannot be swept, see check_value_sweeps)."""
        def again(x, i=inst, s=scope, g=guard):
            return self.structural_value(x, i, s, loop, what, g)

        if isinstance(e, ast.Num):
            if e.unit is None:
                return e.value
            info = units.unit(e.unit, e.span)
            if info.dims != units.DIMENSIONLESS:
                raise HessError(Diagnostic(e.span, f"{what} is a count, without a unit"))
            return e.value * info.factor
        if isinstance(e, ast.Unary) and e.op in "+-":
            return -again(e.operand) if e.op == "-" else again(e.operand)
        if isinstance(e, ast.Binary) and e.op in ("+", "-", "*", "/", "^"):
            a, b = again(e.left), again(e.right)
            if e.op == "/" and b == 0:
                raise HessError(Diagnostic(e.span, f"{what} divides by zero"))
            return {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else 0.0,
                    "^": a ** b if a > 0 or b == int(b) else math.nan}[e.op]
        if isinstance(e, ast.Call) and len(e.func) == 1 and e.func[0] in (
                "ceil", "floor", "abs", "min", "max", "size") and not e.kwargs:
            name = e.func[0]
            if name == "size" and e.args and isinstance(e.args[0], ast.Ref):
                el = self._element_at(e.args[0], inst, scope, loop)
                if not isinstance(el, ArraySlot):
                    raise HessError(Diagnostic(e.args[0].span, "size() takes an array"))
                dim = int(again(e.args[1])) if len(e.args) == 2 else 1
                if not 1 <= dim <= len(el.shape):
                    raise HessError(Diagnostic(e.span, f"'{el.decl.name}' has no dimension "
                                                       f"{dim}"))
                return float(el.shape[dim - 1])
            values = [again(a) for a in e.args]
            if name in ("min", "max") and len(values) == 2:
                return min(values) if name == "min" else max(values)
            if len(values) == 1 and name != "size":
                x = values[0]
                return float({"ceil": math.ceil, "floor": math.floor, "abs": abs,
                              "min": float, "max": float}[name](x))
        if isinstance(e, ast.Ref):
            if len(e.name) == 1 and not e.subscripts and e.name[0] in loop:
                return float(loop[e.name[0]])
            el = self._element_at(e, inst, scope, loop)
            if not isinstance(el, VarSlot):
                raise HessError(Diagnostic(e.span, f"{what} must be a number; "
                                                   f"'{printer.expr(e)}' is not a scalar"))
            return self._slot_value(el, e, what, guard)
        if isinstance(e, ElementOf):
            if isinstance(e.array, ast.Call) and e.array.func == ("readColumn",):
                return self.read_column(e.array)[e.position]
            if isinstance(e.array, (ast.SetLit, ast.Range)):
                values = self.structural_array(e.array, inst, scope, loop, what)
                return values[e.position]
            if isinstance(e.array, ast.Ref):
                el = self._element_at(e.array, inst, scope, loop)
                if isinstance(el, ArraySlot) and isinstance(el.items[e.position], VarSlot):
                    return self._slot_value(el.items[e.position], e.array, what, guard)
            return again(e.array)
        raise HessError(Diagnostic(e.span, f"{what} must be a number known when the model is "
                                           f"built, found '{printer.expr(e)}'"))

    def _slot_value(self, el: VarSlot, e: ast.Expr, what: str, guard: tuple) -> float:
        """A parameter's value as a size or index (it cannot be swept from then on)."""
        if el.decl.variability not in ("parameter", "constant") or el.binding is None:
            state = (f"is a {el.decl.variability}" if el.decl.variability not in
                     ("parameter", "constant") else "has no value")
            raise HessError(Diagnostic(e.span, f"{what} must be known when the model is built, "
                                               f"but '{el.label or el.decl.name}' {state}",
                                       ("use a parameter with a value",)))
        if id(el) in guard:
            raise HessError(Diagnostic(e.span, f"'{el.label or el.decl.name}' is defined in "
                                               "terms of itself"))
        self.structural.add(id(el))
        b = el.binding
        return self.structural_value(b.expr, b.instance, b.scope, {}, what, (*guard, id(el)))

    def structural_array(self, e: ast.Expr, inst: Instance, scope: ClassEntry, loop,
                         what: str) -> list[float]:
        """The numbers of a literal, range or parameter array (a for range), row-major."""
        if isinstance(e, ast.Range):
            return self.range_of(e, inst, scope, loop)
        if isinstance(e, ast.SetLit):
            out = []
            for item in e.items:
                if isinstance(item, ast.SetLit):
                    out.extend(self.structural_array(item, inst, scope, loop, what))
                else:
                    out.append(self.structural_value(item, inst, scope, loop, what))
            return out
        if isinstance(e, ast.Ref):
            el = self._element_at(e, inst, scope, loop)
            if isinstance(el, ArraySlot) and all(isinstance(x, VarSlot) for x in el.items):
                return [self._slot_value(x, e, what, ()) for x in el.items]
        raise HessError(Diagnostic(e.span, f"{what} must be a range like 1:n or an array of "
                                           "numbers known when the model is built"))

    def _component(self, decl: ast.Declaration, label: str, scope: ClassEntry,
                   owner: Instance, declared: ClassEntry, node: ModNode | None, mods: ModTree,
                   binding, depth: int) -> Instance:
        """A component; a replaceable one may get another class that fits its constraint."""
        constraint = declared
        if decl.constraint is not None:
            constraint = self.lib.resolve(scope, decl.constraint, decl.constraint_span)
            if not isinstance(constraint, ClassEntry) or constraint.kind in ("type", "package"):
                raise HessError(Diagnostic(decl.constraint_span,
                                           f"constrainedby needs a model class, found "
                                           f"'{'.'.join(decl.constraint)}'"))
            # Modelica: the constraint's modifiers apply to the component too
            mods = merge(mods, self.mod_tree(decl.constraint_mods, owner, scope))
        redeclared = node.redeclare if node else None
        if redeclared is None and binding is not None:
            redeclared = self._class_value(binding)
        where = node.span if node and node.span else decl.span
        cls = declared
        if redeclared is not None:
            new_cls, new_mods = redeclared
            if "replaceable" not in decl.prefixes:
                raise HessError(Diagnostic(
                    where, f"'{decl.name}' is not replaceable, so its class cannot be changed",
                    (f"declare it 'replaceable {'.'.join(decl.type_name)} {decl.name}'",)))
            if new_cls.kind in ("type", "package"):
                raise HessError(Diagnostic(where, f"'{new_cls.name}' is a {new_cls.kind}; "
                                                  f"'{decl.name}' needs a model class"))
            if new_cls.node.partial and not self._root_partial:
                raise HessError(Diagnostic(where, f"'{new_cls.name}' is partial and cannot "
                                                  f"replace '{decl.name}'",
                                           ("use one of its subclasses",)))
            cls, mods = new_cls, merge(new_mods, mods)
        elif cls.node is not None and cls.node.partial and "replaceable" not in decl.prefixes:
            raise HessError(Diagnostic(decl.type_span if decl.type_span.line else decl.span,
                                       f"'{cls.name}' is partial and cannot be instantiated",
                                       ("use one of its subclasses",)))
        elif cls.node is not None and cls.node.partial:
            self._unreplaced.append((owner.path + (label,), cls, constraint, decl))
        if cls.kind == "function":
            raise HessError(Diagnostic(where, f"'{cls.name}' is a function; call it, e.g. "
                                              f"{cls.qname[-1]}(…)"))
        if redeclared is not None and cls.qname in self._open:  # blame the replacement
            raise HessError(Diagnostic(
                where, f"'{cls.name}' cannot replace '{decl.name}': a '{cls.name}' would "
                       "contain itself", (f"'{decl.name}' needs a class that fits "
                                          f"'{constraint.name}'",)))
        if cls.qname in self._open:
            raise HessError(Diagnostic(
                decl.span, f"'{decl.name}' is a '{cls.name}' inside a '{cls.name}': a model "
                           "cannot contain itself, directly or through its components"))
        inst = self.instantiate(cls, owner.path + (label,), mods, depth + 1)
        if "replaceable" in decl.prefixes:
            if cls is not constraint and not self.lib.is_subclass(cls, constraint):
                if constraint.qname in self._open:
                    raise HessError(Diagnostic(
                        decl.constraint_span, f"'{decl.name}' is constrained by "
                                              f"'{constraint.name}', which contains it",
                        ("a constraining class cannot contain the component it constrains",)))
                self._check_fits(inst, constraint, decl, redeclared is not None, where, depth)
            inst.interface = constraint
            inst.interface_names = frozenset(self._interface(constraint))
        return inst

    def _interface(self, entry: ClassEntry) -> dict[str, ast.Declaration]:
        """The elements a class declares, its bases' included (what a constraint requires)."""
        found: dict[str, ast.Declaration] = {}
        stack, seen = [entry], set()
        while stack:
            e = stack.pop()
            if e.qname in seen or e.node is None:
                continue
            seen.add(e.qname)
            for d in e.node.declarations:
                found.setdefault(d.name, d)
            for ext in e.node.extends:
                try:
                    base = self.lib.resolve(e, ext.base, ext.span)
                except HessError:
                    continue  # reported where the class itself is instantiated
                if isinstance(base, ClassEntry):
                    stack.append(base)
        return found

    def _check_fits(self, inst: Instance, constraint: ClassEntry, decl: ast.Declaration,
                    replaced: bool, where: Span, depth: int) -> None:
        """Modelica's plug compatibility: a class that does not extend the constraining class
        must still have each of its elements, of the same kind, variability and unit."""
        shadow = self.instantiate(constraint, inst.path, {}, depth + 1)
        problems = []
        for name, want in shadow.elements.items():
            got = inst.elements.get(name)
            if got is None:
                problems.append(f"it has no '{name}'")
            elif isinstance(want, Instance) != isinstance(got, Instance):
                kinds = ("variable", "component")
                problems.append(f"'{name}' is a {kinds[isinstance(got, Instance)]} in it, "
                                f"not a {kinds[isinstance(want, Instance)]}")
            elif isinstance(want, VarSlot):
                for what, a, b in (("variability", want.decl.variability, got.decl.variability),
                                   ("type", want.base_type, got.base_type),
                                   ("flow prefix", "flow" in want.decl.prefixes,
                                    "flow" in got.decl.prefixes)):
                    if a != b:
                        problems.append(f"'{name}' has {what} {b}, not {a}")
                if want.dims is not None and got.dims is not None and want.dims != got.dims:
                    problems.append(f"'{name}' has unit {units.describe(got.dims)}, not "
                                    f"{units.describe(want.dims)}")
        if problems:
            verb = "cannot replace" if replaced else "does not fit the constraint of"
            raise HessError(Diagnostic(
                where, f"'{inst.entry.name}' does not extend '{constraint.name}' and {verb} "
                       f"'{decl.name}': "
                       f"{'; '.join(problems[:6])}{' …' if len(problems) > 6 else ''}",
                (f"'{decl.name}' is constrained by '{constraint.name}' "
                 f"(declared at {decl.span}); extend it, or declare the missing elements",)))

    def _class_value(self, bound: Bound) -> tuple[ClassEntry, ModTree] | None:
        expr = bound.expr
        if isinstance(expr, ElementOf):  # an element of a component array: {A, B} or one class
            many = isinstance(expr.array, ast.SetLit) and len(expr.array.items) == \
                arrays.size(expr.shape)
            expr = expr.array.items[expr.position] if many else expr.array
        if isinstance(expr, ast.Ref):
            target = self.lib.resolve(bound.scope, expr.name, expr.span)
            return (target, {}) if isinstance(target, ClassEntry) else None
        if isinstance(expr, ast.Call) and not expr.args:
            target = self.lib.resolve(bound.scope, expr.func, expr.span)
            if isinstance(target, ClassEntry):
                mods = tuple(ast.Modification((k,), v, span=v.span) for k, v in expr.kwargs)
                return target, self.mod_tree(mods, bound.instance, bound.scope)
        raise HessError(Diagnostic(expr.span, "a component is set to a class, like "
                                              "'Cells.NCA_M35A' or 'Cycles.WLTC3b(repeat = 5)'"))

    def _variable(self, decl, scope, owner, declared, mods: ModTree, binding) -> VarSlot:
        unit_text, base_type = "", None
        type_cls = declared
        chain_guard = 0
        type_mods: ModTree = {}
        while isinstance(type_cls, ClassEntry):
            if type_cls.kind != "type":
                raise HessError(Diagnostic(decl.span, f"'{type_cls.name}' is a {type_cls.kind}"))
            type_mods = merge(type_mods, self.mod_tree(type_cls.node.type_mods, owner, type_cls))
            type_cls = self.lib.resolve(type_cls.parent, type_cls.node.type_base,
                                        type_cls.node.span, type_cls.file)
            chain_guard += 1
            if chain_guard > 32:
                raise HessError(Diagnostic(decl.span, "type definitions form a cycle or nest "
                                                      "more than 32 deep"))
        base_type = type_cls.name
        mods = merge(mods, type_mods)
        attrs: dict[str, Bound] = {}
        notes: dict[str, str] = {}
        for name, node in mods.items():
            if name not in ATTRIBUTES:
                raise HessError(Diagnostic(node.span or decl.span,
                                           f"'{name}' is not an attribute of a {base_type}",
                                           (did_you_mean(name, ATTRIBUTES) or
                                            "attributes are " + ", ".join(ATTRIBUTES),)))
            node.used = True
            if node.value is not None:
                attrs[name] = node.value
                if node.description:
                    notes[name] = node.description
        unit_span = decl.span
        if "unit" in attrs:
            u = attrs.pop("unit").expr
            if not isinstance(u, ast.Str):
                raise HessError(Diagnostic(u.span, "unit must be a string like \"V\""))
            unit_text = u.value
            unit_span = u.span if u.span.line else decl.span
        dims: units.Dims | None
        if base_type in ("Real", "Integer"):
            dims = units.unit(unit_text, unit_span).dims if unit_text else units.DIMENSIONLESS
        else:
            dims = None
        return VarSlot(decl, owner, scope, base_type, unit_text, dims, binding, attrs,
                       notes=notes)

    # -- flattening
    def flatten(self, entry: ClassEntry, mods: ModTree | None = None,
                check_values: bool = True) -> FlatModel:
        self._instances = 0
        self._root_span = entry.node.span if entry.node else None
        self._root_partial = bool(entry.node and entry.node.partial)
        self._unreplaced, self._top_spans = [], {}
        self.structural = set()
        self._connectors: list[Instance] = []
        root = self.instantiate(entry, (), mods or {})
        flat = FlatModel(entry.name, entry.kind, partial=bool(entry.node and entry.node.partial),
                         span=entry.node.span if entry.node else None)
        slots: list[VarSlot] = []
        self._gather(root, flat, slots)
        resolver = Resolver(self, flat)
        for slot in slots:
            resolver.finish_variable(slot)
            v = slot.flat
            if not v.is_parameter and v.value is not None and v.dims is not None:
                # `Real x = 2*y;`, `m(tau = tau)`: a declaration equation, as in Modelica
                flat.equations.append(FlatEquation(ast.Ref((v.name,), span=v.value.span),
                                                   v.value, slot.binding.expr.span, v.owner,
                                                   "declaration equation"))
                v.value = None
        self._collect_equations(root, flat, resolver)
        objectives.collect(root, flat, resolver, self.report)
        links, flat.boundary_flows = connections.equations(self._connectors, resolver.connections)
        flat.equations.extend(links)
        self._apply_initial_equations(flat)
        flat.structural = {s.flat.name for s in slots if id(s) in self.structural}
        flat.structural |= resolver.fixed
        if check_values and not flat.partial:
            partial = [path for path, *_ in self._unreplaced]
            for unreplaced in self._unreplaced:
                self.report(HessError(self._unreplaced_diagnostic(*unreplaced)))
            for v in flat.variables.values():
                if any(v.owner[:len(p)] == p for p in partial):
                    continue  # follows from the partial class, reported once above
                if v.is_parameter and v.value is None and v.name not in resolver.failed:
                    hint = "give it a default in its declaration or set it with a modifier"
                    if v.owner:  # name the modifier to write where the component is declared
                        rest = ".".join(v.name.split(".")[1:])
                        hint = f"set it with a modifier, e.g. {v.owner[0]}({rest} = …)"
                    self.report(HessError(Diagnostic(
                        v.span, f"parameter '{v.name}' has no value", (hint,))))
        self.fail_if_errors()
        return flat

    def read_column(self, e: ast.Call) -> list[float]:
        """`readColumn("ocv.csv", "soc")`: a column of a CSV file next to the .hess file."""
        if len(e.args) != 2 or not all(isinstance(a, ast.Str) for a in e.args) or e.kwargs:
            raise HessError(Diagnostic(e.span, "readColumn() takes a file name and a column "
                                               "name, both strings",
                                       ('e.g. readColumn("data/ocv.csv", "soc")',)))
        path = (Path(e.span.path).parent / e.args[0].value).resolve()
        cache = self.__dict__.setdefault("_columns", {})
        key = (path, e.args[1].value)
        if key not in cache:
            cache[key] = tables.read_column(path, e.args[1].value, e.args[0].span)
        return cache[key]

    def columns_read(self) -> list[Path]:
        """The CSV files read so far (what a cached model depends on besides the library)."""
        return sorted({path for path, _ in self.__dict__.get("_columns", {})})

    def function(self, entry: ClassEntry) -> Instance:
        """A function class as an instance: its variables with their types (cached)."""
        cache = self.__dict__.setdefault("_functions", {})
        if entry.qname not in cache:
            cache[entry.qname] = self.instantiate(entry, (entry.qname[-1],), {})
        return cache[entry.qname]

    def function_body(self, entry: ClassEntry) -> list[ast.Assign]:
        """The algorithm, or an equation section of explicit `output = expression`."""
        body = list(entry.node.algorithm)
        for eq in entry.node.equations:
            if not isinstance(eq, ast.Equation) or not isinstance(eq.lhs, ast.Ref):
                raise HessError(Diagnostic(eq.span, "a function's equation sets one variable: "
                                                    "'y = expression'",
                                           ("or write an algorithm: y := expression;",)))
            body.append(ast.Assign(eq.lhs, eq.rhs, eq.description, span=eq.span))
        if entry.node.initial_equations:
            raise HessError(Diagnostic(entry.node.initial_equations[0].span,
                                       "a function has no initial equations"))
        return body

    def check_function(self, entry: ClassEntry) -> tuple[int, int]:
        """(inputs, outputs) of a function whose body resolves with every input given."""
        fn = self.function(entry)
        self.fail_if_errors()
        inputs = [n for n, el in fn.elements.items() if "input" in el.decl.prefixes]
        flat = FlatModel(entry.name, "function")
        args = []
        for n in inputs:
            el = fn.elements[n]
            if isinstance(el, ArraySlot):
                shape = el.shape or (2,) * len(el.decl.subscripts)
                args.append(ast.Call(("fill",), (ast.Ref((n,), span=el.decl.span),
                                                 *(ast.Num(float(k), str(k)) for k in shape)),
                                     span=el.decl.span))
            else:
                args.append(ast.Ref((n,), span=el.decl.span))
            item = el.items[0] if isinstance(el, ArraySlot) else el
            flat.variables[n] = FlatVar(n, "input", item.base_type, item.dims, item.unit_text,
                                        (), item.decl.span)
        probe = Instance((), entry)
        for n in inputs:  # the probe's own inputs stand for the arguments
            item = fn.elements[n].items[0] if isinstance(fn.elements[n], ArraySlot) \
                else fn.elements[n]
            probe.elements[n] = VarSlot(item.decl, probe, entry, item.base_type, item.unit_text,
                                        item.dims, None, {}, flat=flat.variables[n])
        probe.entry = ClassEntry(entry.qname + ("<call>",), ast.ClassDef("model", "call"),
                                 entry.file, entry)
        call = ast.Call(entry.qname, tuple(args), span=entry.node.span)
        Resolver(self, flat).expr(call, probe, entry)
        outputs = [n for n, el in fn.elements.items() if "output" in el.decl.prefixes]
        return len(inputs), len(outputs)

    def _apply_initial_equations(self, flat: FlatModel) -> None:
        """`initial equation x = e;` with x a state and e of parameters is x's start value
        (the solvers start every state from its start value); any other initial equation is
        refused at its line rather than ignored."""
        first: dict[str, Span] = {}
        for eq in flat.initial_equations:
            state, value = None, None
            for a, b in ((eq.lhs, eq.rhs), (eq.rhs, eq.lhs)):
                if isinstance(a, ast.Ref) and flat.variables[a.name[0]].is_state:
                    state, value = flat.variables[a.name[0]], b
                    break
            if state is None:
                owner = ".".join(eq.owner)
                states = [v.name for v in flat.states() if v.owner == eq.owner]
                self.report(HessError(Diagnostic(
                    eq.span, "an initial equation gives a state its value: 'x = …' with x a "
                             "variable under der()",
                    (f"the states of '{owner or flat.name}': {', '.join(states)}" if states
                     else f"'{owner or flat.name}' has no states",))))
                continue
            others = sorted(r for r in references(value) if not flat.variables[r].is_parameter)
            if others:
                self.report(HessError(Diagnostic(
                    eq.span, f"the initial value of '{state.name}' may use parameters only, "
                             f"not '{others[0]}'")))
                continue
            if state.name in first:
                self.report(HessError(Diagnostic(
                    eq.span, f"'{state.name}' has two initial equations",
                    (f"the first is at {first[state.name]}",))))
                continue
            first[state.name] = eq.span
            state.start = value

    def _unreplaced_diagnostic(self, path: tuple[str, ...], cls: ClassEntry,
                               constraint: ClassEntry, decl: ast.Declaration) -> Diagnostic:
        """A replaceable component still at its partial class: the user's declaration of the
        outermost component is where a modifier must replace it; the library line is a note."""
        full, rest = ".".join(path), ".".join(path[1:])
        fits = self._concrete_subclasses(cls, constraint)
        example = f"{path[0]}({rest} = {fits[0]})" if rest and fits else \
            f"{full} = {fits[0]}" if fits else f"a class that extends {cls.name}"
        hints = [f"replace it, e.g. {example}"]
        if len(fits) > 1:
            hints.append("classes that fit: " + ", ".join(fits))
        return Diagnostic(
            self._top_spans.get(path[0], decl.span),
            f"'{full}' is still the partial class '{cls.name}': replace it with a concrete "
            "class", tuple(hints),
            notes=(Note(decl.span, f"'{decl.name}' is declared 'replaceable "
                                   f"{'.'.join(decl.type_name)}' here"),))

    def _concrete_subclasses(self, cls: ClassEntry, constraint: ClassEntry) -> list[str]:
        """Non-partial classes in the package of ``cls`` that extend its ``constraint``
        (for a hint)."""
        package = cls.parent
        if package is None:
            return []
        fits = []
        for name in sorted(set(self.lib.child_names(package))):
            try:
                other = self.lib.child(package, name)
            except HessError:
                continue
            if other is not None and other.node is not None and not other.node.partial and \
                    other.kind == cls.kind and self.lib.is_subclass(other, constraint):
                fits.append(other.name)
        return fits

    def _gather(self, inst: Instance, flat: FlatModel, slots: list[VarSlot]) -> None:
        flat.components[".".join(inst.path)] = inst.entry.name
        flat.component_bases[".".join(inst.path)] = tuple(b.name for b in inst.bases)
        if inst.entry.kind == "connector":
            self._connectors.append(inst)
        for el in inst.elements.values():
            for item in el.items if isinstance(el, ArraySlot) else (el,):
                if isinstance(item, Instance):
                    self._gather(item, flat, slots)
                    continue
                full = ".".join(inst.path + (item.label or item.decl.name,))
                d = item.decl
                item.flat = FlatVar(full, d.variability, item.base_type, item.dims,
                                    item.unit_text, inst.path, d.span, d.description)
                flat.variables[full] = item.flat
                slots.append(item)

    def _collect_equations(self, inst: Instance, flat: FlatModel, resolver: Resolver) -> None:
        for items, target in ((inst.equations, flat.equations),
                              (inst.initial, flat.initial_equations)):
            resolver.initial = target is flat.initial_equations
            for eq, scope in items:
                try:
                    target.extend(resolver.equation(eq, inst, scope))
                except HessError as err:
                    self.report(err)
        for el in inst.elements.values():
            for item in el.items if isinstance(el, ArraySlot) else (el,):
                if isinstance(item, Instance):
                    self._collect_equations(item, flat, resolver)


class Resolver:
    """Resolves names and converts literals to SI while checking dimensions."""

    def __init__(self, elab: Elaborator, flat: FlatModel):
        self.elab = elab
        self.flat = flat
        self.failed: set[str] = set()  # variables whose binding failed (already reported)
        self._inlining: set[tuple] = set()  # package constants being inlined (cycle guard)
        self.loop: dict[str, float] = {}  # for-loop iterators in scope and their values
        self.connections: list[connections.Connection] = []
        self.initial = False  # resolving an initial equation section
        self.frames: list[dict[str, tuple]] = []  # the variables of the functions being inlined
        self.fixed: set[str] = set()  # parameters whose values are table points
        self._known_values: dict[str, float | None] = {}
        self._arrays_shape: tuple = ()
        self._calling: list[tuple[str, ...]] = []
        self._arrays: dict[tuple, tuple] = {}  # array values resolved once for their elements

    # -- variables
    def finish_variable(self, slot: VarSlot) -> None:
        v = slot.flat
        try:
            if slot.binding is not None:
                b = slot.binding
                if slot.base_type == "String":
                    if not isinstance(b.expr, ast.Str):
                        raise HessError(Diagnostic(b.expr.span, f"'{v.name}' is a String; "
                                                                "write a quoted string"))
                    v.value, v.value_file = b.expr, b.expr.span.path
                else:
                    v.value, dims = self._scalar(self.expr(b.expr, b.instance, b.scope), b, v,
                                                 "value")
                    self.require(dims, v, b.expr, "value")
            if "nominal" in slot.attrs:
                raise HessError(Diagnostic(slot.attrs["nominal"].expr.span,
                                           "'nominal' is not supported: the solver does not "
                                           "scale variables", ("remove it",)))
            if "fixed" in slot.attrs and not (isinstance(slot.attrs["fixed"].expr, ast.Bool)
                                              and slot.attrs["fixed"].expr.value):
                raise HessError(Diagnostic(slot.attrs["fixed"].expr.span,
                                           "only 'fixed = true' is supported: every state "
                                           "starts from its start value",
                                           ("remove it, or give the state an initial "
                                            "equation",)))
            for key in ("start", "min", "max"):
                if key in slot.attrs:
                    b = slot.attrs[key]
                    e, dims = self._scalar(self.expr(b.expr, b.instance, b.scope), b, v, key)
                    self.require(dims, v, b.expr, key)
                    setattr(v, key, e)
            v.limit_notes = {k: slot.notes[k] for k in ("min", "max") if k in slot.notes}
        except HessError as err:
            self.elab.report(err)
            self.failed.add(v.name)

    def _scalar(self, resolved, b: Bound, var: FlatVar, what: str):
        if isinstance(resolved[0], Arr):
            raise HessError(Diagnostic(b.expr.span, f"'{var.name}' is a scalar, but its {what} "
                                                    "is an array of size "
                                                    f"{arrays.shape_text(resolved[0].shape)}",
                                       ("declare it as an array, e.g. "
                                        f"{var.name.rsplit('.', 1)[-1]}[:]",)))
        return resolved

    def require(self, dims, var: FlatVar, expr: ast.Expr, what: str) -> None:
        if dims == ANY or var.dims is None:
            return
        if dims in (STRING, BOOLEAN):
            raise HessError(Diagnostic(expr.span, f"{what} of '{var.name}' must be a number"))
        if dims != var.dims:
            hints = []
            if isinstance(expr, ast.Num) and expr.unit is None:
                hints.append(f"write {expr.text} [{var.unit or '…'}]")
            raise HessError(Diagnostic(
                expr.span,
                f"{what} of '{var.name}' has unit {units.describe(dims)}, "
                f"but '{var.name}' is declared in {var.unit or '1'} "
                f"({units.describe(var.dims)})", tuple(hints)))

    # -- equations
    def equation(self, eq, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        if isinstance(eq, ast.Assert):
            self._assertion(eq, inst, scope)
            return []
        if isinstance(eq, ast.Connect):
            return self.connect(eq, inst, scope)
        if isinstance(eq, ast.For):
            return self._for(eq, inst, scope)
        lhs, dl = self.expr(eq.lhs, inst, scope)
        rhs, dr = self.expr(eq.rhs, inst, scope)
        if isinstance(lhs, Arr) or isinstance(rhs, Arr):
            shapes = [arrays.shape_text(x.shape) if isinstance(x, Arr) else "a scalar"
                      for x in (lhs, rhs)]
            if shapes[0] != shapes[1]:
                raise HessError(Diagnostic(eq.span, f"size mismatch: the left side is "
                                                    f"{shapes[0]}, the right side {shapes[1]}"))
            self._unit_consistent(eq, dl, dr)
            return [FlatEquation(a, b, eq.span, inst.path, eq.description)
                    for a, b in zip(lhs.items, rhs.items, strict=True)]
        self._unit_consistent(eq, dl, dr)
        return [FlatEquation(lhs, rhs, eq.span, inst.path, eq.description)]

    def _assertion(self, eq: ast.Assert, inst: Instance, scope: ClassEntry) -> None:
        """assert(condition, message) on parameters: kept for the design points (see
        evaluate.assertion_failures); one on variables is refused, not ignored."""
        condition, dims = self.expr(eq.condition, inst, scope)
        if dims != BOOLEAN:
            raise HessError(Diagnostic(eq.condition.span, "the first argument of assert() is a "
                                                          "condition, e.g. V_max > V_min"))
        others = sorted(r for r in references(condition)
                        if r in self.flat.variables and not self.flat.variables[r].is_parameter)
        if others:
            raise HessError(Diagnostic(
                eq.condition.span, f"assert() on '{others[0]}', which is a "
                                   f"{self.flat.variables[others[0]].variability}: only rules "
                                   "on parameters are checked",
                ("limit a variable with min/max in its declaration instead",)))
        self.flat.assertions.append(FlatAssert(condition, eq.message, eq.span, inst.path))

    def _for(self, eq: ast.For, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        """The equations once per value of the iterator (which hides a name of the model)."""
        values = self.elab.structural_array(eq.range, inst, scope, self.loop,
                                            "the range of a for loop")
        out: list[FlatEquation] = []
        outer = self.loop.get(eq.iterator)
        try:
            for v in values:
                self.loop[eq.iterator] = v
                for inner in eq.equations:
                    out.extend(self.equation(inner, inst, scope))
                if len(out) > arrays.MAX_ELEMENTS:
                    raise HessError(Diagnostic(eq.span, "the for loop makes more than "
                                                        f"{arrays.MAX_ELEMENTS} equations"))
        finally:
            if outer is None:
                self.loop.pop(eq.iterator, None)
            else:
                self.loop[eq.iterator] = outer
        return out

    def _unit_consistent(self, eq, dl, dr) -> None:
        if dl not in (ANY,) and dr not in (ANY,) and dl != dr:
            raise HessError(Diagnostic(
                eq.span, "equation is not unit-consistent: left side has unit "
                         f"{units.describe(dl) if dl not in (STRING, BOOLEAN) else dl}, "
                         f"right side has unit "
                         f"{units.describe(dr) if dr not in (STRING, BOOLEAN) else dr}"))

    def connect(self, eq: ast.Connect, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        """connect(a, b) joins two connection sets; their equations are made once all
        connects are known (connections.equations)."""
        if self.initial:
            raise HessError(Diagnostic(eq.span, "connect() belongs in an equation section, not "
                                                "an initial equation section"))
        a = self._lookup_instance(eq.a, inst, scope)
        b = self._lookup_instance(eq.b, inst, scope)
        for ref, c in ((eq.a, a), (eq.b, b)):
            if c.entry.kind != "connector":
                raise HessError(Diagnostic(ref.span, "connect() joins two connectors",
                                           (f"'{printer.expr(ref)}' is a {c.entry.kind}",)))
        if a is b:
            raise HessError(Diagnostic(eq.span, f"'{printer.expr(eq.a)}' is connected to "
                                                "itself"))
        (pa, fa), (pb, fb) = connections.variables(a), connections.variables(b)
        for what, xs, ys in (("potential", pa, pb), ("flow", fa, fb)):
            names_a, names_b = [x.label or x.decl.name for x in xs], \
                [y.label or y.decl.name for y in ys]
            if names_a != names_b:
                raise HessError(Diagnostic(eq.span, f"connectors differ: {what} variables "
                                                    f"{names_a} of '{printer.expr(eq.a)}' and "
                                                    f"{names_b} of '{printer.expr(eq.b)}'",
                                           ("connect two connectors of one class",)))
            for x, y in zip(xs, ys, strict=True):
                if x.dims != y.dims:
                    raise HessError(Diagnostic(eq.span, f"connectors differ: '{x.decl.name}' "
                                                        f"has unit {units.describe(x.dims)} in "
                                                        f"'{printer.expr(eq.a)}' and "
                                                        f"{units.describe(y.dims)} in "
                                                        f"'{printer.expr(eq.b)}'"))
        self.connections.append(connections.Connection(
            a, len(eq.a.name) == 1, b, len(eq.b.name) == 1, eq.span, inst.path))
        return []

    def _lookup_instance(self, ref: ast.Ref, inst: Instance, scope: ClassEntry) -> Instance:
        el = self.elab._element_at(ref, inst, scope, self.loop)
        if not isinstance(el, Instance):
            raise HessError(Diagnostic(ref.span, f"'{printer.expr(ref)}' is not a component"))
        return el

    # -- expressions
    def expr(self, e: ast.Expr, inst: Instance, scope: ClassEntry):
        """(resolved expression, dims) — dims is a Dims, ANY, STRING or BOOLEAN."""
        method = getattr(self, "_" + type(e).__name__.lower())
        return method(e, inst, scope)

    def _num(self, e: ast.Num, inst, scope):
        if e.unit is None:
            return ast.Num(e.value, e.text, span=e.span), (ANY if e.value == 0 else
                                                           units.DIMENSIONLESS)
        info = units.unit(e.unit, e.span)
        return ast.Num(e.value * info.factor + info.offset, e.text, span=e.span), info.dims

    def _str(self, e, inst, scope):
        return e, STRING

    def _bool(self, e, inst, scope):
        return e, BOOLEAN

    def _setlit(self, e: ast.SetLit, inst, scope):
        """An array literal `{1, 2, 3}`, `{{1, 2}, {3, 4}}`, `{0, 0.5, 1} [V]`."""
        parts, d = [], ANY
        for item in e.items:
            value, di = self.expr(item, inst, scope)
            self._numeric(di, item)
            d = self._same(d, di, item, "the elements of an array")
            parts.append(value)
        arr = arrays.stack(parts, e.span)
        if e.unit is None:
            return arr, d
        info = units.unit(e.unit, e.span)
        if d not in (ANY, units.DIMENSIONLESS):
            raise HessError(Diagnostic(e.span, "the unit after an array applies to plain "
                                               f"numbers; these have {units.describe(d)}"))
        scaled = [ast.Num(x.value * info.factor + info.offset, x.text, span=x.span)
                  if isinstance(x, ast.Num) else
                  ast.Binary("*", x, ast.Num(info.factor, repr(info.factor), span=e.span),
                             span=e.span) for x in arr.items]
        return Arr(scaled, arr.shape), info.dims

    def _range(self, e: ast.Range, inst, scope):
        values = self.elab.range_of(e, inst, scope, self.loop)
        info = units.unit(e.unit, e.span) if e.unit else None
        if info is not None:
            values = [v * info.factor + info.offset for v in values]
        return Arr([ast.Num(v, f"{v:g}", span=e.span) for v in values], (len(values),)), \
            (info.dims if info else units.DIMENSIONLESS)

    def _colon(self, e, inst, scope):
        raise HessError(Diagnostic(e.span, "':' is an array size or a subscript, not a value"))

    def _elementof(self, e: ElementOf, inst, scope):
        key = (id(e.array), id(inst), id(scope))
        if key not in self._arrays:  # resolved once for all the elements of the array
            self._arrays[key] = self.expr(e.array, inst, scope)
        value, dims = self._arrays[key]
        if isinstance(value, Arr):
            if value.shape != e.shape:
                raise HessError(Diagnostic(e.array.span, f"size mismatch: '{e.target}' has size "
                                                         f"{arrays.shape_text(e.shape)}, its "
                                                         "value has size "
                                                         f"{arrays.shape_text(value.shape)}"))
            return value.items[e.position], dims
        if e.strict:
            raise HessError(Diagnostic(e.array.span, f"'{e.target}' is an array of size "
                                                     f"{arrays.shape_text(e.shape)}; its value "
                                                     "must be an array of that size",
                                       ("e.g. {…} or fill(value, n)",)))
        return value, dims

    def _ref(self, e: ast.Ref, inst: Instance, scope: ClassEntry):
        if len(e.name) == 1 and not e.subscripts and e.name[0] in self.loop:
            value = self.loop[e.name[0]]
            return ast.Num(float(value), f"{value:g}", span=e.span), units.DIMENSIONLESS
        if inst.entry.kind == "function":
            return self._function_ref(e, inst, scope)
        if e.name == ("time",) and not e.subscripts and "time" not in inst.elements:
            return self._time(e)
        return self._walk(e, inst, scope, inst, 0)

    def _time(self, e: ast.Ref):
        """The built-in `time`, in s: a known input of the model (the vehicle's clock)."""
        if "time" not in self.flat.variables:
            self.flat.variables["time"] = FlatVar("time", "input", "Real",
                                                  units.unit("s", e.span).dims, "s", (), e.span,
                                                  "the built-in time")
        return ast.Ref(("time",), span=e.span), self.flat.variables["time"].dims

    def _function_ref(self, e: ast.Ref, inst: Instance, scope: ClassEntry):
        """A name in a function body: one of its own variables, once it has a value."""
        if len(e.name) > 1 and not e.subscripts:
            const = self._package_constant(e, scope)
            if const is not None:
                return const
        name = e.name[0]
        frame = self.frames[-1]
        if len(e.name) > 1 or name not in frame:
            if name in inst.elements and len(e.name) == 1:
                raise HessError(Diagnostic(e.span, f"'{name}' is used before it is assigned"))
            raise HessError(Diagnostic(e.span, f"unknown name '{printer.expr(e)}' in function "
                                               f"'{inst.entry.name}'",
                                       ("a function sees its inputs, outputs and locals only",
                                        did_you_mean(name, list(inst.elements)))))
        value, dims = frame[name]
        subs = e.subscripts[0] if e.subscripts else ()
        if not subs:
            return value, dims
        rank = len(value.shape) if isinstance(value, Arr) else 0
        if rank != len(subs):
            raise HessError(Diagnostic(e.span, f"'{name}' has {rank} dimensions, found "
                                               f"{len(subs)} subscripts"))
        picks: list[int | None] = []
        for sub, n in zip(subs, value.shape, strict=True):
            if isinstance(sub, ast.Colon):
                picks.append(None)
                continue
            k = self.elab.structural_value(sub, inst, scope, self.loop, "an index")
            if k != int(k) or not 1 <= k <= n:
                raise HessError(Diagnostic(sub.span, f"index {k:g} is out of range 1..{n} of "
                                                     f"'{name}'"))
            picks.append(int(k) - 1)
        items, shape = arrays.select(value.items, value.shape, picks)
        return (Arr(items, shape) if shape else items[0]), dims

    def _user_function(self, e: ast.Call, entry: ClassEntry, inst: Instance, scope: ClassEntry):
        """A call of a `function` class, inlined: its algorithm run on the resolved
        arguments, so the caller's equation holds the function's closed form."""
        if entry.qname in self._calling:
            raise HessError(Diagnostic(e.span, f"'{entry.name}' calls itself; recursive "
                                               "functions are not supported"))
        fn = self.elab.function(entry)
        inputs = [n for n, el in fn.elements.items() if "input" in el.decl.prefixes]
        outputs = [n for n, el in fn.elements.items() if "output" in el.decl.prefixes]
        if not outputs:
            raise HessError(Diagnostic(entry.node.span, f"function '{entry.name}' has no "
                                                        "output"))
        if len(e.args) > len(inputs):
            raise HessError(Diagnostic(e.span, f"'{entry.name}' takes {len(inputs)} inputs, "
                                               f"found {len(e.args)} arguments"))
        given = dict(zip(inputs, e.args, strict=False))
        for key, value in e.kwargs:
            if key not in inputs:
                raise HessError(Diagnostic(value.span, f"'{entry.name}' has no input '{key}'",
                                           (did_you_mean(key, inputs),)))
            if key in given:
                raise HessError(Diagnostic(value.span, f"input '{key}' is given twice"))
            given[key] = value
        frame: dict[str, tuple] = {}
        for name in inputs:
            if name in given:
                value, dims = self.expr(given[name], inst, scope)
                where = given[name].span
            else:
                slot = fn.elements[name]
                default = getattr(slot, "binding", None)
                if default is None:
                    raise HessError(Diagnostic(e.span, f"'{entry.name}' needs its input "
                                                       f"'{name}'"))
                self.frames.append(frame)
                try:
                    value, dims = self.expr(default.expr, fn, entry)
                finally:
                    self.frames.pop()
                where = default.expr.span
            frame[name] = self._assigned(fn.elements[name], value, dims, where, entry, "input")
        self.frames.append(frame)
        self._calling.append(entry.qname)
        try:
            for name, el in fn.elements.items():
                binding = getattr(el, "binding", None)
                if name not in inputs and binding is not None:
                    value, dims = self.expr(binding.expr, fn, entry)
                    frame[name] = self._assigned(el, value, dims, binding.expr.span, entry,
                                                 "value")
            for stmt in self.elab.function_body(entry):
                target = stmt.target
                if len(target.name) > 1 or target.subscripts or \
                        target.name[0] not in fn.elements:
                    raise HessError(Diagnostic(target.span, "an assignment sets an output or "
                                                            "a local of the function"))
                if target.name[0] in inputs:
                    raise HessError(Diagnostic(target.span, f"cannot assign to input "
                                                            f"'{target.name[0]}'"))
                value, dims = self.expr(stmt.value, fn, entry)
                frame[target.name[0]] = self._assigned(fn.elements[target.name[0]], value,
                                                       dims, stmt.span, entry, "value")
            if outputs[0] not in frame:
                raise HessError(Diagnostic(entry.node.span, f"output '{outputs[0]}' of "
                                                            f"'{entry.name}' is never "
                                                            "assigned"))
            return frame[outputs[0]]
        finally:
            self.frames.pop()
            self._calling.pop()

    def _assigned(self, el, value, dims, span: Span, entry: ClassEntry, what: str):
        """A value for a function variable, checked against its declaration."""
        slot = el.items[0] if isinstance(el, ArraySlot) else el
        name = el.decl.name
        if isinstance(el, ArraySlot) != isinstance(value, Arr):
            kind = "an array" if isinstance(el, ArraySlot) else "a scalar"
            raise HessError(Diagnostic(span, f"the {what} of '{name}' in '{entry.name}' must be "
                                             f"{kind}"))
        if isinstance(el, ArraySlot) and el.shape is not None and el.shape != value.shape:
            raise HessError(Diagnostic(span, f"size mismatch: '{name}' of '{entry.name}' has size "
                                             f"{arrays.shape_text(el.shape)}, its {what} "
                                             f"{arrays.shape_text(value.shape)}"))
        if isinstance(el, ArraySlot) and el.shape is None and len(value.shape) != len(
                el.decl.subscripts):
            raise HessError(Diagnostic(span, f"'{name}' of '{entry.name}' has "
                                             f"{len(el.decl.subscripts)} dimensions, its {what} "
                                             f"{len(value.shape)}"))
        want = self._var_dims(slot)
        if dims != ANY and want is not None and dims != want:
            def describe(d):
                return f"a {d}" if d in (STRING, BOOLEAN) else units.describe(d)

            what = (f"the argument '{name}' of '{entry.name}'" if what == "input" else
                    f"the value of '{name}' in '{entry.name}'")
            raise HessError(Diagnostic(span, f"{what} has unit {describe(dims)}, but '{name}' "
                                             f"is declared in {slot.unit_text or '1'} "
                                             f"({describe(want)})"))
        return value, (want if want is not None else dims)

    def _walk(self, e: ast.Ref, inst: Instance, scope: ClassEntry, cur: Instance, i: int):
        """Part ``i`` of ``e`` in ``cur``: a scalar, or an Arr over array elements (and over
        the elements of component arrays on the way: `p.E` of `Packs.Pack p[3]`)."""
        part = e.name[i]
        if i and cur.interface_names is not None and part not in cur.interface_names:
            raise HessError(Diagnostic(
                e.span, f"'{part}' is not an element of '{cur.interface.name}', the class "
                        f"'{'.'.join(e.name[:i])}' is constrained by",
                ("a replaceable component is used through its constraining class only",
                 did_you_mean(part, sorted(cur.interface_names)))))
        el = cur.elements.get(part)
        if el is None:
            if part in cur.broken:  # its declaration failed and was reported: no cascade
                raise HessError([])
            if i == 0 and not e.subscripts:
                const = self._package_constant(e, scope)
                if const is not None:
                    return const
            raise HessError(Diagnostic(
                e.span, f"unknown name '{'.'.join(e.name[:i + 1])}'"
                        + (f" in '{'.'.join(cur.path)}'" if i else ""),
                (did_you_mean(part, list(cur.elements)),)))
        subs = e.subscripts[i] if e.subscripts else ()
        if isinstance(el, ArraySlot):
            picks = (self.elab.picks(el, subs, e, inst, scope, self.loop) if subs
                     else [None] * len(el.shape))
            items, shape = arrays.select(el.items, el.shape, picks)
        elif subs:
            raise HessError(Diagnostic(e.span, f"'{part}' is not an array, it has no subscripts"))
        else:
            items, shape = [el], None
        last = i == len(e.name) - 1
        values = []
        for item in items:
            if isinstance(item, VarSlot):
                if not last:
                    raise HessError(Diagnostic(e.span, f"'{part}' is a variable, not a component"))
                values.append((ast.Ref((item.flat.name,), span=e.span), self._var_dims(item)))
            elif last:
                raise HessError(Diagnostic(
                    e.span, f"'{printer.expr(e)}' is a component, not a value",
                    (f"use one of its variables, e.g. {printer.expr(e)}."
                     f"{next(iter(item.elements), 'x')}",)))
            else:
                values.append(self._walk(e, inst, scope, item, i + 1))
        if shape is None or shape == ():  # a scalar, or every dimension indexed
            return values[0]
        dims = values[0][1] if values else ANY
        if values and isinstance(values[0][0], Arr):
            inner = values[0][0].shape
            return Arr([x for v, _ in values for x in v.items], shape + inner), dims
        return Arr([v for v, _ in values], shape), dims

    def _var_dims(self, slot: VarSlot):
        if slot.base_type == "String":
            return STRING
        if slot.base_type == "Boolean":
            return BOOLEAN
        return slot.dims

    def _package_constant(self, e: ast.Ref, scope: ClassEntry):
        """`Constants.g_n`: a constant declared in a package, inlined as its SI value."""
        if len(e.name) < 2:
            return None
        try:
            pkg = self.elab.lib.resolve(scope, e.name[:-1], e.span)
        except HessError:
            return None
        if not isinstance(pkg, ClassEntry) or pkg.node is None:
            return None
        decl = pkg.node.declaration(e.name[-1])
        if decl is None or "constant" not in decl.prefixes or decl.value is None:
            return None
        key = (pkg.qname, decl.name)
        if key in self._inlining:  # `constant Real g = P.g;`: would recurse forever
            raise HessError(Diagnostic(decl.span, f"constant '{'.'.join(key[0] + (key[1],))}'"
                                                  " is defined in terms of itself"))
        self._inlining.add(key)
        try:
            dummy = Instance(pkg.qname, pkg)
            return self.expr(decl.value, dummy, pkg)
        finally:
            self._inlining.discard(key)

    def _unary(self, e: ast.Unary, inst, scope):
        operand, d = self.expr(e.operand, inst, scope)
        if isinstance(operand, Arr):
            if e.op == "not":
                raise HessError(Diagnostic(e.span, "'not' needs a condition, not an array"))
            self._numeric(d, e.operand)
            return Arr([ast.Unary(e.op, x, span=e.span) for x in operand.items],
                       operand.shape), d
        if e.op == "not":
            if d != BOOLEAN:
                raise HessError(Diagnostic(e.span, "'not' needs a condition"))
            return ast.Unary("not", operand, span=e.span), BOOLEAN
        self._numeric(d, e.operand)
        return ast.Unary(e.op, operand, span=e.span), d

    def _numeric(self, d, e):
        if d in (STRING, BOOLEAN):
            raise HessError(Diagnostic(e.span, f"expected a number, found a {d}"))

    def _binary(self, e: ast.Binary, inst, scope):
        left, dl = self.expr(e.left, inst, scope)
        right, dr = self.expr(e.right, inst, scope)
        if isinstance(left, Arr) or isinstance(right, Arr):
            return self._array_binary(e, left, right, dl, dr)
        return self._scalar_binary(e, left, right, dl, dr)

    def _array_binary(self, e: ast.Binary, left, right, dl, dr):
        """Modelica's array arithmetic: + - between equal sizes, * / by a scalar, * between
        arrays the scalar or matrix product; the units as for scalars."""
        la, ra = isinstance(left, Arr), isinstance(right, Arr)
        one = ast.Num(1.0, "1", span=e.span)
        _, d = self._scalar_binary(e, one, right if not ra else one, dl, dr)

        def scalar(a, b):
            return ast.Binary(e.op, a, b, span=e.span)

        if e.op in ("+", "-") and la and ra:
            if left.shape != right.shape:
                raise HessError(Diagnostic(e.span, f"size mismatch for '{e.op}': "
                                                   f"{arrays.shape_text(left.shape)} and "
                                                   f"{arrays.shape_text(right.shape)}"))
            pairs = zip(left.items, right.items, strict=True)
            return Arr([scalar(a, b) for a, b in pairs], left.shape), d
        if e.op == "*" and la and ra:
            return arrays.product(left, right, e.span, scalar), d
        if e.op == "*" or (e.op == "/" and not ra):
            if la:
                return Arr([scalar(a, right) for a in left.items], left.shape), d
            return Arr([scalar(left, b) for b in right.items], right.shape), d
        hint = {"+": "'+' and '-' join arrays of one size; for a scalar, write a for loop",
                "-": "'+' and '-' join arrays of one size; for a scalar, write a for loop",
                "/": "divide an array by a scalar"}.get(e.op, "write a for loop over the "
                                                              "elements")
        raise HessError(Diagnostic(e.span, f"'{e.op}' is not defined between "
                                           f"{'an array' if la else 'a scalar'} and "
                                           f"{'an array' if ra else 'a scalar'}", (hint,)))

    def _scalar_binary(self, e: ast.Binary, left, right, dl, dr):
        out = ast.Binary(e.op, left, right, span=e.span)
        if e.op in ("and", "or"):
            if dl != BOOLEAN or dr != BOOLEAN:
                raise HessError(Diagnostic(e.span, f"'{e.op}' joins two conditions"))
            return out, BOOLEAN
        self._numeric(dl, e.left)
        self._numeric(dr, e.right)
        if e.op in ("+", "-", "<", "<=", ">", ">=", "==", "<>"):
            d = self._same(dl, dr, e, f"'{e.op}'")
            return out, (BOOLEAN if e.op not in ("+", "-") else d)
        a = units.DIMENSIONLESS if dl == ANY else dl
        b = units.DIMENSIONLESS if dr == ANY else dr
        if e.op == "*":
            return out, units.mul(a, b)
        if e.op == "/":
            return out, units.div(a, b)
        # "^": a dimensional base needs a constant exponent
        if b != units.DIMENSIONLESS:
            raise HessError(Diagnostic(e.right.span, "an exponent must be dimensionless, "
                                                     f"found {units.describe(b)}"))
        if a == units.DIMENSIONLESS:
            return out, a
        exponent = _constant_value(right)
        if exponent is None or not math.isfinite(exponent):
            raise HessError(Diagnostic(e.right.span, "the exponent of a quantity with a unit "
                                                     "must be a constant number"))
        return out, units.power(a, Fraction(exponent).limit_denominator(1000))

    def _same(self, dl, dr, e, what):
        if dl == ANY:
            return dr
        if dr == ANY or dl == dr:
            return dl
        def describe(d):  # the branches of an if may be strings or conditions
            return f"a {d}" if d in (STRING, BOOLEAN) else units.describe(d)

        raise HessError(Diagnostic(e.span, f"{what} needs operands with the same unit, found "
                                           f"{describe(dl)} and {describe(dr)}"))

    def _if(self, e: ast.If, inst, scope):
        branches = []
        d = ANY
        for cond, value in e.branches:
            c, dc = self.expr(cond, inst, scope)
            if dc != BOOLEAN:
                raise HessError(Diagnostic(cond.span, "an if needs a condition, like x > 0"))
            v, dv = self.expr(value, inst, scope)
            d = self._same(d, dv, value, "the branches of an if")
            branches.append((c, v))
        other, do = self.expr(e.otherwise, inst, scope)
        d = self._same(d, do, e.otherwise, "the branches of an if")
        values = [v for _, v in branches] + [other]
        if any(isinstance(v, Arr) for v in values):  # elementwise, one condition for all
            shapes = {v.shape if isinstance(v, Arr) else None for v in values}
            if len(shapes) > 1:
                raise HessError(Diagnostic(e.span, "the branches of an if are arrays of "
                                                   "different sizes (or arrays and scalars)"))
            (shape,) = shapes
            return Arr([ast.If(tuple((c, v.items[k]) for c, v in branches), other.items[k],
                               span=e.span) for k in range(arrays.size(shape))], shape), d
        return ast.If(tuple(branches), other, span=e.span), d

    def _call(self, e: ast.Call, inst, scope):
        name = ".".join(e.func)
        if name == "interpolate":
            return self._interpolate(e, inst, scope)
        if name == "readColumn":
            values = self.elab.read_column(e)
            return Arr([ast.Num(v, repr(v), span=e.span) for v in values], (len(values),)), \
                units.DIMENSIONLESS
        if name not in FUNCTIONS:
            try:
                entry = self.elab.lib.resolve(scope, e.func, e.span)
            except HessError:
                entry = None
            if isinstance(entry, ClassEntry) and entry.kind == "function":
                return self._user_function(e, entry, inst, scope)
            raise HessError(Diagnostic(e.span, f"unknown function '{name}'",
                                       (did_you_mean(name, FUNCTIONS),)))
        if e.kwargs:
            raise HessError(Diagnostic(e.span, f"'{name}' takes no named arguments"))
        lo, hi = ARITY.get(name, (1, 1))
        if not lo <= len(e.args) <= hi:
            raise HessError(Diagnostic(e.span, f"'{name}' takes {lo} argument"
                                               f"{'s' if lo > 1 else ''}, found {len(e.args)}"))
        if name in ("zeros", "ones", "fill"):
            return self._filled(e, name, inst, scope)
        args, dims = [], []
        for a in e.args:
            r, d = self.expr(a, inst, scope)
            self._numeric(d, a)
            args.append(r)
            dims.append(d)
        if name in ("sum", "size") or any(isinstance(a, Arr) for a in args):
            return self._array_call(e, name, args, dims)
        if name in ("min", "max") and len(args) == 1:
            raise HessError(Diagnostic(e.span, f"{name}() of one argument takes an array"))
        return self._scalar_call(e, name, args, dims)

    def _interpolate(self, e: ast.Call, inst, scope):
        """`interpolate(x, y, u, extrapolation = "hold")`, or on a grid `interpolate(x, y, z,
        u, v, …)`: a Table of the points (known when the model is built) at the arguments."""
        kwargs = dict(e.kwargs)
        rule = kwargs.pop("extrapolation", None)
        if kwargs:
            raise HessError(Diagnostic(e.span, f"interpolate() has no argument "
                                               f"'{next(iter(kwargs))}'",
                                       ("its named argument is extrapolation",)))
        if not isinstance(rule, ast.Str) or rule.value not in tables.EXTRAPOLATION:
            raise HessError(Diagnostic(rule.span if rule is not None else e.span,
                                       "interpolate() needs its extrapolation rule: "
                                       "extrapolation = \"hold\" (the end values) or "
                                       "\"refuse\" (no value outside the points)"))
        if len(e.args) not in (3, 5):
            raise HessError(Diagnostic(e.span, "interpolate() takes x, y, u (1-D) or x, y, z, "
                                               f"u, v (2-D), found {len(e.args)} arguments"))
        dims = len(e.args) // 2
        grid, grid_dims = [], []
        for arg, what in zip(e.args[:dims], ("x", "y"), strict=False):
            values, d = self._table_points(arg, inst, scope, 1)
            if not values and self.elab._root_partial:
                # a partial class's table is given by its subclasses (Cells.TableCell)
                _, d_out = self._table_points(e.args[dims], inst, scope, dims)
                return ast.Num(math.nan, "nan", span=e.span), d_out
            tables.check_breakpoints(values, arg.span, what)
            grid.append(tuple(values))
            grid_dims.append(d)
        data = e.args[dims]
        values, d_out = self._table_points(data, inst, scope, dims)
        want = tuple(len(g) for g in grid)
        got = self._arrays_shape
        if got != want:
            raise HessError(Diagnostic(data.span, f"size mismatch: the table's points are "
                                                  f"{arrays.shape_text(want)}, its values "
                                                  f"{arrays.shape_text(got)}"))
        args = []
        for arg, d in zip(e.args[dims + 1:], grid_dims, strict=True):
            value, da = self.expr(arg, inst, scope)
            if isinstance(value, Arr):
                raise HessError(Diagnostic(arg.span, "interpolate() looks up one value: the "
                                                     "argument must be a scalar"))
            if d != da and ANY not in (d, da):
                raise HessError(Diagnostic(arg.span, "a table's argument has the unit of its "
                                                     f"points, {units.describe(d)}; found "
                                                     f"{units.describe(da)}"))
            args.append(value)
        return tables.table(args, grid, values, rule.value, e.span,
                            [a.span for a in e.args[:dims]], ("x", "y")), d_out

    def _table_points(self, arg, inst, scope, rank: int) -> tuple[list[float], object]:
        value, dims = self.expr(arg, inst, scope)
        if not isinstance(value, Arr) or len(value.shape) != rank:
            raise HessError(Diagnostic(arg.span, f"a table's points are an array of "
                                                 f"{rank} dimension{'s' if rank > 1 else ''}"))
        self._numeric(dims, arg)
        self._arrays_shape = value.shape
        return [self._known(x, arg.span) for x in value.items], dims

    def _known(self, e: ast.Expr, span: Span) -> float:
        """The number a resolved expression has when the model is built (its parameters
        become fixed: they cannot be swept)."""
        env = {}
        for name in references(e):
            var = self.flat.variables[name]
            if not var.is_parameter or var.value is None or isinstance(var.value, ast.Str):
                state = ("has no value" if var.is_parameter else f"is a {var.variability}")
                raise HessError(Diagnostic(span, "the points of a table must be known when the "
                                                 f"model is built, but '{name}' {state}"))
            if name not in self._known_values:
                self._known_values[name] = None  # a cycle was reported by parameter_order
                self._known_values[name] = self._known(var.value, span)
            if self._known_values[name] is None:
                raise HessError(Diagnostic(span, f"'{name}' is defined in terms of itself"))
            env[name] = self._known_values[name]
            self.fixed.add(name)
        with np.errstate(all="ignore"):
            value = float(evaluate(e, env))
        if not math.isfinite(value):
            raise HessError(Diagnostic(span, f"a table point is not a finite number ({value})"))
        return value

    def _filled(self, e: ast.Call, name: str, inst, scope):
        """zeros(n, …), ones(n, …), fill(value, n, …): sizes known when the model is built."""
        sizes = e.args[1:] if name == "fill" else e.args
        shape = []
        for a in sizes:
            n = self.elab.structural_value(a, inst, scope, self.loop, f"the size of {name}()")
            if n != int(n) or n < 0:
                raise HessError(Diagnostic(a.span, f"a size must be a whole number >= 0, "
                                                   f"found {n:g}"))
            shape.append(int(n))
        arrays.check_size(tuple(shape), e.span, f"{name}()")
        if name == "fill":
            value, d = self.expr(e.args[0], inst, scope)
            if isinstance(value, Arr):
                raise HessError(Diagnostic(e.args[0].span, "fill() repeats a scalar"))
        else:
            value, d = ast.Num(float(name == "ones"), "1" if name == "ones" else "0",
                               span=e.span), (units.DIMENSIONLESS if name == "ones" else ANY)
        return Arr([value] * arrays.size(tuple(shape)), tuple(shape)), d

    def _array_call(self, e: ast.Call, name: str, args, dims):
        """sum(), size(), min()/max() of an array, and the scalar functions elementwise."""
        first = args[0]
        if name in ("sum", "size") or (name in ("min", "max") and len(args) == 1):
            if not isinstance(first, Arr) or len([a for a in args if isinstance(a, Arr)]) > 1:
                raise HessError(Diagnostic(e.span, f"{name}() takes an array"
                                                   + (" and a dimension" if name == "size"
                                                      else "")))
        if name == "sum":
            return arrays.total(first.items, e.span), dims[0]
        if name == "size":
            if len(args) == 1:
                if len(first.shape) != 1:
                    raise HessError(Diagnostic(e.span, "size(a) of an array with several "
                                                       "dimensions: write size(a, k)"))
                n = first.shape[0]
            else:
                k = _constant_value(args[1])
                if k is None or k != int(k) or not 1 <= k <= len(first.shape):
                    raise HessError(Diagnostic(e.args[1].span, "the dimension of size() must "
                                                               f"be 1..{len(first.shape)}"))
                n = first.shape[int(k) - 1]
            return ast.Num(float(n), str(n), span=e.span), units.DIMENSIONLESS
        if name in ("min", "max") and len(args) == 1:
            if not first.items:
                raise HessError(Diagnostic(e.span, f"{name}() of an empty array"))
            out = first.items[0]
            for x in first.items[1:]:
                out = ast.Call((name,), (out, x), span=e.span)
            return out, dims[0]
        if len(args) != 1:
            raise HessError(Diagnostic(e.span, f"{name}() of arrays: write a for loop over "
                                               "the elements"))
        results = [self._scalar_call(e, name, [x], dims) for x in first.items]
        d = results[0][1] if results else dims[0]
        return Arr([r for r, _ in results], first.shape), d

    def _scalar_call(self, e: ast.Call, name: str, args, dims):
        out = ast.Call((name,), tuple(args), span=e.span)
        d0 = units.DIMENSIONLESS if dims[0] == ANY else dims[0]
        if name == "der":
            if not isinstance(args[0], ast.Ref):
                raise HessError(Diagnostic(e.args[0].span, "der() takes a variable"))
            var = self.flat.variables[args[0].name[0]]
            if var.variability != "variable":
                raise HessError(Diagnostic(e.args[0].span,
                                           f"der() of {var.variability} '{var.name}' is always 0",
                                           ("a state must be a plain variable",)))
            var.is_state = True
            return out, units.div(d0, units.unit("s", e.span).dims)
        if name == "sqrt":
            return out, units.power(d0, Fraction(1, 2))
        if name == "sign":
            return out, units.DIMENSIONLESS
        if name in FUNCTIONS_DIMENSIONLESS:
            if d0 != units.DIMENSIONLESS:
                raise HessError(Diagnostic(e.args[0].span,
                                           f"the argument of {name}() must be dimensionless, "
                                           f"found {units.describe(d0)}"))
            return out, units.DIMENSIONLESS
        if name in ("min", "max"):
            return out, self._same(dims[0], dims[1], e, f"{name}()")
        return out, dims[0]


def _constant_value(e: ast.Expr) -> float | None:
    if isinstance(e, ast.Num):
        return e.value
    if isinstance(e, ast.Unary) and e.op == "-":
        v = _constant_value(e.operand)
        return None if v is None else -v
    if isinstance(e, ast.Binary) and e.op in "+-*/":
        a, b = _constant_value(e.left), _constant_value(e.right)
        if a is None or b is None or (e.op == "/" and b == 0):
            return None
        return {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else None}[e.op]
    return None


# ---- studies -----------------------------------------------------------------------------


@dataclass
class StudyDef:
    """A study: its class, sweeps (class sweeps expand into separate flat models), objective."""

    entry: ClassEntry
    sweeps: list[Sweep]
    objective: str | None
    objective_span: Span | None


def read_sweeps(elab: Elaborator, entry: ClassEntry) -> StudyDef:
    node = entry.node
    sweeps: list[Sweep] = []
    for s in node.sweeps:
        try:
            sweeps.append(_sweep(elab, entry, s))
        except HessError as err:
            elab.report(err)
    objective = node.objectives[-1] if node.objectives else None
    if len(node.objectives) > 1:
        elab.report(HessError(Diagnostic(node.objectives[1].span, "a study has one objective")))
    return StudyDef(entry, sweeps, printer.expr(objective.expr) if objective else None,
                    objective.span if objective else None)


def _sweep(elab: Elaborator, entry: ClassEntry, s: ast.Sweep) -> Sweep:
    path = ".".join(s.path)
    vals = s.values
    if isinstance(vals, ast.SetLit) and vals.items and all(
            isinstance(i, (ast.Ref, ast.Call)) for i in vals.items) and vals.unit is None:
        classes, labels = [], []
        for item in vals.items:
            name = item.name if isinstance(item, ast.Ref) else item.func
            target = elab.lib.resolve(entry, name, item.span)
            if not isinstance(target, ClassEntry):
                raise HessError(Diagnostic(item.span, f"'{'.'.join(name)}' is not a class"))
            classes.append((target, item))
            mods = ", ".join(f"{k}={printer.expr(v)}" for k, v in getattr(item, "kwargs", ()))
            label = f"{target.qname[-1]}({mods})" if mods else target.qname[-1]
            if label in labels:
                raise HessError(Diagnostic(item.span, f"'{label}' is in the sweep twice"))
            labels.append(label)
        return Sweep(path, "class", classes, labels, s.span)
    unit_text = vals.unit
    info = units.unit(unit_text, s.span) if unit_text else None

    def num(e: ast.Expr) -> float:
        v = _constant_value(e)
        if isinstance(e, ast.Str):
            owner = path.rsplit(".", 1)[0] if "." in path else "the component"
            raise HessError(Diagnostic(
                e.span, f"'{path}' is swept over strings: sweep values are numbers or classes",
                (f"a String parameter such as a chemistry label belongs to its class: sweep "
                 f"the class of {owner} instead: sweep {owner} in {{ClassA, ClassB}};",)))
        if v is None:
            raise HessError(Diagnostic(e.span, "sweep values must be numbers"))
        if not math.isfinite(v):
            raise HessError(Diagnostic(e.span, f"sweep values must be finite numbers, found {v}"))
        if isinstance(e, ast.Num) and e.unit:
            raise HessError(Diagnostic(e.span, "write the unit once, after the set or range",
                                       ("e.g. {50, 60, 75} [kW*h]",)))
        return v

    if isinstance(vals, ast.Range):
        start, step, stop = num(vals.start), num(vals.step), num(vals.stop)
        if step <= 0 or stop < start:
            raise HessError(Diagnostic(vals.span, "a range start:step:stop needs step > 0 and "
                                                  "stop >= start"))
        if not (stop - start) / step <= 1_000_000:  # also inf, for a step below 1e-308
            raise HessError(Diagnostic(vals.span, "the range has more than 1 000 000 points; "
                                                  "the limit is 1 000 000"))
        count = int(round((stop - start) / step)) + 1
        if start + (count - 1) * step > stop + 1e-9 * max(1.0, abs(stop)):
            count -= 1
        if count > 1_000_000:
            raise HessError(Diagnostic(vals.span, f"the range has {count} points; the limit is "
                                                  "1 000 000"))
        raw = [start + i * step for i in range(count)]
        raw = [round(x, 12) for x in raw]
    else:
        raw = [num(i) for i in vals.items]
        if not raw:
            raise HessError(Diagnostic(vals.span, "an empty sweep"))
    labels = [f"{x:g}" for x in raw]
    values = [x * info.factor + info.offset for x in raw] if info else raw
    sweep = Sweep(path, "value", values, labels, s.span)
    sweep.dims = info.dims if info else units.DIMENSIONLESS
    sweep.unit = unit_text
    return sweep


def class_sweep_mods(study: StudyDef, choice: dict[str, tuple[ClassEntry, ast.Expr]],
                     elab: Elaborator, root: Instance | None = None) -> ModTree:
    """Modifiers that redeclare swept components: {'hess.hp.cell': (NMC_VTC4, expr)} → tree."""
    tree: ModTree = {}
    for path, (cls, item) in choice.items():
        mods = {}
        if isinstance(item, ast.Call):
            tmp = Instance((), study.entry)
            mods = elab.mod_tree(tuple(ast.Modification((k,), v, span=v.span)
                                       for k, v in item.kwargs), tmp, study.entry)
        node = ModNode(redeclare=(cls, mods), span=item.span)
        parts = path.split(".")
        for name in reversed(parts[1:]):
            node = ModNode(sub={name: node}, span=item.span)
        tree = merge({parts[0]: node}, tree)
    return tree


def check_value_sweeps(study: StudyDef, flat: FlatModel) -> list[Diagnostic]:
    """Numeric sweeps must target a parameter with the same unit."""
    problems = []
    for s in study.sweeps:
        if s.kind != "value":
            continue
        var = flat.variables.get(s.path)
        if var is None:
            prefix = s.path.rsplit(".", 1)[0] if "." in s.path else ""
            names = [n.rsplit(".", 1)[-1] for n in flat.variables
                     if n.rsplit(".", 1)[0] == prefix]
            problems.append(Diagnostic(s.span, f"sweep: no parameter '{s.path}'",
                                       (did_you_mean(s.path.rsplit(".", 1)[-1], names),)))
        elif not var.is_parameter:
            problems.append(Diagnostic(s.span, f"sweep: '{s.path}' is a {var.variability}, "
                                               "only parameters can be swept"))
        elif s.path in flat.structural:
            problems.append(Diagnostic(s.span, f"sweep: '{s.path}' is fixed when the model is "
                                               "built: it sets an array size, an index or a "
                                               "table point",
                                       ("sweep a parameter the model's structure does not "
                                        "depend on",)))
        elif var.dims is not None and s.dims != var.dims:
            problems.append(Diagnostic(
                s.span, f"sweep values have unit {units.describe(s.dims)} but '{s.path}' is "
                        f"in {var.unit or '1'} ({units.describe(var.dims)})",
                (f"write the unit after the values, e.g. {{…}} [{var.unit}]",)
                if var.unit else ()))
        else:
            problems += out_of_bounds(var, s.values, s.labels, s.span, f"the sweep of '{s.path}'")
    return problems
