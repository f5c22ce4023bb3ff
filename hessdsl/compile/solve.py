"""Solve sorted blocks with SymPy into explicit assignments.

Each block (one equation, or an algebraic loop) is solved for its unknowns in closed form.
When a block has several solutions (the quadratic P = (Voc - R*I)*I has two), the compiler
takes the one nearest the unknowns' start values (default 0) at the nominal point: knowns at
their start values, over all design points (median distance), among the solutions within
the unknowns' declared min/max there. Piecewise solutions that are each valid on a region are
merged into one. With a `Nominal` environment every such choice is recorded (`Judgements`), so
that cached code can be re-judged for other values without SymPy (compile/nominal).
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from hessdsl.compile.causal import sort_equations
from hessdsl.compile.codegen import generate_function
from hessdsl.compile.implicit import MAX_TEARS, Implicit, register, tear
from hessdsl.compile.nominal import ABSENT, cancels, nearest
from hessdsl.compile.symbolic import TableLookupBase, cached_solve, linear_solution, symbol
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
    nominal values (they cancel: compile/nominal.cancels); None otherwise."""
    roots = [t for t in expr.args
             if any(f.is_Pow and f.exp == sp.Rational(1, 2) for f in sp.Mul.make_args(t))]
    if len(roots) != 1:
        return None
    root = roots[0]
    rest = expr - root
    found = cancels(_numeric(rest, env), _numeric(root, env))
    if isinstance(env, Nominal):
        env.judgements.cancels(env.over_knowns(rest), env.over_knowns(root), found)
    return (rest, root) if found else None


def _numeric(expr, env: dict):
    free = sorted(expr.free_symbols, key=str)
    fn = sp.lambdify(free, expr, modules="numpy")
    with np.errstate(all="ignore"):
        return np.asarray(fn(*[env.get(str(s), np.nan) for s in free]), dtype=float)


def _choose(candidates: list[dict], unknowns: list[sp.Symbol], env: dict, start: dict,
            limits: dict):
    """The candidate nearest the start values (``start``: numbers or expressions of the
    knowns; 0 where not given) among those whose every unknown lies within its declared
    min/max (``limits``: name -> (min, max) expressions of the knowns, None where not
    declared) at the nominal values (compile/nominal.nearest): a root the model's limits
    exclude (the low-voltage root of a parallel circuit, V = 0) is taken only where every
    candidate is excluded. Distance alone favoured V = 0 over a bus voltage of 400 V."""
    if len(candidates) == 1:
        return candidates[0]
    starts = [sp.sympify(start.get(str(u), 0)) for u in unknowns]
    bounds = [[None if b is None else sp.sympify(b) for b in limits.get(str(u), (None, None))]
              for u in unknowns]
    chosen = nearest([[_numeric(c[u], env) for u in unknowns] for c in candidates],
                     [_numeric(s, env) for s in starts],
                     [[None if b is None else _numeric(b, env) for b in pair] for pair in bounds])
    if isinstance(env, Nominal):
        env.judgements.nearest([[env.over_knowns(c[u]) for u in unknowns] for c in candidates],
                               [env.over_knowns(s) for s in starts], chosen,
                               [[None if b is None else env.over_knowns(b) for b in pair]
                                for pair in bounds])
    return candidates[chosen]


class Judgements:
    """The choices nominal values made while compiling one combination, with the quantities
    each was made on (expressions of the knowns), for compile/nominal.hold."""

    def __init__(self):
        self.quantities: list[tuple[str, sp.Expr]] = []
        self.checks: list[dict] = []

    def _quantity(self, expr) -> str:
        name = f"q{len(self.quantities)}"
        self.quantities.append((name, expr))
        return name

    def nearest(self, values: list[list], starts: list, chosen: int, limits: list) -> None:
        self.checks.append({"kind": "nearest", "chosen": chosen,
                            "values": [[self._quantity(v) for v in c] for c in values],
                            "starts": [self._quantity(s) for s in starts],
                            "limits": [[None if b is None else self._quantity(b) for b in pair]
                                       for pair in limits]})

    def declared(self, name: str, attribute: str, given: bool, baked) -> None:
        """A Newton tear's start value or limit as its generated code has it (None: not
        given, or not usable there)."""
        self.checks.append({"kind": "declared", "variable": name, "attribute": attribute,
                            "given": given,
                            "value": None if baked is None else self._quantity(baked)})

    def cancels(self, rest, root, found: bool) -> None:
        self.checks.append({"kind": "cancels", "found": found, "rest": self._quantity(rest),
                            "root": self._quantity(root)})

    def as_dict(self) -> dict:
        """Generated numpy source of every quantity (one function, `judged`) and the checks."""
        outputs = [n for n, _ in self.quantities]
        args = sorted({str(s) for _, e in self.quantities for s in e.free_symbols})
        source = generate_function("judged", args, self.quantities, outputs) \
            if self.quantities else ""
        return {"source": source, "args": args, "outputs": outputs, "checks": self.checks}


class Nominal(dict):
    """Nominal values of the knowns (name → value over the designs), each with the expression
    of the root knowns it was computed from (parameters, start values: those without one),
    so that a choice made on them can be recorded as a function of the root knowns."""

    def __init__(self, values: dict, judgements: Judgements, exprs: dict | None = None,
                 popped: set | None = None):
        super().__init__(values)
        self.judgements = judgements
        self.exprs = dict(exprs or {})  # symbol -> expression of the root knowns
        self.popped = set(popped or ())  # names taken out (a control, made the unknown)

    def copy(self) -> Nominal:
        return Nominal(self, self.judgements, self.exprs, self.popped)

    def pop(self, name, *default):
        self.exprs.pop(symbol(name), None)
        self.popped.add(name)
        return super().pop(name, *default)

    def over_knowns(self, expr):
        """``expr`` over the root knowns; a name the environment lacks is ABSENT (NaN, as in
        `_numeric`; a symbol, since SymPy refuses NaN in a comparison). A name taken out of
        the environment (a control, then solved for) stays itself: the knowns learned before
        used its nominal value, its start value, which is what the judgement gets for it."""
        expr = sp.sympify(expr).xreplace(self.exprs)
        missing = {s: symbol(ABSENT) for s in expr.free_symbols
                   if str(s) not in self and str(s) not in self.popped}
        return expr.xreplace(missing) if missing else expr


def learn(env: dict, name: str, expr) -> None:
    """Add ``name`` = ``expr`` (of names in ``env``) to the nominal environment."""
    if isinstance(env, Nominal):
        env.exprs[symbol(name)] = env.over_knowns(expr)
    env[name] = _numeric(sp.sympify(expr), env)


def causalize(residuals: list, spans: list[Span], unknowns: list[str], env: dict,
              start: dict, model: str, limits: dict | None = None,
              guesses: dict | None = None,
              several: set | None = None) -> list[tuple[str, sp.Expr]]:
    """Explicit assignments [(name, expr)] solving residual = 0 for the unknowns, in order.

    ``env`` holds nominal numeric values of the knowns and is extended with the nominal
    value of each solved unknown (used to pick among several solutions, with ``limits``:
    name -> (min, max) at the nominal point, None where not declared). A block without a
    closed form is solved numerically in the generated code (compile/implicit), started
    from ``guesses`` (name -> declared start value, an expression of the knowns).
    ``several`` receives the unknowns whose block has more than one solution (one was
    chosen, or Newton finds one): the others are the only values their knowns allow."""
    unknown_set = set(unknowns)
    incidence = [{str(s) for s in r.free_symbols} & unknown_set for r in residuals]
    blocks = sort_equations(incidence, unknowns, spans, model)
    assignments: list[tuple[str, sp.Expr]] = []
    pending = {symbol(u) for u in unknowns}
    for block in blocks:
        eqs = [residuals[i] for i in block.equations]
        syms = [symbol(u) for u in block.unknowns]
        span = spans[block.equations[0]]
        _refuse_table_arguments(eqs, syms, span)
        explicit = linear_solution(eqs[0], syms[0]) if len(eqs) == 1 else None
        candidates, unique = ([{syms[0]: explicit}], True) if explicit is not None else \
            _closed_forms(eqs, syms, span)
        if several is not None and not unique:
            several.update(block.unknowns)
        if candidates is None:  # no closed form: the generated code iterates
            solved = _numeric_block(eqs, syms, span, pending, limits or {}, guesses or {}, env)
            for name, expr in solved:
                assignments.append((name, expr))
                learn(env, name, expr)
            pending -= set(syms)
            continue
        chosen = _choose(candidates, syms, env, start, limits or {})
        for u in syms:
            expr = chosen[u] if explicit is not None else _without_cancellation(chosen[u], env)
            assignments.append((str(u), expr))
            learn(env, str(u), expr)
        pending -= set(syms)
    return assignments


_NOT_PRINTABLE = (sp.LambertW, sp.CRootOf, sp.ConditionSet, sp.Integral)


def _closed_forms(eqs, syms, span):
    """SymPy's solutions of a block, or None where it has no closed form (it raises, finds
    none for a transcendental block, or writes one the generated code cannot evaluate), and
    whether the solution is unique (piecewise solutions merged into one are not). An
    algebraic loop of several equations is tried as a whole; a transcendental one is not
    (SymPy spends a minute failing on a loop of ten): it is torn and iterated."""
    algebraic = not any(_transcendental_in(e, syms) for e in eqs)
    if len(eqs) > 1 and not algebraic:
        return None, False
    try:
        if len(eqs) == 1:
            sols = cached_solve(eqs[0], syms[0])
            unique = len(sols) == 1
            candidates = [{syms[0]: s} for s in _merge_piecewise(sols)]
        else:
            candidates = cached_solve(eqs, syms, dict=True)
            unique = len(candidates) == 1
    except (NotImplementedError, ValueError, TypeError):
        return None, False
    candidates = [c for c in candidates if all(u in c for u in syms)]
    if any(v.has(*_NOT_PRINTABLE) for c in candidates for v in c.values()):
        return None, False
    if not candidates and algebraic:
        raise HessError(Diagnostic(span, f"no solution for {', '.join(map(str, syms))}",
                                   ("check the equation: it may be contradictory",)))
    return candidates or None, unique


_PIECEWISE = (sp.Piecewise, sp.Abs, sp.Min, sp.Max, sp.sign)


def _transcendental_in(expr, syms) -> bool:
    """An exp, log, trigonometric or table function of the unknowns, or a power with one in
    its exponent (kinks, abs, min and max are algebraic pieces: SymPy solves those)."""
    syms = set(syms)
    for f in expr.atoms(sp.Function, sp.Pow):
        if isinstance(f, sp.Pow):
            if f.exp.free_symbols & syms:
                return True
        elif not isinstance(f, _PIECEWISE) and f.free_symbols & syms:
            return True
    return False


def _refuse_table_arguments(eqs, syms, span) -> None:
    """An unknown inside a table lookup: its piecewise-linear inverse is not unique."""
    inside = {s for e in eqs for f in e.atoms(TableLookupBase) for a in f.args
              for s in a.free_symbols} & set(syms)
    if inside:
        raise HessError(Diagnostic(span, f"cannot solve for {', '.join(sorted(map(str, inside)))}"
                                         " in closed form (an argument of a table lookup)",
                                   ("rewrite the equation so the unknown can be isolated",)))


def _numeric_block(eqs, syms, span, pending: set, limits: dict, guesses: dict, env: dict):
    """[(name, expr)]: the block torn, its tears solved by the generated Newton iteration
    (compile/implicit), the other unknowns from them in closed form. The tears' start values
    and limits are baked into that code: with a `Nominal` environment each is recorded as a
    judgement, so cached code serves only models that declare the same."""
    eliminated, rest, tears = tear(eqs, syms)
    if len(tears) > MAX_TEARS:
        raise HessError(Diagnostic(span, f"cannot solve for {', '.join(map(str, syms))}: no "
                                         f"closed form, and {len(tears)} unknowns remain "
                                         f"after tearing ({', '.join(map(str, tears))})",
                                   (f"the numeric solver iterates on at most {MAX_TEARS} "
                                    "unknowns of a loop; write more of its equations so "
                                    "that an unknown can be isolated",)))
    out = []
    if tears:
        known = set().union(*(r.free_symbols for r in rest)) - set(tears)

        def usable(expr):
            return expr is not None and not (sp.sympify(expr).free_symbols & pending)

        bounds = [limits.get(str(t), (None, None)) for t in tears]
        lows = [sp.sympify(lo) if usable(lo) else None for lo, _ in bounds]
        highs = [sp.sympify(hi) if usable(hi) else None for _, hi in bounds]
        given = [guesses.get(str(t)) for t in tears]
        starts = [sp.sympify(g) if usable(g) else None for g in given]
        if isinstance(env, Nominal):  # baked into the code: what cached code must match
            for j, t in enumerate(tears):
                for attribute, raw, value in (("min", bounds[j][0], lows[j]),
                                              ("max", bounds[j][1], highs[j]),
                                              ("start", given[j], starts[j])):
                    env.judgements.declared(str(t), attribute, raw is not None,
                                            None if value is None else env.over_knowns(value))
        for e in (*lows, *highs, *starts):
            if e is not None:
                known |= e.free_symbols
        block = register(Implicit(rest, tears, sorted(known, key=str), lows, highs, starts))
        block.spans.append(span)
        out += [(str(t), call) for t, call in zip(tears, block.calls(), strict=True)]
    out += [(str(u), e) for u, e in reversed(eliminated)]
    return out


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
