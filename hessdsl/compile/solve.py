"""Solve sorted blocks with SymPy into explicit assignments.

Each block (one equation, or an algebraic loop) is solved for its unknowns in closed form.
When a block has several solutions (the quadratic P = (Voc - R*I)*I has two), the compiler
takes the one nearest the unknowns' start values (default 0) at the nominal point: knowns at
their start values, over all design points (median distance), among the solutions within
the unknowns' declared min/max there. Piecewise solutions that are
each valid on a region are merged into one.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from hessdsl.compile.causal import sort_equations
from hessdsl.compile.symbolic import symbol
from hessdsl.diagnostics import Diagnostic, HessError, Span


def _merge_piecewise(solutions):
    """[Piecewise((a, c1), (nan, True)), Piecewise((b, c2), (nan, True))] → one Piecewise."""
    if len(solutions) > 1 and all(isinstance(s, sp.Piecewise) for s in solutions):
        pieces = []
        for s in solutions:
            for expr, cond in s.args:
                if expr is sp.nan or expr == sp.nan:
                    continue
                pieces.append((expr, cond))
        if pieces:
            return [sp.Piecewise(*pieces, (sp.nan, True))]
    return solutions


def _linear_solution(residual, u):
    """u when the residual is linear in u (keeps the expression as the user wrote it)."""
    slope = sp.diff(residual, u)
    if u in slope.free_symbols or slope == 0 or slope.has(sp.Piecewise, sp.Derivative):
        return None
    rest = residual.subs(u, 0)
    return -rest if slope == 1 else (rest if slope == -1 else -rest / slope)


def _without_cancellation(expr, env: dict):
    """a + c*sqrt(b) → (a² - c²b)/(a - c*sqrt(b)) with the numerator simplified, where a and
    c*sqrt(b) have opposite signs at the nominal values ``env``.

    The smaller root of a quadratic, as SymPy writes it (Voc/2R - sqrt(Voc² - 4RP)/2R),
    subtracts two nearly equal numbers when P is small: 1e-8 relative error at 1 W on a
    400 V pack. The rationalised form has no cancellation (1e-16). The larger root (same
    signs) is left alone: rationalised, its denominator would cancel (0/0 at P = 0)."""
    if not expr.is_Add:
        return expr
    split = _sqrt_term(expr, env)
    if split is None:
        return expr
    rest, root = split
    numerator = sp.factor(sp.expand(rest**2 - root**2))
    if numerator.count_ops() > rest.count_ops() + root.count_ops():
        return expr  # no simplification happened: keep the form the user can read
    return numerator / (rest - root)


def _sqrt_term(expr, env: dict):
    """(a, c*sqrt(b)) of a sum a + c*sqrt(b) whose two parts have opposite signs at the
    nominal values (they cancel); None otherwise."""
    roots = [t for t in expr.args
             if any(f.is_Pow and f.exp == sp.Rational(1, 2) for f in sp.Mul.make_args(t))]
    if len(roots) != 1:
        return None
    root = roots[0]
    rest = expr - root
    with np.errstate(all="ignore"):
        signs = np.sign(_numeric(rest, env)) * np.sign(_numeric(root, env))
    # designs where the terms are not finite (a store that does not exist: Np = 0) or zero say
    # nothing; judging by them made the form depend on which designs compiled the code first
    known = np.isfinite(signs) & (signs != 0)
    if not known.any():
        return None
    return None if np.all(signs[known] > 0) else (rest, root)


def _numeric(expr, env: dict):
    free = sorted(expr.free_symbols, key=str)
    fn = sp.lambdify(free, expr, modules="numpy")
    with np.errstate(all="ignore"):
        return np.asarray(fn(*[env.get(str(s), np.nan) for s in free]), dtype=float)


def _choose(candidates: list[dict], unknowns: list[sp.Symbol], env: dict, start: dict,
            limits: dict):
    """The candidate nearest the start values, among those whose every unknown lies within
    its declared min/max at the nominal point (median over the designs): a root the model's
    limits exclude (the low-voltage root of a parallel circuit, V = 0) is taken only where
    every candidate is excluded. Distance alone favoured V = 0 over a bus voltage of 400 V."""
    if len(candidates) == 1:
        return candidates[0]
    best, best_score = None, (np.inf, np.inf)
    for cand in candidates:
        outside, score = 0, 0.0
        for u in unknowns:
            value = _numeric(cand[u], env)
            with np.errstate(all="ignore"):
                dist = np.abs(value - start.get(str(u), 0.0))
            finite = dist[np.isfinite(dist)] if dist.ndim else dist[None][np.isfinite(dist)]
            score += float(np.median(finite)) if finite.size else np.inf
            outside += _outside(value, *limits.get(str(u), (None, None)))
        if (outside, score) < best_score:
            best, best_score = cand, (outside, score)
    return best if best is not None else candidates[0]


def _outside(value, lo, hi) -> bool:
    """Whether most designs' ``value`` lie beyond a bound (None: no bound)."""
    bounds = [(np.asarray(b, dtype=float), sign) for b, sign in ((lo, -1.0), (hi, 1.0))
              if b is not None]
    with np.errstate(all="ignore"):
        value = np.broadcast_arrays(np.atleast_1d(value), *[b for b, _ in bounds])[0]
        beyond = np.zeros(value.shape, dtype=bool)
        for bound, sign in bounds:
            beyond |= sign * (value - bound) > 1e-9 * (1.0 + np.abs(bound))
        known = np.isfinite(value)
    return bool(known.any() and np.mean(beyond[known]) > 0.5)


def causalize(residuals: list, spans: list[Span], unknowns: list[str], env: dict,
              start: dict, model: str, limits: dict | None = None) -> list[tuple[str, sp.Expr]]:
    """Explicit assignments [(name, expr)] solving residual = 0 for the unknowns, in order.

    ``env`` holds nominal numeric values of the knowns and is extended with the nominal
    value of each solved unknown (used to pick among several solutions, with ``limits``:
    name -> (min, max) at the nominal point, None where not declared)."""
    unknown_set = set(unknowns)
    incidence = [{str(s) for s in r.free_symbols} & unknown_set for r in residuals]
    blocks = sort_equations(incidence, unknowns, spans, model)
    assignments: list[tuple[str, sp.Expr]] = []
    for block in blocks:
        eqs = [residuals[i] for i in block.equations]
        syms = [symbol(u) for u in block.unknowns]
        try:
            explicit = _linear_solution(eqs[0], syms[0]) if len(eqs) == 1 else None
            if explicit is not None:
                candidates = [{syms[0]: explicit}]
            elif len(eqs) == 1:
                sols = _merge_piecewise(sp.solve(eqs[0], syms[0]))
                candidates = [{syms[0]: s} for s in sols]
            else:
                candidates = sp.solve(eqs, syms, dict=True)
        except (NotImplementedError, ValueError, TypeError) as err:
            raise HessError(Diagnostic(spans[block.equations[0]],
                                       f"cannot solve for {', '.join(block.unknowns)} in closed "
                                       f"form ({type(err).__name__})",
                                       ("rewrite the equation so the unknown can be isolated",))
                           ) from None
        candidates = [c for c in candidates if all(u in c for u in syms)]
        if not candidates:
            raise HessError(Diagnostic(spans[block.equations[0]],
                                       f"no solution for {', '.join(block.unknowns)}",
                                       ("check the equation: it may be contradictory",)))
        chosen = _choose(candidates, syms, env, start, limits or {})
        for u in syms:
            expr = chosen[u] if explicit is not None else _without_cancellation(chosen[u], env)
            assignments.append((str(u), expr))
            env[str(u)] = _numeric(expr, env)
    return assignments


def prune(assignments: list[tuple[str, sp.Expr]], outputs: list[str]):
    """Only the assignments the outputs need, in the original order."""
    needed = set(outputs)
    keep = []
    for name, expr in reversed(assignments):
        if name in needed:
            keep.append((name, expr))
            needed |= {str(s) for s in expr.free_symbols}
    return list(reversed(keep))


def inline(expr: sp.Expr, assignments: list[tuple[str, sp.Expr]], keep: set[str]) -> sp.Expr:
    """Substitute assignments into ``expr`` except those named in ``keep`` (left as symbols)."""
    table = {symbol(n): e for n, e in assignments if n not in keep}
    for _ in range(len(assignments) + 1):
        new = expr.xreplace(table)
        if new == expr:
            return expr
        expr = new
    return expr
