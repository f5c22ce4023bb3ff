"""The .hess syntax tree: small frozen dataclasses, every node carrying its source span.

Names are tuples of identifiers (`hp.cell.It` is ``("hp", "cell", "It")``) so that later
stages never split strings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hessdsl.diagnostics import Span

Name = tuple[str, ...]
NO_SPAN = Span("<none>")


# ---- expressions -------------------------------------------------------------------------


@dataclass(frozen=True)
class Expr:
    span: Span = field(default=NO_SPAN, compare=False, kw_only=True)


@dataclass(frozen=True)
class Num(Expr):
    value: float
    text: str  # as written, for exact round trips
    unit: str | None = None  # the text between the brackets of `3.5 [A*h]`


@dataclass(frozen=True)
class Str(Expr):
    value: str


@dataclass(frozen=True)
class Bool(Expr):
    value: bool


@dataclass(frozen=True)
class Ref(Expr):
    """`a.b`, or with subscripts `p[2].cell.V`, `z[i, j]`: ``subscripts`` is empty, or holds
    one tuple per part of ``name`` (empty for a part without subscripts)."""

    name: Name
    subscripts: tuple[tuple[Expr, ...], ...] = ()


@dataclass(frozen=True)
class Colon(Expr):
    """`:` as an array size, `parameter Real soc[:] = {…}`: the size of the value."""


@dataclass(frozen=True)
class Call(Expr):
    """`f(a, b)`, `der(x)`, or a class with modifiers as a value: `Cycles.WLTC3b(repeat = 5)`."""

    func: Name
    args: tuple[Expr, ...] = ()
    kwargs: tuple[tuple[str, Expr], ...] = ()


@dataclass(frozen=True)
class Table(Call):
    """`interpolate(x, y, u, extrapolation = "hold")` once elaborated: the points, known
    when the model is built, and the lookup arguments (``args``, one per dimension). Linear
    between the points; outside them the end values hold, or the value is NaN ("refuse").
    Made by the elaborator, never parsed; a Call, so every walk over arguments sees it."""

    grid: tuple[tuple[float, ...], ...] = ()  # increasing breakpoints, one tuple per dimension
    values: tuple[float, ...] = ()  # row-major over the grid
    extrapolation: str = "hold"


@dataclass(frozen=True)
class Unary(Expr):
    op: str  # "-", "+", "not"
    operand: Expr


@dataclass(frozen=True)
class Binary(Expr):
    op: str  # + - * / ^ < <= > >= == <> and or
    left: Expr
    right: Expr


@dataclass(frozen=True)
class If(Expr):
    branches: tuple[tuple[Expr, Expr], ...]  # (condition, value) for `if` and each `elseif`
    otherwise: Expr


@dataclass(frozen=True)
class SetLit(Expr):
    items: tuple[Expr, ...]
    unit: str | None = None


@dataclass(frozen=True)
class Range(Expr):
    """`start:step:stop`, inclusive of stop (up to rounding), as in Modelica and MATLAB;
    `start:stop` (step None) counts by 1."""

    start: Expr
    step: Expr | None
    stop: Expr
    unit: str | None = None


# ---- class elements ----------------------------------------------------------------------


@dataclass(frozen=True)
class Modification:
    """`name = value`, `name(start = 1)`, `a.b = value` inside a modifier list."""

    path: Name
    value: Expr | None
    mods: tuple[Modification | Redeclaration, ...] = ()
    description: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Redeclaration:
    """`redeclare Cells.NMC_VTC4 cell(...)` inside a modifier list."""

    path: Name  # the component being redeclared (last part of `name`)
    class_name: Name
    mods: tuple[Modification | Redeclaration, ...] = ()
    span: Span = field(default=NO_SPAN, compare=False)


Mod = Modification | Redeclaration


@dataclass(frozen=True)
class Declaration:
    prefixes: tuple[str, ...]  # parameter, constant, input, output, replaceable, flow
    type_name: Name
    name: str
    mods: tuple[Mod, ...] = ()
    value: Expr | None = None
    description: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)
    type_span: Span = field(default=NO_SPAN, compare=False)  # where the type name is written
    # `replaceable … constrainedby Interfaces.Cell(...)`: what a replacing class must provide
    constraint: Name | None = None
    constraint_mods: tuple[Mod, ...] = ()
    constraint_span: Span = field(default=NO_SPAN, compare=False)
    subscripts: tuple[Expr, ...] = ()  # array sizes: `Real v[n]`, `Packs.Pack p[2]`

    @property
    def variability(self) -> str:
        for p in ("constant", "parameter", "input"):
            if p in self.prefixes:
                return p
        return "variable"


@dataclass(frozen=True)
class Extends:
    base: Name
    mods: tuple[Mod, ...] = ()
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Import:
    path: Name
    wildcard: bool = False
    alias: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Sweep:
    path: Name
    values: SetLit | Range
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Objective:
    """`objective EXPR;` in a study; `objective NAME(rate = …, …) "…";` in a model."""

    expr: Expr
    description: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Sustain:
    """`sustain hess.hp;`: the stores that end the cycle at their start state of charge."""

    paths: tuple[Name, ...]
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Equation:
    lhs: Expr
    rhs: Expr
    description: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Assert:
    """assert(condition, "message"): a rule on parameters that every design must meet."""

    condition: Expr
    message: str
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Connect:
    a: Ref
    b: Ref
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class Assign:
    """`y := expr;` in a function's algorithm section."""

    target: Ref
    value: Expr
    description: str | None = None
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class For:
    """`for i in 1:n loop … end for;`: the equations once per value of the iterator."""

    iterator: str
    range: Expr  # a Range, or an array expression
    equations: tuple[Equation | Connect | For, ...]
    span: Span = field(default=NO_SPAN, compare=False)


@dataclass(frozen=True)
class ClassDef:
    kind: str  # model, record, connector, package, study, function, type
    name: str
    description: str | None = None
    partial: bool = False
    extends: tuple[Extends, ...] = ()
    declarations: tuple[Declaration, ...] = ()
    classes: tuple[ClassDef, ...] = ()
    imports: tuple[Import, ...] = ()
    equations: tuple[Equation | Connect | For, ...] = ()
    initial_equations: tuple[Equation | Connect | For, ...] = ()
    algorithm: tuple[Assign, ...] = ()  # functions: the statements, in order
    sweeps: tuple[Sweep, ...] = ()
    objectives: tuple[Objective, ...] = ()
    sustains: tuple[Sustain, ...] = ()
    # short type definitions `type Voltage = Real(unit = "V")` keep their base here:
    type_base: Name | None = None
    type_mods: tuple[Mod, ...] = ()
    span: Span = field(default=NO_SPAN, compare=False)

    def declaration(self, name: str) -> Declaration | None:
        for d in self.declarations:
            if d.name == name:
                return d
        return None


@dataclass(frozen=True)
class File:
    path: str
    within: Name | None
    imports: tuple[Import, ...]
    classes: tuple[ClassDef, ...]
