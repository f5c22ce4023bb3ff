"""The generated functions of one objective, apart from the topology's: a run compiles (and
caches) only the objectives it minimises (compile/study.with_objective).

The topology's compilation (compile/power_split) leaves, per objective, its rate inlined down
to the control, the states' quantities and the co-states, as SymPy's ``srepr`` text; from it
SymPy derives here, for that objective alone:

- ``rate_<key>``, ``drate_<key>``, ``newton_<key>`` (slope and curvature together);
- ``stationary_<key>_pos``/``_neg``: the rate's minimisers on each side of the kink at
  control = 0, where SymPy solves the stationarity condition in closed form (an objective
  without them is minimised numerically by the kernel), ``end_<i>`` those at an end of the
  rate's domain, ``value_<i>`` the others;
- ``convex_<key>``: 1 where the rate is convex in the control (compile/convexity: a condition
  on a step's knowns), with those minimisers only, and where the rules show it at all.

Imported only on a miss (SymPy).
"""

from __future__ import annotations

import re

import sympy as sp
from sympy.functions.elementary.piecewise import ExprCondPair
from sympy.solvers.solvers import unrad

from hessdsl.compile.codegen import generate_function
from hessdsl.compile.convexity import convexity_condition
from hessdsl.compile.implicit import algebraic_in
from hessdsl.compile.symbolic import cached_solve, symbol, table_function, table_key
from hessdsl.lang import ast
from hessdsl.model.flat import FlatModel


class Functions:
    """Generated functions, each as scalar source (the compiled kernel) and over numpy arrays
    (DP, tests, tools), with their argument and output names; ``emit`` adds one."""

    def __init__(self):
        self.sources: list[str] = []
        self.array_sources: list[str] = []
        self.args: dict[str, list[str]] = {}
        self.outputs: dict[str, list[str]] = {}

    def emit(self, fname: str, assigns, outs: list[str], extra_args: list[str] = ()) -> None:
        computed = {n for n, _ in assigns}
        needed = set()
        for _, e in assigns:
            needed |= {str(s) for s in e.free_symbols}
        fargs = sorted((needed - computed) | set(extra_args))
        self.sources.append(generate_function(fname, fargs, assigns, outs, scalar=True))
        self.array_sources.append(generate_function(fname, fargs, assigns, outs))
        self.args[fname] = fargs
        self.outputs[fname] = outs


def rate_text(rate) -> str:
    """The rate as text that :func:`objective_code` reads back exactly (SymPy's srepr)."""
    return sp.srepr(rate)


_TABLE_NAME = re.compile(r"\btbl_([0-9a-f]{12})_(\w+?)\(")


def _tables(e, out: dict) -> None:
    """Every table of a flat expression, by its key (compile/symbolic.table_key)."""
    if isinstance(e, ast.Table):
        out[table_key(e)] = e
    if isinstance(e, (tuple, list)):
        for x in e:
            _tables(x, out)
    elif isinstance(e, ast.Expr):
        for f in e.__dataclass_fields__:
            if f != "span":
                _tables(getattr(e, f), out)


def read_rate(text: str, flat: FlatModel):
    """The SymPy expression :func:`rate_text` wrote; its table lookups are the flat model's."""
    names: dict = {}
    exec("from sympy import *", names)  # noqa: S102 - SymPy's own names, for its srepr
    names["ExprCondPair"] = ExprCondPair
    used = set(_TABLE_NAME.findall(text))
    if used:
        tables: dict = {}
        for eq in flat.equations:
            _tables((eq.lhs, eq.rhs), tables)
        for o in flat.objectives:
            _tables(o.rate, tables)
        for key, kind in used:
            fn = table_function(tables[key], kind)
            names[fn.__name__] = fn
    return eval(text, names)  # noqa: S307 - srepr text this compiler wrote


def _abstract(expr, var):
    """Replace every maximal sub-expression free of ``var`` by a symbol (and the table to undo
    it): the solver then sees a small equation in ``var``, e.g. k1/sqrt(k2 - k3*u) = k4."""
    table: dict = {}
    memo: dict = {}

    def walk(e):
        if e.is_Atom:
            return e
        if var not in e.free_symbols:
            if e not in memo:
                k = sp.Symbol(f"k_{len(memo)}", real=True)
                memo[e] = k
                table[k] = e
            return memo[e]
        if e.is_Add or e.is_Mul:
            free = [a for a in e.args if var not in a.free_symbols]
            dep = [walk(a) for a in e.args if var in a.free_symbols]
            head = [walk(e.func(*free))] if free else []
            return e.func(*head, *dep)
        return e.func(*[walk(a) for a in e.args])

    return walk(expr), table


def _strip_dirac(expr):
    return expr.replace(sp.DiracDelta, lambda *a: sp.Integer(0))


def abs_as_piecewise(expr):
    """|z| as a Piecewise, so derivatives stay real for expressions SymPy cannot prove real."""
    return expr.replace(sp.Abs, lambda z: sp.Piecewise((z, z >= 0), (-z, True)))


def _quintic_or_more(expr, u) -> bool:
    """Whether ``expr`` = 0, its square roots squared away, is a polynomial of degree 5 or
    more in ``u``: it has no roots in radicals in general, and SymPy spent over a minute
    factoring one (a smooth converter's loss, degree 6) to return none the kernel could use.
    Such an objective is minimised numerically at once. (The paper's energy rate gives a
    cubic, whose roots SymPy writes in real form.) Where the roots cannot be squared away,
    SymPy is asked as before."""
    try:
        free = unrad(expr, u)
        poly = sp.Poly(sp.numer(sp.together(free[0] if free else expr)), u)
    except (NotImplementedError, ValueError, sp.PolynomialError):
        return False
    return poly.degree() >= 5


def _domain_ends(rate_side, u, roots) -> list[bool]:
    """Which of a side's roots (of the squared stationarity condition) are ends of the rate's
    domain there: where the argument of one of its square roots vanishes, so that the slope
    is infinite, not 0. The general minimiser compares them all; the interior one skips
    these (compile/kernel_parts.interior_minimiser: a minimum at the domain's end fails its
    slopes anyway). Shown exactly (a rational function that cancels to 0), else not an end."""
    half = (sp.Rational(1, 2), sp.Rational(-1, 2))
    radicands = [p.base for p in rate_side.atoms(sp.Pow)
                 if p.exp in half and u in p.base.free_symbols]
    return [r.is_rational_function() and
            any(sp.cancel(a.subs(u, r)) == 0 for a in radicands) for r in roots]


def objective_code(key: str, control: str, rate, extra: list[str]) -> dict:
    """rate/drate/newton of the objective ``key`` (``rate``: a SymPy expression of the
    control ``control``; ``extra``: its co-states), and its closed-form minimisers on each
    side of 0 where SymPy finds them: a JSON-serialisable payload."""
    c, u = symbol(control), sp.Symbol("u_side", positive=True)
    out = Functions()
    d1 = _strip_dirac(sp.diff(rate, c))
    d2 = _strip_dirac(sp.diff(d1, c))
    out.emit(f"rate_{key}", [("value", rate)], ["value"], extra)
    out.emit(f"drate_{key}", [("value", d1)], ["value"], extra)
    # slope and curvature together (shared subexpressions) for Newton's method
    out.emit(f"newton_{key}", [("slope", d1), ("curvature", d2)], ["slope", "curvature"],
             extra)
    sides = []
    for side, sign in (("pos", 1), ("neg", -1)):
        d_side = sp.diff(rate.subs(c, sign * u), u)
        roots = []
        if algebraic_in(d_side, {u}):
            d_side, coefficients = _abstract(d_side, u)
            if not _quintic_or_more(d_side, u):
                try:
                    # no checking: a spurious root of the squared equation is only one more
                    # admissible candidate; the solver keeps the candidate with the least rate
                    roots = cached_solve(d_side, u, check=False, simplify=False,
                                         rational=False)
                except NotImplementedError:
                    roots = []
                if any(r.has(sp.I) for r in roots):
                    roots = []  # Cardano's complex form of a cubic's real roots: numeric
        found = [r.xreplace(coefficients) for r in roots]
        ends = _domain_ends(rate.subs(c, sign * u), u, found)
        sides.append((side, [sign * r for r in found], ends))
    closed = all(roots for _, roots, _ in sides)
    if closed:
        for side, roots, ends in sides:
            cands = [(f"{'end' if end else 'value'}_{i}", r)
                     for i, (r, end) in enumerate(zip(roots, ends, strict=True))]
            out.emit(f"stationary_{key}_{side}", cands, [n for n, _ in cands], extra)
        convex = convexity_condition(rate, c)
        if convex is not None:
            out.emit(f"convex_{key}", [("value", sp.Piecewise((1.0, convex), (0.0, True)))],
                     ["value"], extra)
    return {"source": "\n".join(out.sources), "array_source": "\n".join(out.array_sources),
            "args": out.args, "outputs": out.outputs, "closed": closed}
