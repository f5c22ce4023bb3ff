"""Where a limit's inverse reaches its bound: the limited variable's value there, composed
symbolically so that the admissible interval checks each inverse without the forward
solution's roots.

The kernel checks every inverse (the control at which a variable reaches a bound) by
computing the variable forward at that control: a bound may lie beyond the branch the
forward solution takes (a current past the maximum-power point maps back to the other
root). For the paper's packs that check cost a third of the kernel: twelve square roots per
step and design. Composed with the inverse, the forward root of a quadratic becomes the
square root of a perfect square, which SymPy writes as an absolute value: the same check,
exact, in a few multiplications.

The composition runs through the forward solution only where it is the one solution its
equations have (``unique``): there the forward value of a variable the inverse computed is
that variable again, so the forward code from the control up to it is left out (a converter's
two branches, for one). Where a block had several solutions (one chosen), the composition
goes through it, and that is where the roots cancel."""

from __future__ import annotations

import sympy as sp

from hessdsl.compile.solve import inline
from hessdsl.compile.symbolic import symbol

# functions that cost a call each in the generated code (the pieces of a kink do not)
_CHEAP = (sp.Piecewise, sp.Abs, sp.Min, sp.Max, sp.sign)


def unsafe_names(assignments, several: set[str]) -> set[str]:
    """The variables of ``assignments`` whose value depends on a block with several
    solutions (``several``): a value the inverse computed for them may be another root."""
    unsafe = set(several)
    for name, expr in assignments:
        if {str(s) for s in expr.free_symbols} & unsafe:
            unsafe.add(name)
    return unsafe


def reached_value(checked, post, keep: set[str], inverse, unsafe: set[str], forward):
    """The checked variable where the inverse (``inverse``: assignments from the bound to
    the control) reaches its bound, as an expression of the bound and the knowns; None
    where composing saves no function call (a root, an exponential, a Newton block) over
    ``forward``, the variable as the forward check computes it. ``post``: the forward
    assignments (``keep`` left as symbols)."""
    computed = {n for n, _ in inverse}
    stops = keep | {n for n, _ in post if n in computed and n not in unsafe}
    composed: dict = {}
    try:
        for name, expr in inverse:
            composed[symbol(name)] = expr.xreplace(composed)
        value = inline(checked, post, stops)
        reached = value.xreplace({s: composed[s] for s in value.free_symbols if s in composed})
        reached = _roots_of_squares(reached)
    except (TypeError, ValueError, sp.PolynomialError):  # e.g. a NaN branch in a comparison
        return None
    return reached if calls(reached) < calls(forward) else None


def _roots_of_squares(expr):
    """Every square root of a perfect square factored, which SymPy then writes as an
    absolute value (every symbol is real)."""
    return expr.replace(lambda e: e.is_Pow and e.exp in (sp.S.Half, -sp.S.Half),
                        lambda e: sp.Pow(sp.factor(e.base), e.exp))


def calls(expr) -> int:
    """The function calls the generated code makes for ``expr``: roots and other powers
    with a non-integer exponent, exp, log, tables, Newton blocks."""
    n = 0
    for e in sp.preorder_traversal(expr):
        if e.is_Pow and not e.exp.is_Integer:
            n += 1
        elif isinstance(e, sp.Function) and not isinstance(e, _CHEAP):
            n += 1
    return n
