"""The elaborated (flat) model: every name resolved to a dotted variable, every literal in SI.

Expressions keep the AST node classes, with two conventions: a `Ref` names exactly one flat
variable by its full dotted name (a 1-tuple), and a `Num` holds its SI value (its `unit` is
dropped). Dimensions were checked on the way in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hessdsl.diagnostics import Span
from hessdsl.lang import ast
from hessdsl.model.units import Dims


@dataclass
class FlatVar:
    name: str
    variability: str  # constant | parameter | input | variable
    base_type: str  # Real | Integer | Boolean | String
    dims: Dims | None  # None for String/Boolean
    unit: str  # declared display unit text ("" when dimensionless)
    owner: tuple[str, ...]  # instance path that declares it ("hess", "hp")
    span: Span
    description: str | None = None
    value: ast.Expr | None = None  # binding (resolved); strings stay ast.Str
    value_file: str | None = None  # file the binding was written in (relative paths)
    start: ast.Expr | None = None
    min: ast.Expr | None = None
    max: ast.Expr | None = None
    is_state: bool = False
    limit_notes: dict[str, str] = field(default_factory=dict)  # "max": "motor power limit"

    @property
    def is_parameter(self) -> bool:
        return self.variability in ("constant", "parameter")


@dataclass
class FlatAssert:
    """A rule on parameters (resolved), checked for every design point."""

    condition: ast.Expr
    message: str
    span: Span
    owner: tuple[str, ...]


@dataclass
class FlatObjective:
    """An objective, resolved: J = fixed + (distance / cycle distance) * integral of rate dt
    (without distance, fixed + the integral). ``name`` is a model's declared name, None for
    what a study writes; a study that names a declared objective has ``refers_to`` instead of
    a rate. ``sustained``: the stores whose own `sustained` parameter is true end the cycle
    at their start state of charge."""

    name: str | None
    owner: tuple[str, ...]  # instance path that declares it ("hess"); () for a study's
    rate: ast.Expr | None
    dims: Dims | None  # of the rate
    span: Span
    fixed: ast.Expr | None = None
    distance: ast.Expr | None = None
    sustained: bool = False
    text: str = ""  # as written
    description: str | None = None
    refers_to: str | None = None


@dataclass
class FlatEquation:
    lhs: ast.Expr
    rhs: ast.Expr
    span: Span
    owner: tuple[str, ...]
    description: str | None = None


@dataclass
class Sweep:
    path: str  # dotted
    kind: str  # "class" or "value"
    values: list  # ClassEntry list, or SI floats
    labels: list[str]
    span: Span


@dataclass
class FlatModel:
    name: str  # qualified class name
    kind: str  # model | study | record ...
    variables: dict[str, FlatVar] = field(default_factory=dict)
    equations: list[FlatEquation] = field(default_factory=list)
    initial_equations: list[FlatEquation] = field(default_factory=list)
    assertions: list[FlatAssert] = field(default_factory=list)
    objectives: list[FlatObjective] = field(default_factory=list)  # declared by the models
    study_objective: FlatObjective | None = None  # what the study minimises
    sustain: list[tuple[str, Span]] = field(default_factory=list)  # `sustain hess.hp;`
    components: dict[str, str] = field(default_factory=dict)  # instance path -> class qname
    component_bases: dict[str, tuple[str, ...]] = field(default_factory=dict)  # path -> all bases
    partial: bool = False
    span: Span | None = None
    # parameters that set an array size or index: fixed when the model is built, not sweepable
    structural: set[str] = field(default_factory=set)
    # flows of the top model's own connectors: set where a user connects the model
    boundary_flows: list[str] = field(default_factory=list)

    def parameters(self) -> list[FlatVar]:
        return [v for v in self.variables.values() if v.is_parameter]

    def states(self) -> list[FlatVar]:
        return [v for v in self.variables.values() if v.is_state]
