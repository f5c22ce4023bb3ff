"""Causal sorting (matching + strongly connected components), singular systems, and the choice
among several closed-form solutions of a block."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from hessdsl.compile.causal import Block, sort_equations
from hessdsl.compile.solve import causalize
from hessdsl.compile.symbolic import cached_solve, symbol, table_function, to_sympy
from hessdsl.compile.system import build_system
from hessdsl.diagnostics import HessError, Span, render
from hessdsl.lang import ast
from hessdsl.lang.ast import Ref
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import Library, library_roots


def flatten(tmp_path: Path, text: str) -> FlatModel:
    path = tmp_path / "m.hess"
    path.write_text(text, encoding="utf-8")
    lib = Library(library_roots(path))
    entry = lib.entries_of_file(lib.load_file(path))[-1]
    return Elaborator(lib).flatten(entry, check_values=False)


def sort_errors(tmp_path: Path, text: str):
    system = build_system(flatten(tmp_path, text))
    with pytest.raises(HessError) as err:
        system.sort()
    return err.value.diagnostics


# ---- singular systems --------------------------------------------------------------------


def test_under_determined_names_the_free_variables(tmp_path):
    (d,) = sort_errors(tmp_path, "model M\n  Real x, y, z;\nequation\n  x = 1;\nend M;\n")
    assert d.message == ("'M' is under-determined: 1 equations for 3 unknowns; nothing "
                         "determines 'y', 'z'")
    assert d.hints == ("add an equation for each, make it an input, or give it a value as a "
                       "parameter",)
    assert (d.span.line, d.span.column) == (2, 11)  # at the declaration of 'y'


def test_under_determined_without_any_equation_is_still_located(tmp_path):
    (d,) = sort_errors(tmp_path, "model M\n  Real x;\nend M;\n")
    assert d.message == ("'M' is under-determined: 0 equations for 1 unknowns; nothing "
                         "determines 'x'")
    assert (d.span.path, d.span.line, d.span.column) == (str(tmp_path / "m.hess"), 2, 8)


def test_over_determined_points_at_the_surplus_equation(tmp_path):
    (d,) = sort_errors(tmp_path, "model M\n  parameter Real p = 1;\n  Real x;\nequation\n"
                                 "  x = p;\n  p = 2 \"fixes a parameter\";\nend M;\n")
    assert d.message == ("'M' is over-determined: equation at line 6 has no unknown left to "
                         "solve for (2 equations for 1 unknowns)")
    assert not d.notes  # it fixes a parameter: no unknown clashes
    assert (d.span.line, d.span.column, d.span.end_column) == (6, 3, 29)
    assert d.hints == ("remove it, or turn one of the quantities it fixes from a parameter or "
                       "input into a variable",)


def test_over_determined_names_the_variable_and_the_inherited_equation(tmp_path):
    """The clash is between the user's equation and one inherited from another file: the
    message names the variable, a note gives the inherited equation's file and line."""
    (tmp_path / "Base.hess").write_text(
        "model Base\n  Real x;\n  Real y;\nequation\n  x = 2*y;\n  y = 3;\nend Base;\n",
        encoding="utf-8")
    (d,) = sort_errors(tmp_path, "model M\n  extends Base;\nequation\n  x = 5;\nend M;\n")
    assert d.message == ("'M' is over-determined: equation at line 4 has no unknown left to "
                         "solve for (3 equations for 2 unknowns): 'x' is already determined "
                         "by other equations")
    assert d.span.line == 4
    (note,) = d.notes
    assert note.message == "'x' is determined here"
    assert (note.span.path, note.span.line) == (str(tmp_path / "Base.hess"), 5)
    shown = render(d).splitlines()
    assert shown[-3:] == [f"  note: {tmp_path / 'Base.hess'}:5:3: 'x' is determined here",
                          "      x = 2*y;", "      ^~~~~~~~"]


def test_over_determined_input(tmp_path):
    (d,) = sort_errors(tmp_path, "model M\n  input Real u;\n  Real y;\nequation\n  y = 2*u;\n"
                                 "  u = 3;\nend M;\n")
    assert "equation at line 6 has no unknown left" in d.message
    assert d.span.line == 6


def test_both_kinds_reported_together():
    with pytest.raises(HessError) as err:
        sort_equations([{"x"}, {"x"}, set()], ["x", "y"],
                       [Span("f", 1, 1), Span("f", 2, 1), Span("f", 3, 1)], "M",
                       ["eq 1", "eq 2", "eq 3"], {"y": Span("f", 9, 5)})
    messages = [(d.span.line, d.message) for d in err.value.diagnostics]
    assert messages[0] == (9, "'M' is under-determined: 3 equations for 2 unknowns; nothing "
                              "determines 'y'")
    assert (3, "'M' is over-determined: eq 3 has no unknown left to solve for (3 equations for "
               "2 unknowns)") in messages
    assert len(messages) == 3  # one of eq 1 / eq 2 is surplus as well


# ---- sorting order -----------------------------------------------------------------------


def test_a_chain_is_sorted_backwards(tmp_path):
    flat = flatten(tmp_path, "model Chain\n  Real a, b, c, d;\nequation\n"
                             "  d = c + 1;\n  c = 2*b;\n  b = a - 1;\n  a = 3;\nend Chain;\n")
    blocks = build_system(flat).sort()
    assert blocks == [Block((3,), ("a",)), Block((2,), ("b",)), Block((1,), ("c",)),
                      Block((0,), ("d",))]


def test_an_algebraic_loop_is_one_block(tmp_path):
    flat = flatten(tmp_path, "model Loop\n  Real x, y, z, w;\nequation\n"
                             "  w = z*2;\n  z = x*y;\n  x + y = 3;\n  x - y = 1;\nend Loop;\n")
    blocks = build_system(flat).sort()
    assert [b.equations for b in blocks] == [(2, 3), (1,), (0,)]
    assert [len(b.unknowns) for b in blocks] == [2, 1, 1]
    assert set(blocks[0].unknowns) == {"x", "y"}
    assert blocks[1:] == [Block((1,), ("z",)), Block((0,), ("w",))]


def test_sort_equations_directly():
    # e0: a = f(b, c); e1: b = g(c); e2: c loops with d through e3; e4: e = h(a)
    incidence = [{"a", "b", "c"}, {"b", "c"}, {"c", "d"}, {"c", "d"}, {"e", "a"}]
    spans = [Span("f", i + 1, 1) for i in range(5)]
    blocks = sort_equations(incidence, ["a", "b", "c", "d", "e"], spans, "M")
    assert [b.equations for b in blocks] == [(2, 3), (1,), (0,), (4,)]
    assert blocks[1:] == [Block((1,), ("b",)), Block((0,), ("a",)), Block((4,), ("e",))]


def test_the_cell_sorts_into_a_chain(tmp_path):
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", "NMC_VTC4")))
    system = build_system(flat)
    assert system.inputs == ["I"]
    assert system.states == ["T", "delta", "It"]  # declaration order: Interfaces.Cell first
    blocks = system.sort()
    assert all(len(b.unknowns) == 1 for b in blocks)
    order = [b.unknowns[0] for b in blocks]
    assert sorted(order) == sorted(["Qt", "Voc", "SoC", "R", "V", "P_loss", "der(It)", "der(T)",
                                    "der(delta)"])
    pos = order.index
    assert pos("Qt") < pos("Voc") < pos("V")
    assert pos("SoC") < pos("R") < pos("V")
    assert pos("R") < pos("P_loss") and pos("R") < pos("der(T)")


def test_swapping_a_known_for_an_unknown_solves_the_inverse_problem():
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", "NMC_VTC4")))
    system = build_system(flat)
    blocks = system.sort(swap={"I": "V"})  # V given, I wanted
    order = [b.unknowns[0] for b in blocks]
    assert "V" not in order and "I" in order
    assert order.index("R") < order.index("I") < order.index("der(It)")
    v_equation = system.equations[blocks[order.index("I")].equations[0]]
    assert (v_equation.lhs, v_equation.rhs.op) == (Ref(("V",)), "-")  # V = Voc - R*I


# ---- choosing among solutions ------------------------------------------------------------

P, VOC, R, I = (symbol(n) for n in ("P", "Voc", "R", "I"))  # noqa: E741


def smaller_root(voc, r, p):
    return 2 * p / (voc + np.sqrt(voc**2 - 4 * r * p))


def test_the_quadratic_picks_the_branch_where_the_current_vanishes_with_the_power():
    residual = P - (VOC - R * I) * I
    env = {"P": np.array([0.0]), "Voc": np.array([3.7]), "R": np.array([0.05])}
    ((name, expr),) = causalize([residual], [Span("f", 1, 1)], ["I"], env, {}, "Cell")
    assert name == "I"
    fn = sp.lambdify((P, VOC, R), expr, "numpy")
    powers = np.array([-20.0, -1.0, -1e-6, 0.0, 1e-9, 1e-6, 1.0, 10.0, 50.0])
    got = fn(powers, 3.7, 0.05)
    # (Voc - sqrt(Voc^2 - 4 R P))/(2 R) as SymPy writes it cancels near P = 0: absolute
    # error ~ eps*Voc/R there, relative 1e-12 elsewhere
    np.testing.assert_allclose(got, smaller_root(3.7, 0.05, powers), rtol=1e-12, atol=1e-13)
    assert fn(0.0, 3.7, 0.05) == 0.0
    assert abs(fn(1e-9, 3.7, 0.05) - 1e-9 / 3.7) < 1e-13  # I ~ P/Voc near zero
    # and the other root (Voc/R at P = 0) was not taken
    assert np.all(np.abs(got) < 3.7 / 0.05 / 2)


def test_the_root_choice_through_a_model(tmp_path):
    flat = flatten(tmp_path, "import HESS.Units.*;\nmodel Load\n"
                             "  parameter Voltage Voc = 3.7 [V];\n"
                             "  parameter Resistance R = 50 [mOhm];\n"
                             "  input Power P;\n  Current I;\n"
                             "equation\n  P = (Voc - R*I)*I;\nend Load;\n")
    system = build_system(flat)
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    env = dict(evaluate_parameters(flat, {}, 1))
    env["P"] = np.array([0.0])  # inputs at their start value (0)
    ((name, expr),) = causalize(residuals, [e.span for e in system.equations],
                                system.unknowns, env, {}, system.name)
    fn = sp.lambdify((P, VOC, R), expr, "numpy")
    for p in (1e-3, 5.0, 60.0, -30.0):
        assert fn(p, 3.7, 0.05) == pytest.approx(smaller_root(3.7, 0.05, p), rel=1e-12)
    assert env["I"].tolist() == [0.0]  # the nominal value of the solved unknown


def test_the_start_value_steers_the_choice():
    """With a start value near the large root, that root is chosen (the rule is 'nearest
    the start value', default 0)."""
    residual = P - (VOC - R * I) * I
    env = {"P": np.array([0.0]), "Voc": np.array([3.7]), "R": np.array([0.05])}
    ((_, expr),) = causalize([residual], [Span("f", 1, 1)], ["I"], env, {"I": 70.0}, "Cell")
    assert float(sp.lambdify((P, VOC, R), expr)(0.0, 3.7, 0.05)) == pytest.approx(74.0)


def test_a_linear_equation_is_solved_without_a_choice():
    x, y, k = symbol("x"), symbol("y"), symbol("k")
    env = {"k": np.array([2.0])}
    out = causalize([k * x - y, x - 3], [Span("f", 1, 1), Span("f", 2, 1)], ["x", "y"], env, {},
                    "M")
    assert out == [("x", sp.Integer(3)), ("y", k * x)]  # in order, later ones use earlier
    assert env["y"].tolist() == [6.0]


def test_a_root_within_the_declared_limits_is_preferred_to_the_nearest():
    """P = V·(Voc − V)/R has a high root (V near Voc) and a low one (V near 0, nearly all the
    power lost in R). The start value (0) alone picks the low one; a declared V(min = 300)
    excludes it, so the compiler takes the high root (the parallel circuit's bus voltage)."""
    V, P = symbol("V"), 1e5
    residual = V * (400 - V) / sp.Float(0.1) - P
    low, high = sorted(np.roots([-10.0, 4000.0, -P]))

    def chosen(limits):
        ((name, expr),) = causalize([residual], [Span("m")], ["V"], {}, {}, "m", limits)
        return float(expr)

    assert chosen(None) == pytest.approx(low, rel=1e-12)
    assert chosen({"V": (300.0, None)}) == pytest.approx(high, rel=1e-12)
    assert chosen({"V": (None, 200.0)}) == pytest.approx(low, rel=1e-12)


def test_a_block_solved_once_is_read_back_and_a_table_is_solved_each_time(tmp_path, monkeypatch):
    """``cached_solve`` keeps SymPy's solutions in the cache folder under the block's exact
    form: the pack's quadratic solved again is read back without SymPy, the same roots; a
    block with a table lookup (a function of the study's own) is solved each time."""
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    current, p, voc, r = sp.symbols("I P Voc R", real=True)
    quadratic = sp.Eq(p, (voc - r * current) * current)
    first = cached_solve(quadratic, current)
    assert len(first) == 2 and all(sp.simplify(quadratic.lhs - quadratic.rhs.subs(current, x))
                                   == 0 for x in first)
    calls = []
    solve = sp.solve

    def counted(*args, **kwargs):
        calls.append(args)
        return solve(*args, **kwargs)

    monkeypatch.setattr(sp, "solve", counted)
    assert cached_solve(quadratic, current) == first and not calls
    assert cached_solve(quadratic, p) == [(voc - r * current) * current] and len(calls) == 1
    table = table_function(ast.Table(("interpolate",), grid=((0.0, 1.0),), values=(1.0, 2.0)))
    with_table = sp.Eq(p, table(current) * current)
    assert cached_solve(with_table, p) == cached_solve(with_table, p)
    assert len(calls) == 3  # solved each time
