"""Where an objective's rate is convex in the control: a condition on the other knowns
(SymPy's boolean of their signs), found by the composition rules of disciplined convex
programming, or None where the rules cannot show it.

The kernel's minimiser looks for the least rate over every stationary point, the interval's
ends and the kink; where the rate is convex on its domain (every square root's argument
concave, so the domain is one interval) a control that is a minimum of the rate over the
whole domain and meets every limit is the minimum over the admissible interval as well, and
the interval need not be computed (compile/kernel_parts.interior_minimiser). The signs the
rules need (a factor's, a kink's slopes) are those of values known only during a step (a
pack's resistance, a converter's efficiency): the condition is evaluated there, and where it
does not hold the step takes the general minimiser.

Rules (``want`` +1 convex, -1 concave): a sum of terms of that curvature; a factor free of
the control times a term of that curvature (the factor >= 0) or of the other (<= 0); sqrt
and log of a concave term are concave; exp of a convex term is convex; the square and |.| of
an affine term are convex; a Piecewise of two pieces switching where an affine term changes
sign is convex where both pieces are, they meet there, and the slope rises across it.
"""

from __future__ import annotations

import sympy as sp

from hessdsl.compile.symbolic import linear_solution

CONVEX, CONCAVE = 1, -1


def convexity_condition(expr, var):
    """The condition (a SymPy boolean in the symbols of ``expr`` but ``var``) under which
    ``expr`` is convex in ``var`` on its domain; None where the rules do not show it."""
    cond = _need(expr, var, CONVEX)
    if cond is None or cond is sp.false:
        return None
    return cond


def _affine(e, var) -> bool:
    if var not in e.free_symbols:
        return True
    if e == var:
        return True
    if e.is_Add:
        return all(_affine(a, var) for a in e.args)
    if e.is_Mul:
        dep = [a for a in e.args if var in a.free_symbols]
        return len(dep) == 1 and _affine(dep[0], var)
    return False


def _both(*conds):
    if any(c is None for c in conds):
        return None
    return sp.And(*conds)


def _either(*conds):
    found = [c for c in conds if c is not None]
    return sp.Or(*found) if found else None


def _collected(e, var) -> list:
    """The terms of the sum ``e`` with the same part in ``var`` as one, their factors free of
    ``var`` added: ``V*f(u) + lam*f(u)`` is ``(V + lam)*f(u)``, convex where V + lam >= 0 (a
    charge-sustaining rate's co-state term, negative where V, positive, outweighs it), where
    the terms one by one need V >= 0 and lam >= 0."""
    factors: dict = {}
    for term in e.args:
        free, part = term.as_independent(var, as_Add=False)
        factors[part] = factors.get(part, 0) + free
    return [sp.Mul(f, part, evaluate=False) if part != 1 else f for part, f in factors.items()]


def _need(e, var, want: int):
    """The condition for ``e`` to have curvature ``want`` in ``var``; None: not shown."""
    if _affine(e, var):
        return sp.true
    if e.is_Add:
        return _both(*(_need(a, var, want) for a in _collected(e, var)))
    if e.is_Mul:
        dep = [a for a in e.args if var in a.free_symbols]
        if len(dep) != 1:
            return None
        factor = sp.Mul(*(a for a in e.args if var not in a.free_symbols))
        return _either(_both(_need(dep[0], var, want), factor >= 0),
                       _both(_need(dep[0], var, -want), factor <= 0))
    if e.is_Pow and var not in e.exp.free_symbols:
        base, p = e.base, e.exp
        if p == sp.Rational(1, 2) and want == CONCAVE:
            return _need(base, var, CONCAVE)
        if p == 2 and want == CONVEX and _affine(base, var):
            return sp.true
        return None
    if isinstance(e, sp.exp) and want == CONVEX:
        return _need(e.args[0], var, CONVEX)
    if isinstance(e, sp.log) and want == CONCAVE:
        return _need(e.args[0], var, CONCAVE)
    if isinstance(e, sp.Abs) and want == CONVEX and _affine(e.args[0], var):
        return sp.true
    if isinstance(e, sp.Piecewise):
        return _kink(e, var, want)
    return None


def _kink(e, var, want: int):
    """A Piecewise ``(a, g >= 0), (b, True)`` (or >, <, <=) with ``g`` affine in ``var``."""
    if len(e.args) != 2 or e.args[1].cond is not sp.true:
        return None
    (a, cond), (b, _) = e.args
    if not isinstance(cond, (sp.GreaterThan, sp.StrictGreaterThan, sp.LessThan,
                             sp.StrictLessThan)):
        return None
    g = cond.lhs - cond.rhs
    if isinstance(cond, (sp.LessThan, sp.StrictLessThan)):
        g = -g  # a holds where g >= 0
    if not _affine(g, var) or var not in g.free_symbols:
        return None
    u0 = linear_solution(g, var)  # where g changes sign
    if u0 is None:
        return None
    slope = sp.diff(g, var)
    if sp.simplify((a - b).subs(var, u0)) != 0:
        return None  # the pieces do not meet: a jump, not a kink
    rise = (sp.diff(a, var) - sp.diff(b, var)).subs(var, u0)  # a's slope less b's, at u0
    # a is the right-hand piece where g rises; convex: the right-hand slope is the larger
    turn = _either(sp.And(slope > 0, want * rise >= 0), sp.And(slope < 0, want * rise <= 0))
    return _both(_need(a, var, want), _need(b, var, want), turn)
