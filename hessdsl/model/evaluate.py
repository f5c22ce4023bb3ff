"""Numeric evaluation of flat expressions with numpy, vectorised over design points.

Used for parameters (sizing rules like Np = ceil(E/(Ns*V_nom*Q)) differ per design), start
values and design constraints. No SymPy: this runs on every `hess run`, cached or not.
"""

from __future__ import annotations

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.lang import ast
from hessdsl.model import tables
from hessdsl.model.flat import FlatModel

# ceil/floor treat values within this relative distance of an integer as that integer, so that
# decimal inputs round as written (paper-study §5: LFP at gamma = 0.77 gives exactly Np = 50).
INTEGER_TOLERANCE = 1e-9


def _snap(x):
    r = np.round(x)
    return np.where(np.abs(x - r) <= INTEGER_TOLERANCE * np.maximum(1.0, np.abs(r)), r, x)


_FUNCS = {
    "exp": np.exp, "log": np.log, "log10": np.log10, "sqrt": np.sqrt, "sin": np.sin,
    "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan,
    "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh, "abs": np.abs, "sign": np.sign,
    "ceil": lambda x: np.ceil(_snap(x)), "floor": lambda x: np.floor(_snap(x)),
    "min": np.minimum, "max": np.maximum,
}
_OPS = {
    "+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide, "^": np.power,
    "<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal,
    "==": np.equal, "<>": np.not_equal, "and": np.logical_and, "or": np.logical_or,
}


def evaluate(e: ast.Expr, env: dict):
    """Value of ``e`` with names looked up in ``env`` (arrays broadcast over designs)."""
    if isinstance(e, ast.Num):
        return e.value
    if isinstance(e, ast.Bool):
        return e.value
    if isinstance(e, ast.Str):
        return e.value
    if isinstance(e, ast.Ref):
        return env[e.name[0]]
    if isinstance(e, ast.Unary):
        x = evaluate(e.operand, env)
        return np.logical_not(x) if e.op == "not" else (-x if e.op == "-" else x)
    if isinstance(e, ast.Binary):
        return _OPS[e.op](evaluate(e.left, env), evaluate(e.right, env))
    if isinstance(e, ast.If):
        out = evaluate(e.otherwise, env)
        for cond, value in reversed(e.branches):
            out = np.where(evaluate(cond, env), evaluate(value, env), out)
        return out
    if isinstance(e, ast.Table):
        return tables.lookup(e, *[evaluate(a, env) for a in e.args])
    if isinstance(e, ast.Call):
        return _FUNCS[e.func[0]](*[evaluate(a, env) for a in e.args])
    raise TypeError(f"cannot evaluate {type(e).__name__}")


def references(e: ast.Expr) -> set[str]:
    """Flat variable names an expression uses."""
    if isinstance(e, ast.Ref):
        return {e.name[0]}
    out: set[str] = set()
    for child in _children(e):
        out |= references(child)
    return out


def _children(e):
    if isinstance(e, ast.Unary):
        return (e.operand,)
    if isinstance(e, ast.Binary):
        return (e.left, e.right)
    if isinstance(e, ast.If):
        return tuple(x for b in e.branches for x in b) + (e.otherwise,)
    if isinstance(e, ast.Call):
        return e.args
    return ()


def parameter_order(flat: FlatModel) -> list[str]:
    """Parameters sorted so that each comes after the ones its value uses."""
    params = {v.name: v for v in flat.variables.values() if v.is_parameter}
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, stack: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = stack[stack.index(name):] + [name]
            raise HessError(Diagnostic(params[name].span, "parameters depend on each other in a "
                                                          "cycle: " + " -> ".join(cycle)))
        state[name] = 1
        v = params[name]
        if v.value is not None and not isinstance(v.value, ast.Str):
            for ref in sorted(references(v.value)):
                if ref in params:
                    visit(ref, stack + [name])
                else:
                    raise HessError(Diagnostic(
                        v.value.span, f"the value of parameter '{name}' uses '{ref}', which is "
                                      f"a {flat.variables[ref].variability}",
                        ("parameters can only depend on parameters",)))
        state[name] = 2
        order.append(name)

    for name in sorted(params):
        visit(name, [])
    return order


def evaluate_parameters(flat: FlatModel, overrides: dict[str, np.ndarray], n: int) -> dict:
    """All parameter values as arrays of length n (strings stay strings)."""
    env: dict = {}
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name in parameter_order(flat):
            v = flat.variables[name]
            if name in overrides:
                env[name] = np.asarray(overrides[name], dtype=float)
            elif isinstance(v.value, ast.Str):
                env[name] = v.value.value
            elif v.value is None:
                env[name] = np.full(n, np.nan)
            else:
                env[name] = np.broadcast_to(np.asarray(evaluate(v.value, env), dtype=float),
                                            (n,)).copy()
    return env
