"""The equation system of one simulated component: knowns, unknowns, incidence, sorting.

A component `hess` of a study is simulated on its own: its parameters (anywhere in the
study), its own `input`s and its states are known; every other variable below it, and the
derivative of each state, is an unknown. SymPy is not needed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hessdsl.compile.causal import Block, sort_equations
from hessdsl.diagnostics import Diagnostic, HessError, Note, Span
from hessdsl.lang import ast, printer
from hessdsl.model.evaluate import references
from hessdsl.model.flat import FlatEquation, FlatModel


def der_name(state: str) -> str:
    return f"der({state})"


def _ders(e: ast.Expr) -> set[str]:
    if isinstance(e, ast.Call) and e.func[0] == "der":
        return {der_name(e.args[0].name[0])}
    out: set[str] = set()
    for child in (getattr(e, "operand", None), getattr(e, "left", None),
                  getattr(e, "right", None), getattr(e, "otherwise", None)):
        if child is not None:
            out |= _ders(child)
    if isinstance(e, ast.If):
        for c, v in e.branches:
            out |= _ders(c) | _ders(v)
    if isinstance(e, ast.Call) and e.func[0] != "der":
        for a in e.args:
            out |= _ders(a)
    return out


def equation_names(eq: FlatEquation) -> set[str]:
    """Variables and derivatives an equation mentions (der(x) counts as 'der(x)', not x)."""
    names = set()
    for side in (eq.lhs, eq.rhs):
        names |= _ders(side) | _refs_outside_der(side)
    return names


def _refs_outside_der(e: ast.Expr) -> set[str]:
    if isinstance(e, ast.Call) and e.func[0] == "der":
        return set()
    if isinstance(e, ast.Ref):
        return {e.name[0]}
    out: set[str] = set()
    if isinstance(e, ast.Unary):
        return _refs_outside_der(e.operand)
    if isinstance(e, ast.Binary):
        return _refs_outside_der(e.left) | _refs_outside_der(e.right)
    if isinstance(e, ast.If):
        for c, v in e.branches:
            out |= _refs_outside_der(c) | _refs_outside_der(v)
        return out | _refs_outside_der(e.otherwise)
    if isinstance(e, ast.Call):
        for a in e.args:
            out |= _refs_outside_der(a)
    return out


def _under(owner: tuple[str, ...], root: tuple[str, ...]) -> bool:
    return owner[: len(root)] == root


@dataclass
class System:
    name: str
    root: tuple[str, ...]
    parameters: list[str]
    inputs: list[str]
    states: list[str]
    unknowns: list[str]
    equations: list[FlatEquation]
    incidence: list[set[str]] = field(default_factory=list)
    spans: dict[str, Span] = field(default_factory=dict)  # where each variable is declared

    @property
    def knowns(self) -> list[str]:
        return self.parameters + self.inputs + self.states

    def sort(self, swap: dict[str, str] | None = None) -> list[Block]:
        """Blocks in solving order; ``swap`` {known: unknown} solves an inverse problem."""
        unknowns = list(self.unknowns)
        if swap:
            for known, unknown in swap.items():
                unknowns.remove(unknown)
                unknowns.append(known)
        return sort_equations(self.incidence, unknowns, [e.span for e in self.equations],
                              self.name, [f"equation at line {e.span.line}"
                                          for e in self.equations], self.spans)


def build_system(flat: FlatModel, root: tuple[str, ...] = ()) -> System:
    variables = [v for v in flat.variables.values() if _under(v.owner, root)]
    equations = [e for e in flat.equations if _under(e.owner, root)]
    parameters = sorted(v.name for v in flat.variables.values() if v.is_parameter)
    inputs = [v.name for v in variables if v.variability == "input" and v.owner == root]
    states = [v.name for v in variables if v.is_state]
    unknowns = [v.name for v in variables if not v.is_parameter and v.name not in inputs
                and v.name not in states and v.base_type in ("Real", "Integer")]
    unknowns += [der_name(s) for s in states]
    _refuse_repeated(equations)
    system = System(".".join(root) or flat.name, root, parameters, inputs, states, unknowns,
                    equations)
    system.incidence = [equation_names(e) for e in equations]
    system.spans = {v.name: v.span for v in variables}
    system.spans.update({der_name(s): flat.variables[s].span for s in states})
    return system


def _refuse_repeated(equations: list[FlatEquation]) -> None:
    """An equation written twice (a copied line) over-determines the model; say so at the copy
    instead of letting the matching pick some other equation as the surplus one."""
    first: dict[tuple, FlatEquation] = {}
    problems: dict[Span, Diagnostic] = {}
    for eq in equations:
        key = (eq.owner, printer.expr(eq.lhs), printer.expr(eq.rhs))
        same = first.get(key) or first.get((key[0], key[2], key[1]))
        if same is None:
            first[key] = eq
        elif eq.span not in problems:
            problems[eq.span] = Diagnostic(
                eq.span, f"this equation repeats the one at line {same.span.line}",
                ("remove one of them: each equation determines one unknown",),
                notes=(Note(same.span, "the same equation"),))
    if problems:
        raise HessError(list(problems.values()))


def summary(system: System) -> str:
    return (f"{len(system.equations)} equations, {len(system.unknowns)} unknowns, "
            f"{len(system.states)} states, {len(system.inputs)} inputs")


__all__ = ["System", "build_system", "summary", "der_name", "references"]
