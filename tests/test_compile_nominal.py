"""Choices made on nominal values are recorded and re-judged for other values without SymPy:
the root of x² = a nearest the start value, and whether a sum with a square root cancels."""

from __future__ import annotations

import numpy as np
import sympy as sp

from hessdsl.compile.nominal import cancels, hold, nearest
from hessdsl.compile.solve import Judgements, Nominal, causalize
from hessdsl.compile.symbolic import symbol
from hessdsl.diagnostics import Span
from hessdsl.model.flat import FlatModel


def root_of_square(a: float, s: float):
    """x with x² = a, the root nearest the start value s (a parameter): (x, judgements)."""
    x, k, start = symbol("x"), symbol("a"), symbol("s")
    judgements = Judgements()
    env = Nominal({"a": np.array([a]), "s": np.array([s])}, judgements)
    [(name, expr)] = causalize([x**2 - k], [Span("t.hess", 1, 1)], ["x"], env, {"x": start}, "t")
    return float(sp.lambdify([k], expr)(a)), judgements.as_dict()


def test_the_root_nearest_the_start_value_is_chosen_and_judged_again():
    x, judged = root_of_square(4.0, 1.0)
    assert x == 2.0
    [check] = [c for c in judged["checks"] if c["kind"] == "nearest"]
    flat = FlatModel("t", "model")
    for a, s, same in [(4.0, 1.0, True), (9.0, 0.5, True), (4.0, -1.0, False),
                       (9.0, -3.0, False)]:
        assert hold(judged, flat, {"a": np.array([a]), "s": np.array([s])}) is same
        assert (root_of_square(a, s)[0] > 0) is same  # what compiling anew would choose


def test_judgements_are_the_compilers_tests():
    # the median distance over the designs, summed over the unknowns; the first on a tie
    assert nearest([[np.array([0.0, 1.0, 9.0])], [np.array([2.0, 2.0, 2.0])]], [0.0]) == 0
    assert nearest([[np.array([5.0, 5.0])], [np.array([1.0, np.nan])]], [0.0]) == 1
    assert nearest([[np.array([np.nan])], [np.array([np.nan])]], [0.0]) == 0
    # opposite signs at any design with finite, non-zero parts
    assert cancels(np.array([1.0, 2.0]), np.array([-1.0, 3.0])) is True
    assert cancels(np.array([1.0, np.nan]), np.array([1.0, -1.0])) is False
    assert cancels(np.array([0.0]), np.array([-1.0])) is False


def test_a_root_outside_the_declared_limits_is_taken_only_where_every_root_is():
    """x >= lo: the root nearest the start value -1 is -2, but the limit excludes it; the
    judgement holds while the limit excludes the same root and fails where it excludes none."""
    x, k, start, lo = symbol("x"), symbol("a"), symbol("s"), symbol("lo")
    judgements = Judgements()
    env = Nominal({"a": np.array([4.0]), "s": np.array([-1.0]), "lo": np.array([0.0])},
                  judgements)
    [(_, expr)] = causalize([x**2 - k], [Span("t.hess", 1, 1)], ["x"], env, {"x": start}, "t",
                            {"x": (lo, None)})
    assert float(sp.lambdify([k], expr)(4.0)) == 2.0
    judged, flat = judgements.as_dict(), FlatModel("t", "model")
    assert hold(judged, flat, {"a": np.array([9.0]), "s": np.array([-1.0]),
                               "lo": np.array([0.0])})
    assert not hold(judged, flat, {"a": np.array([4.0]), "s": np.array([-1.0]),
                                   "lo": np.array([-5.0])})
    # a limit broken by every root leaves the nearest
    assert nearest([[np.array([-2.0])], [np.array([2.0])]], [-1.0], [(5.0, None)]) == 0
