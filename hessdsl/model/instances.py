"""The instance tree the elaborator builds: modifier trees (Bound, ModNode, merge), component
instances and variable/array slots, and the markers for dims that are not units."""

from __future__ import annotations

from dataclasses import dataclass, field

from hessdsl.diagnostics import Span
from hessdsl.lang import ast
from hessdsl.model import units
from hessdsl.model.arrays import ElementOf
from hessdsl.model.flat import FlatVar
from hessdsl.model.library import ClassEntry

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


def element_mods(tree: ModTree, position: int, shape: tuple[int, ...], target: str) -> ModTree:
    """The modifiers of one element of an array declaration: an array value gives each
    element its own (`p[2](E = {1, 2} [kW*h])`), a scalar applies to every one."""
    out: ModTree = {}
    for key, node in tree.items():
        value = node.value
        if value is not None and not isinstance(value.expr, ast.Str):
            value = Bound(ElementOf(value.expr, position, shape, False, target,
                                    span=value.expr.span), value.instance, value.scope)
        out[key] = ModNode(value, node.redeclare, element_mods(node.sub, position, shape,
                                                                target), node.span,
                           description=node.description)
    return out
