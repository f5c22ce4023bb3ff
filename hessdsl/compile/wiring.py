"""What the power-split solver cannot do with a topology's wiring, found from the structure
of its equations (no SymPy: `hess check` and `hess run` refuse alike, at the user's line).

The minimiser of one control searches the admissible interval for the least objective rate,
with kinks where a converter's bus power changes sign (the sign rule of HESS.Converters);
the rate is convex between them. Refused, since the result would silently ignore part of
the model:

- a control that changes none of the objective rates (it appears in no equation, or only in
  ones the rates do not depend on): there is nothing to choose it by;
- an `if` whose condition depends on the control and is not a converter's sign test
  (`P_bus >= 0`), and a table lookup whose arguments depend on the control: kinks or
  switching points elsewhere, between which the minimiser could miss the least rate.
"""

from __future__ import annotations

from hessdsl.compile.contract import Contract
from hessdsl.compile.objectives import Objective
from hessdsl.compile.system import System, build_system
from hessdsl.diagnostics import Diagnostic
from hessdsl.lang import ast
from hessdsl.model.evaluate import _children, references
from hessdsl.model.flat import FlatModel

SIGN_TESTS = ("<", "<=", ">", ">=")


def control_dependents(system: System, control: str) -> set[str]:
    """The control and every unknown whose value depends on it (through the sorted blocks)."""
    dependent = {control}
    for block in system.sort():
        used = set().union(*(system.incidence[i] for i in block.equations))
        if used & dependent:
            dependent |= set(block.unknowns)
    return dependent


def wiring_problems(flat: FlatModel, contract: Contract,
                    objectives: list[Objective]) -> list[Diagnostic]:
    if not contract.controls:
        return []
    system = build_system(flat, (contract.topology,))
    problems = []
    for control in contract.controls:
        dependent = control_dependents(system, control)
        name = control.rsplit(".", 1)[-1]
        if not any(references(o.rate) & dependent for o in objectives):
            problems.append(Diagnostic(
                flat.variables[control].span,
                f"the control '{name}' changes none of the objective rates "
                f"({', '.join(o.name for o in objectives)}): there is nothing to choose it by",
                ("a control is an input of the topology that no equation sets; use it in the "
                 "wiring (e.g. a converter's P_bus = " + name + ") or remove it",)))
            continue
        for eq in system.equations:
            for node in _nodes(eq.lhs) + _nodes(eq.rhs):
                problems += _kink(node, dependent, contract, name)
    return problems


def _kink(node: ast.Expr, dependent: set[str], contract: Contract,
          control: str) -> list[Diagnostic]:
    if isinstance(node, ast.If):
        return [Diagnostic(cond.span, f"an `if` on the control '{control}' that is not a "
                                      "converter's sign test",
                           ("the minimiser handles the kink where a converter's P_bus changes "
                            "sign (`if P_bus >= 0 then ...`, HESS.Converters.DCDC); a "
                            "switching point elsewhere could hide the least rate",))
                for cond, _ in node.branches
                if references(cond) & dependent and not _sign_test(cond, contract)]
    if isinstance(node, ast.Table) and set().union(*map(references, node.args)) & dependent:
        return [Diagnostic(node.span, f"a table lookup that depends on the control '{control}'",
                           ("its breakpoints are kinks the minimiser does not know; a table "
                            "may depend on the states (SoC, temperature) and parameters",))]
    return []


def _sign_test(cond: ast.Expr, contract: Contract) -> bool:
    """`<converter>.P_bus >= 0` (or <, <=, >, either way round)."""
    if not (isinstance(cond, ast.Binary) and cond.op in SIGN_TESTS):
        return False
    buses = {f"{c}.P_bus" for c in contract.converters}
    for var, zero in ((cond.left, cond.right), (cond.right, cond.left)):
        if isinstance(var, ast.Ref) and var.name[0] in buses and \
                isinstance(zero, ast.Num) and zero.value == 0:
            return True
    return False


def _nodes(e: ast.Expr) -> list[ast.Expr]:
    """``e`` and every expression below it."""
    return [e] + [n for child in _children(e) for n in _nodes(child)]
