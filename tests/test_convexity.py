"""compile/convexity: the conditions under which a rate is convex in the control, checked
against second differences of the function itself on a grid of its domain."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from hessdsl.compile.convexity import convexity_condition

u = sp.Symbol("u", real=True)
a, b, c, eta = sp.symbols("a b c eta", real=True)


def _holds(cond, values: dict) -> bool:
    return bool(cond.subs(values)) if cond is not sp.true else True


def _second_differences(expr, values: dict, lo: float, hi: float) -> np.ndarray:
    """f(x - h) - 2 f(x) + f(x + h) over the points of [lo, hi] where f is finite at all three."""
    f = sp.lambdify(u, expr.subs(values), "numpy")
    x = np.linspace(lo, hi, 4001)
    with np.errstate(invalid="ignore", divide="ignore"):
        y = np.asarray(f(x), dtype=complex) * np.ones_like(x)
    y = np.where(np.abs(y.imag) > 0, np.nan, y.real)
    d2 = y[:-2] - 2 * y[1:-1] + y[2:]
    return d2[np.isfinite(d2)]


# the paper's kinds of terms: a converter's kink, a pack's current as a power's root, ageing
CONVERTER = sp.Piecewise((u / eta, u >= 0), (u * eta, True))
CURRENT = (a - sp.sqrt(a**2 - 4 * b * CONVERTER)) / (2 * b)


@pytest.mark.parametrize("expr, convex", [
    (u**2 + 3 * u, True),
    (sp.exp(2 * u), True),
    (sp.Abs(u - 1), True),
    (-sp.sqrt(1 + u), True),
    (sp.sqrt(1 + u), False),
    (u**3, False),
    (sp.sin(u), False),
    (sp.log(1 + u), False),
    (1 / (1 + u), False),       # convex where 1 + u > 0 only: the rules do not show it
    (u * sp.exp(u), False),     # a product of two terms in u
])
def test_constant_expressions(expr, convex):
    cond = convexity_condition(expr, u)
    assert (cond is sp.true) == convex, cond
    assert convex or cond is None


def test_a_factor_of_unknown_sign_is_a_condition_on_it():
    cond = convexity_condition(c * u**2, u)
    assert _holds(cond, {c: 2.0}) and not _holds(cond, {c: -2.0})
    # -sqrt is convex, sqrt concave: c * sqrt(1 + u) is convex where c <= 0
    cond = convexity_condition(c * sp.sqrt(1 + u), u)
    assert _holds(cond, {c: -1.0}) and not _holds(cond, {c: 1.0})


@pytest.mark.parametrize("eta_value, convex", [(0.95, True), (1.05, False)])
def test_a_converter_kink_is_convex_where_the_slope_rises(eta_value, convex):
    """u/eta for u >= 0, u*eta below: the slope rises across 0 where eta <= 1; a pack's current
    through it, (a - sqrt(a^2 - 4 b P)) / 2b, is convex for b > 0 then, and the grid's second
    differences say the same (a midpoint above its chord where the condition fails)."""
    cond = convexity_condition(CURRENT, u)
    values = {a: 3.7, b: 0.02, eta: eta_value}
    assert _holds(cond, values) == convex
    d2 = _second_differences(CURRENT, values, -60.0, 60.0)
    assert d2.size > 3000
    if convex:
        assert d2.min() >= -1e-12
    else:
        assert d2.min() < -1e-6


def test_a_negative_resistance_breaks_it():
    cond = convexity_condition(CURRENT, u)
    assert not _holds(cond, {a: 3.7, b: -0.02, eta: 0.95})


def test_a_jump_is_not_a_kink():
    jump = sp.Piecewise((u + 1, u >= 0), (u, True))
    assert convexity_condition(jump, u) is None


@pytest.mark.parametrize("seed", range(5))
def test_random_conditions_agree_with_second_differences(seed):
    """Sums of the paper's terms with random signs and values: wherever the condition holds,
    no second difference on the domain is negative."""
    rng = np.random.default_rng(seed)
    k = sp.symbols("k0:3", real=True)
    expr = k[0] * CURRENT + k[1] * sp.exp(k[2] * u) + u**2 / 100
    cond = convexity_condition(expr, u)
    assert cond is not None
    held = 0
    for _ in range(100):
        values = {a: rng.uniform(2, 5), b: rng.uniform(0.005, 0.05), eta: rng.uniform(0.8, 1.2),
                  k[0]: rng.normal(), k[1]: rng.normal(), k[2]: rng.normal() / 20}
        if _holds(cond, values):
            held += 1
            d2 = _second_differences(expr, values, -60.0, 60.0)
            assert d2.min() >= -1e-9, values
    assert held >= 5


def test_the_ends_of_a_rates_domain_are_told_from_its_stationary_points():
    """objective_code._domain_ends: of a side's roots, those where a square root's argument
    vanishes (the slope is infinite there) are the domain's ends; a true stationary point,
    and a root that is not a rational function (not shown exactly), are not."""
    from hessdsl.compile.objective_code import _domain_ends

    side = -sp.sqrt(a - b * u) + c * u  # slope b / (2 sqrt(a - b u)) + c
    stationary = (a - b**2 / (4 * c**2)) / b
    assert _domain_ends(side, u, [a / b, stationary, sp.sqrt(a) / b]) == [True, False, False]


def test_the_paper_studys_energy_rate_has_two_ends_and_one_stationary_point_a_side():
    import hessdsl

    study = hessdsl.load(Path(__file__).resolve().parents[1] / "models" / "paper_study.hess")
    [batch, *_] = study.batches("energy")
    outputs = batch.group.split["outputs"]
    for side in ("pos", "neg"):
        names = outputs[f"stationary_energy_{side}"]
        assert sorted(n.split("_")[0] for n in names) == ["end", "end", "value"], names


def test_terms_with_the_same_part_in_the_control_are_one_term():
    """A charge-sustaining rate prices the held pack's current at V + lam (lam the co-state,
    often negative): (V + lam) * I(u) is convex where V + lam >= 0, whatever lam's sign, and
    the condition says so (each term alone would need lam >= 0)."""
    V, lam = sp.symbols("V lam", real=True)
    current = (a - sp.sqrt(a**2 - 4 * b * u)) / (2 * b)  # convex in u for b > 0
    rate = sp.expand(V * current + lam * current)
    cond = convexity_condition(rate, u)
    for lam_value, convex in ((-0.5, True), (0.3, True), (-1.5, False)):
        values = {V: 1.0, lam: lam_value, a: 2.0, b: 0.5}
        assert _holds(cond, values) == convex
        d2 = _second_differences(rate, values, -5.0, 1.9)
        assert d2.size > 3000 and ((d2 >= -1e-12).all() if convex else (d2 < 0).any())
