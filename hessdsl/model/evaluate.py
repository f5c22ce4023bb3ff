"""Numeric evaluation of flat expressions with numpy, vectorised over design points.

Used for parameters (sizing rules like Np = ceil(E/(Ns*V_nom*Q)) differ per design), start
values and design constraints. No SymPy: this runs on every `hess run`, cached or not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Note
from hessdsl.lang import ast
from hessdsl.model import tables, units
from hessdsl.model.flat import FlatModel, FlatVar
from hessdsl.resources import stdlib_root

# ceil/floor treat values within this relative distance of an integer as that integer, so that
# decimal inputs round as written (paper-study §5: LFP at gamma = 0.77 gives exactly Np = 50).
INTEGER_TOLERANCE = 1e-9


def _snap(x):
    r = np.round(x)
    return np.where(np.abs(x - r) <= INTEGER_TOLERANCE * np.maximum(1.0, np.abs(r)), r, x)


_FUNCS = {
    "exp": np.exp, "log": np.log, "log10": np.log10, "sqrt": np.sqrt, "sin": np.sin,
    "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan,
    "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh, "asinh": np.arcsinh, "abs": np.abs,
    "sign": np.sign,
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


def constant_bounds(var: FlatVar):
    """(which, limit) for each `min`/`max` of ``var`` that is a constant: a validity bound
    (γ in [0, 1], E_tot ≥ 0). A bound that uses other parameters (P_avail ≥ P_design) is a
    design constraint instead, which some designs of a sweep may meet and others not."""
    out = []
    for which, expr in (("min", var.min), ("max", var.max)):
        if expr is not None and not references(expr):
            with np.errstate(all="ignore"):
                out.append((which, float(evaluate(expr, {}))))
    return out


def breaks(values, which: str, limit):
    """Where ``values`` lie outside the bound ``limit`` (a number or an array over designs;
    inclusive, as Modelica's min/max)."""
    values = np.asarray(values, dtype=float)
    slack = 1e-12 * np.abs(limit)  # rounding of the parameter arithmetic
    with np.errstate(invalid="ignore", over="ignore"):
        return values < limit - slack if which == "min" else values > limit + slack


def _bound_words(var: FlatVar, which: str, limit: float) -> tuple[str, str, Note]:
    """('below its minimum', '0 kW*h', the note at the declaration) for a broken bound."""
    bound = units.shown(limit, var.unit, var.span)
    word = "below its minimum" if which == "min" else "above its maximum"
    return word, bound, Note(var.span, f"'{var.name.rsplit('.', 1)[-1]}' is declared with "
                                       f"{which} = {bound} here")


def out_of_bounds(var: FlatVar, values, labels, span, what: str) -> list[Diagnostic]:
    """Values for ``var`` (a sweep, a command-line grid) outside its constant min/max: an
    error at ``span`` per bound, listing the values as the user wrote them."""
    problems = []
    for which, limit in constant_bounds(var):
        bad = [label for label, hit in zip(labels, breaks(values, which, limit), strict=True)
               if hit]
        if bad:
            listed = ", ".join(bad[:4]) + (f" … ({len(bad)} values)" if len(bad) > 4 else "")
            word, bound, declared = _bound_words(var, which, limit)
            problems.append(Diagnostic(
                span, f"{what} {'goes' if what.startswith('the sweep') else 'go'} {word} "
                      f"{bound}: {listed}",
                ("keep the values within the parameter's bounds",), notes=(declared,)))
    return problems


def bound_violations(flat: FlatModel, env: dict, given: dict) -> list[Diagnostic]:
    """Validity bounds that every design breaks: an error at the value the user wrote (the
    modifier in the study), with the declaration as a note, not an infeasible run. A value
    whose own inputs already break a bound is not reported again; swept parameters are checked
    at their sweep (see elaborate.check_value_sweeps). ``given`` maps the swept and
    overridden parameters to where the user gave them (a sweep, the command line)."""
    broken: set[str] = set()
    reported: set[tuple] = set()
    out = []
    for name in parameter_order(flat):
        var = flat.variables[name]
        if name in given or var.base_type not in ("Real", "Integer") or var.value is None:
            continue
        values = np.asarray(env[name], dtype=float)
        if var.base_type == "Integer" and not references(var.value) and values.size and \
                np.all(np.isfinite(values) & (values != np.round(values))):
            out.append(Diagnostic(var.value.span, f"'{name}' is an Integer, but its value is "
                                                  f"{values.flat[0]:g}",
                                  ("write a whole number",)))
            broken.add(name)
            continue
        for which, limit in constant_bounds(var):
            if not (values.size and np.all(breaks(values, which, limit))):
                continue
            broken.add(name)
            if references(var.value) & broken:
                continue  # follows from a parameter it uses, reported there
            where = var.value.span if var.value.span.line else var.span
            value = units.shown(float(values.flat[0]), var.unit, var.span) if \
                np.all(values == values.flat[0]) else "every swept value"
            word, bound, declared = _bound_words(var, which, limit)
            message = f"'{name}' = {value} is {word} {bound}"
            short = name.rsplit(".", 1)[-1]
            notes = [declared]
            causes = _user_values(flat, references(var.value), env, given)
            if _in_library(where.path) and causes:
                # computed in the library from values the user wrote: blame the first of them
                cause, cause_value, cause_span = causes[0]
                message += f": it follows from '{cause}' = {cause_value}"
                notes.insert(0, Note(where, f"'{short}' is computed here"))
                where = cause_span
            key = (where, short, which, limit)
            if key not in reported:  # hp.Ns and he.Ns broken by the same V_design: once
                reported.add(key)
                out.append(Diagnostic(where, message, notes=tuple(notes)))
    return out


def _user_values(flat: FlatModel, names: set[str], env: dict, given: dict):
    """(name, value, where) of the parameters the user wrote — in the study's own file, in a
    sweep or on the command line — that ``names`` depend on through the library's formulas:
    where a user looks first."""
    out, seen, stack = [], set(), [None]
    while stack:
        top = stack.pop()
        var = flat.variables.get(top) if top is not None else None
        if top is not None and (var.value is None or isinstance(var.value, ast.Str)):
            continue
        for ref in sorted(names if top is None else references(var.value)):
            dep = flat.variables.get(ref)
            if ref in seen or dep is None or not dep.is_parameter:
                continue
            seen.add(ref)
            value = np.asarray(env[ref], dtype=float).ravel()
            shown = units.shown(float(value[0]), dep.unit, dep.span) if \
                np.all(value == value[0]) else "the values given"
            if ref in given:
                out.append((ref, shown, given[ref]))
            elif dep.value is not None and not _in_library(dep.value.span.path):
                out.append((ref, shown, dep.value.span))
            elif dep.value is not None:
                stack.append(ref)
    return out


def _in_library(path: str) -> bool:
    """True for a file of the shipped standard library (what a user did not write)."""
    return Path(path).resolve().is_relative_to(stdlib_root().resolve())


def broken_assertions(flat: FlatModel, env: dict, n: int):
    """(assertion, the designs that break it) for each assert() some design breaks."""
    out = []
    for rule in flat.assertions:
        with np.errstate(all="ignore"):
            holds = np.broadcast_to(np.asarray(evaluate(rule.condition, env), dtype=bool), (n,))
        if not holds.all():
            out.append((rule, ~holds))
    return out


def assertion_violations(flat: FlatModel, env: dict, given: dict, n: int) -> list[Diagnostic]:
    """An assert() of the library that every design breaks: an error at the value the user
    wrote that it follows from (the rule and its message as a note); one that only some
    designs break makes those designs infeasible instead (solve.pmp)."""
    out = []
    for rule, broken in broken_assertions(flat, env, n):
        if not broken.all():
            continue
        causes = _user_values(flat, references(rule.condition), env, given)
        note = Note(rule.span, f"the rule of '{'.'.join(rule.owner) or flat.name}'")
        if causes:
            cause, value, where = causes[0]
            out.append(Diagnostic(where, f"{rule.message}: it fails with '{cause}' = {value}",
                                  notes=(note,)))
        else:
            out.append(Diagnostic(rule.span, rule.message))
    return out
