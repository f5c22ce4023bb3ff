"""The nominal values the compiler judges forms by, and its judgements re-made without SymPy.

A few forms of the generated code are chosen by numbers, not by the equations alone: which
root of a quadratic is nearest the unknown's start value within its declared limits, whether
a sum with a square root cancels (and is rationalised); and the start values and limits a
Newton iteration of a loop without closed form has in its code (`declared`). (The stores
whose currents carry a co-state are part of the cache key: compile/study.) The numbers are
the knowns at their nominal values (parameters over all designs, states and inputs at their
start values).
Generated code is cached by the equations' structure (compile/structure), so each judgement
is stored with the code: the quantities it was made on, as generated numpy over the knowns,
and its outcome. Code loaded for other values is used only when every judgement comes out the
same for them (`hold`); otherwise that combination is recompiled. The tests themselves
(`nearest`, `cancels`) are the compiler's (compile/solve calls them).
"""

from __future__ import annotations

import numpy as np

from hessdsl.compile.codegen import load_functions
from hessdsl.model.evaluate import evaluate
from hessdsl.model.flat import FlatModel

ABSENT = "#absent"  # a name the compiler's environment lacked: judged as NaN
START = "#start"  # suffix: the start value of an unknown, a known of the judgements


def start_name(name: str) -> str:
    return name + START


def start_value(flat: FlatModel, name: str, env: dict):
    """A state's or an input's nominal value: its start value (0 without one)."""
    var = flat.variables[name]
    return evaluate(var.start, env) if var.start is not None else 0.0


def nominal_env(flat: FlatModel, system, params: dict) -> dict:
    """Knowns at their start values (inputs 0) over all designs: where forms are judged."""
    env = dict(params)
    for name in [*system.states, *system.inputs]:
        env[name] = start_value(flat, name, env)
    return env


def nearest(values: list[list], starts: list, limits: list | None = None) -> int:
    """Index of the candidate solution nearest the start values, among those whose every
    unknown lies within its ``limits`` ((min, max) per unknown, None where not declared) for
    most designs: per unknown, the median over the designs (where finite) of the distance to
    its start value, summed; fewer unknowns outside their limits first; the first candidate
    on a tie or when no distance is finite."""
    limits = limits or [(None, None)] * len(starts)
    best, best_score = 0, (np.inf, np.inf)
    for i, candidate in enumerate(values):
        score, outside = 0.0, 0
        for value, start, (lo, hi) in zip(candidate, starts, limits, strict=True):
            with np.errstate(all="ignore"):
                dist = np.atleast_1d(np.abs(np.asarray(value, dtype=float) - start))
            finite = np.sort(dist[np.isfinite(dist)])
            # the median as np.median computes it, without its NaN checks (a third of a
            # cached run's time before solving)
            score += float((finite[(finite.size - 1) // 2] + finite[finite.size // 2]) / 2) \
                if finite.size else np.inf
            outside += _outside(value, lo, hi)
        if (outside, score) < best_score:
            best, best_score = i, (outside, score)
    return best


def _outside(value, lo, hi) -> bool:
    """Whether most designs' ``value`` lie beyond a bound (None: no bound)."""
    bounds = [(np.asarray(b, dtype=float), sign) for b, sign in ((lo, -1.0), (hi, 1.0))
              if b is not None]
    if not bounds:
        return False
    with np.errstate(all="ignore"):
        value = np.broadcast_arrays(np.atleast_1d(np.asarray(value, dtype=float)),
                                    *[b for b, _ in bounds])[0]
        beyond = np.zeros(value.shape, dtype=bool)
        for bound, sign in bounds:
            beyond |= sign * (value - bound) > 1e-9 * (1.0 + np.abs(bound))
        known = np.isfinite(value)
    return bool(known.any() and np.mean(beyond[known]) > 0.5)


def cancels(rest, root) -> bool:
    """Whether a + c*sqrt(b) subtracts: its parts have opposite signs at some design. Designs
    where the terms are not finite (a store that does not exist: Np = 0) or zero say nothing;
    judging by them made the form depend on which designs compiled the code first."""
    with np.errstate(all="ignore"):
        signs = np.atleast_1d(np.sign(np.asarray(rest, dtype=float)) *
                              np.sign(np.asarray(root, dtype=float)))
    known = np.isfinite(signs) & (signs != 0)
    return bool(known.any()) and not bool(np.all(signs[known] > 0))


def _declares(flat: FlatModel, check: dict, env: dict, quantities: dict) -> bool:
    """Whether the model declares the start value or limit a Newton iteration was generated
    with (compile/solve): the same presence, and the same value at every design."""
    var = flat.variables.get(check["variable"])
    expr = None if var is None else getattr(var, check["attribute"])
    if (expr is not None) != check["given"]:
        return False
    if check["value"] is None:
        return True
    try:
        with np.errstate(all="ignore"):
            now = np.asarray(evaluate(expr, env), dtype=float)
    except KeyError:  # an expression of variables: not judged by parameters, so compile anew
        return False
    return bool(np.allclose(now, quantities[check["value"]], rtol=1e-12, atol=0,
                            equal_nan=True))


def hold(judged: dict, flat: FlatModel, params: dict) -> bool:
    """Whether every judgement recorded with cached code comes out the same for ``params``."""
    quantities = {}
    env = dict(params, **{ABSENT: np.nan})
    if judged["source"]:
        for name in judged["args"]:
            if name.endswith(START):
                env[name] = start_value(flat, name.removesuffix(START), env)
            elif name not in env:
                env[name] = start_value(flat, name, env) if name in flat.variables else np.nan
        fn = load_functions(judged["source"])["judged"]
        with np.errstate(all="ignore"):
            quantities = dict(zip(judged["outputs"], fn(*[env[a] for a in judged["args"]]),
                                  strict=True))
    for check in judged["checks"]:
        kind = check["kind"]
        if kind == "nearest":
            found = nearest([[quantities[q] for q in c] for c in check["values"]],
                            [quantities[q] for q in check["starts"]],
                            [[None if q is None else quantities[q] for q in pair]
                             for pair in check["limits"]])
            if found != check["chosen"]:
                return False
        elif kind == "cancels":
            if cancels(quantities[check["rest"]], quantities[check["root"]]) != check["found"]:
                return False
        elif kind == "declared":
            if not _declares(flat, check, env, quantities):
                return False
        else:
            return False  # written by another version: judged by rules this one lacks
    return True
