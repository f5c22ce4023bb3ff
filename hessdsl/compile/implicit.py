"""Blocks without a closed form: torn, then solved by a damped Newton iteration in the
generated code.

A block (one equation, or an algebraic loop) that SymPy cannot solve for its unknowns is
*torn*: every equation linear in one of the block's unknowns (with a slope free of them) is
solved for it and substituted into the others, until only equations that are not remain;
their unknowns (the tears, at most MAX_TEARS) are the outputs of an implicit function of the
block's knowns, `nwt_<key>_<j>(knowns…)`, a SymPy function whose derivatives come from the
implicit function theorem (dx/dp = -J⁻¹ ∂r/∂p), so that the rate of a control, its slope and
curvature, and the inverse problems derive through it as through any closed form. The
eliminated unknowns follow from the tears as explicit assignments.

In the generated code (compile/codegen) each implicit block is three functions: ``_box``
(each tear's declared min/max and start value), ``_sys`` (the residuals, the Newton step
-J⁻¹r by Cramer's rule, and each residual's scale: the sum of its terms' magnitudes) and the
iteration itself: started from the declared start value (else 0, or the middle of the limits
where 0 lies outside them), damped (the step is halved until the residual's norm decreases,
at most HALVINGS times), every iterate clipped to the declared limits (so the root is the one
within them), converged where every residual is |r| ≤ TOLERANCE·scale or its Newton step
|dx| ≤ TOLERANCE·|x| (a root where the terms vanish together, e.g. a cell at V = 0 and no
power, has scale 0) (LOOSE where rounding stops the decrease), at most ITERATIONS steps. A
block that does not converge gives NaN: the design is infeasible at that step (solve/pmp
names the block's equation). The scalar form is compiled with numba for the kernel; the array
form is vectorised over designs (and serves the nominal values the compiler judges forms by).
"""

from __future__ import annotations

import hashlib

import sympy as sp

from hessdsl.compile.codegen import generate_function, load_functions
from hessdsl.compile.symbolic import linear_solution

TOLERANCE = 1e-11
LOOSE = 1e-8
ITERATIONS = 60
HALVINGS = 40
MAX_TEARS = 3


class ImplicitBase(sp.Function):
    """Tear ``index`` of the implicit block ``block`` as a function of the block's knowns."""

    block: Implicit
    index: int

    def fdiff(self, argindex=1):
        return self.block.derivative(self.index, argindex - 1, self.args)

    def _eval_is_real(self):
        return True


_BLOCKS: dict[str, Implicit] = {}


class Implicit:
    """Residuals ``residuals`` (in ``tears`` and ``knowns``) = 0 solved for the tears."""

    def __init__(self, residuals, tears, knowns, lows, highs, guesses):
        self.residuals, self.tears, self.knowns = list(residuals), list(tears), list(knowns)
        self.lows, self.highs, self.guesses = list(lows), list(highs), list(guesses)
        text = repr([str(x) for x in (self.residuals, self.tears, self.knowns, self.lows,
                                      self.highs, self.guesses)])
        self.key = hashlib.sha256(text.encode()).hexdigest()[:12]
        self.name = f"nwt_{self.key}"
        self.functions = [type(f"{self.name}_{j}", (ImplicitBase,),
                               {"block": self, "index": j, "nargs": len(self.knowns),
                                "_imp_": staticmethod(self._numeric(j))})
                          for j in range(len(self.tears))]
        self._jacobian = sp.Matrix(self.residuals).jacobian(self.tears)
        self._derivatives: dict[int, list] = {}
        self.spans: list = []  # where the compiler met it (the block's first equation)

    def calls(self, args=None) -> list:
        args = self.knowns if args is None else args
        return [f(*args) for f in self.functions]

    def derivative(self, index: int, argument: int, args):
        """d tear[index] / d knowns[argument] at ``args``: -(J⁻¹ ∂r/∂p)[index]."""
        if argument not in self._derivatives:
            p = self.knowns[argument]
            dr = sp.Matrix([sp.diff(r, p) for r in self.residuals])
            self._derivatives[argument] = list(-self._jacobian.LUsolve(dr)) \
                if len(self.tears) > 1 else [-dr[0] / self._jacobian[0, 0]]
        table = dict(zip(self.knowns, args, strict=True))
        table.update(zip(self.tears, self.calls(args), strict=True))
        return self._derivatives[argument][index].xreplace(table)

    def _numeric(self, j: int):
        def numeric(*args):  # what lambdify calls (compile/solve.py's nominal values)
            source = "\n".join(self.source(scalar=False))
            return load_functions(source)[self.name](*args)[j]

        return numeric

    def source(self, scalar: bool) -> list[str]:
        """The block's functions (``_box``, ``_sys`` and the iteration) as source lines."""
        n = len(self.tears)
        knowns = [str(k) for k in self.knowns]
        tears = [str(t) for t in self.tears]
        nan = sp.nan
        box = [(f"lo{i}", sp.S.NegativeInfinity if lo is None else lo)
               for i, lo in enumerate(self.lows)]
        box += [(f"hi{i}", sp.S.Infinity if hi is None else hi)
                for i, hi in enumerate(self.highs)]
        box += [(f"g{i}", nan if g is None else g) for i, g in enumerate(self.guesses)]
        lines = generate_function(f"{self.name}_box", knowns, box, [b for b, _ in box],
                                  scalar).splitlines()
        r = [sp.Symbol(f"r{i}", real=True) for i in range(n)]
        jac = sp.Matrix(n, n, lambda a, b: sp.Symbol(f"j{a}_{b}", real=True))
        step = [-r[0] / jac[0, 0]] if n == 1 else list(-jac.LUsolve(sp.Matrix(r)))
        sys = [(f"r{i}", e) for i, e in enumerate(self.residuals)]
        sys += [(f"j{a}_{b}", self._jacobian[a, b]) for a in range(n) for b in range(n)]
        sys += [(f"d{i}", e) for i, e in enumerate(step)]
        sys += [(f"s{i}", sum((sp.Abs(t) for t in sp.Add.make_args(e)), sp.Integer(0)))
                for i, e in enumerate(self.residuals)]
        outs = [f"{x}{i}" for x in "rds" for i in range(n)]
        lines += generate_function(f"{self.name}_sys", tears + knowns, sys, outs,
                                   scalar).splitlines()
        lines += (_scalar_iteration if scalar else _array_iteration)(self.name, n,
                                                                    len(knowns))
        p = _names("p", len(knowns))
        for j in range(n):
            lines += [f"def {self.name}_{j}({p}):", f"    return {self.name}({p})[{j}]"]
            if scalar:
                lines.append(f"{self.name}_{j} = numba.njit(cache=True, error_model='numpy')"
                             f"({self.name}_{j})")
        return lines


def _names(stem: str, n: int) -> str:
    return ", ".join(f"{stem}{i}" for i in range(n))


def _scalar_iteration(name: str, n: int, n_args: int) -> list[str]:
    p = _names("p", n_args)
    x, r, d, s = (_names(c, n) for c in "xrds")
    y, q, e, w = (_names(c, n) for c in "yqew")
    norm = " + ".join(f"r{i}*r{i}" for i in range(n))
    trial = " + ".join(f"q{i}*q{i}" for i in range(n))
    small = " and ".join(f"(abs(r{i}) <= {{tol}}*s{i} or abs(d{i}) <= {{tol}}*abs(x{i}))"
                         for i in range(n))
    finite = " and ".join(f"math.isfinite(d{i})" for i in range(n))
    out = [f"def {name}({p}):", f"    ({_names('lo', n)}, {_names('hi', n)}, {_names('g', n)},) "
           f"= {name}_box({p})"]
    for i in range(n):
        out += [f"    x{i} = g{i}",
                f"    if math.isnan(x{i}):",
                f"        x{i} = 0.0 if lo{i} <= 0.0 <= hi{i} else ((lo{i} + hi{i})/2 if "
                f"math.isfinite(lo{i} + hi{i}) else min(max(0.0, lo{i}), hi{i}))",
                f"    x{i} = min(max(x{i}, lo{i}), hi{i})"]
    out += [f"    ({r}, {d}, {s},) = {name}_sys({x}, {p})",
            f"    ok = {small.format(tol=TOLERANCE)}",
            "    it = 0",
            f"    while not ok and it < {ITERATIONS} and {finite}:",
            "        it += 1",
            "        t = 1.0",
            "        moved = False",
            f"        for _ in range({HALVINGS}):"]
    for i in range(n):
        out.append(f"            y{i} = min(max(x{i} + t*d{i}, lo{i}), hi{i})")
    out += [f"            ({q}, {e}, {w},) = {name}_sys({y}, {p})",
            f"            if {trial} < {norm}:",
            "                moved = True",
            "                break",
            "            t *= 0.5",
            "        if not moved:",
            "            break"]
    for i in range(n):
        out += [f"        x{i} = y{i}", f"        r{i} = q{i}", f"        d{i} = e{i}",
                f"        s{i} = w{i}"]
    out += [f"        ok = {small.format(tol=TOLERANCE)}",
            f"    if not ok and {small.format(tol=LOOSE)}:",
            "        ok = True",
            "    if not ok:"]
    out += [f"        x{i} = numpy.nan" for i in range(n)]
    out.append(f"    return ({x},)")
    out.append(f"{name} = numba.njit(cache=True, error_model='numpy')({name})")
    out.insert(0, f"{name}_box = numba.njit(cache=True, error_model='numpy')({name}_box)")
    out.insert(1, f"{name}_sys = numba.njit(cache=True, error_model='numpy')({name}_sys)")
    return out


def _array_iteration(name: str, n: int, n_args: int) -> list[str]:
    p = _names("p", n_args)
    x, r, d, s = (_names(c, n) for c in "xrds")
    q, e, w = (_names(c, n) for c in "qew")
    norm = " + ".join(f"r{i}*r{i}" for i in range(n))
    trial = " + ".join(f"q{i}*q{i}" for i in range(n))
    small = " & ".join(f"((numpy.abs(r{i}) <= {{tol}}*s{i}) | "
                       f"(numpy.abs(d{i}) <= {{tol}}*numpy.abs(x{i})))" for i in range(n))
    finite = " & ".join(f"numpy.isfinite(d{i})" for i in range(n))
    out = [f"def {name}({p}):",
           f"    ({_names('lo', n)}, {_names('hi', n)}, {_names('g', n)},) = {name}_box({p})",
           f"    shape = numpy.broadcast_shapes(*[numpy.shape(a) for a in ({p}, "
           f"{_names('lo', n)}, {_names('hi', n)}, {_names('g', n)},)])",
           "    B = lambda a: numpy.array(numpy.broadcast_to(a, shape), dtype=numpy.float64)"]
    for i in range(n):
        out += [f"    lo{i}, hi{i}, g{i} = B(lo{i}), B(hi{i}), B(g{i})",
                f"    f{i} = numpy.isfinite(lo{i}) & numpy.isfinite(hi{i})",
                f"    mid{i} = numpy.where(f{i}, (numpy.where(f{i}, lo{i}, 0.0) + "
                f"numpy.where(f{i}, hi{i}, 0.0))/2, numpy.clip(0.0, lo{i}, hi{i}))",
                f"    x{i} = numpy.where(numpy.isnan(g{i}), numpy.where((lo{i} <= 0.0) & "
                f"(0.0 <= hi{i}), 0.0, mid{i}), g{i})",
                f"    x{i} = numpy.clip(x{i}, lo{i}, hi{i})"]
    out += ["    def F(*x):",
            f"        return [B(v) for v in {name}_sys(*x, {p})]",
            f"    ({r}, {d}, {s},) = F({x})",
            f"    ok = {small.format(tol=TOLERANCE)}",
            f"    live = ~ok & {finite}",
            f"    for _ in range({ITERATIONS}):",
            "        if not live.any():",
            "            break",
            "        t = numpy.ones(shape)",
            "        pending = live.copy()",
            f"        {_names('y', n)}, {q}, {e}, {w} = {x}, {r}, {d}, {s}"
            if n > 1 else "        y0, q0, e0, w0 = x0, r0, d0, s0",
            f"        for _ in range({HALVINGS}):",
            "            if not pending.any():",
            "                break"]
    for i in range(n):
        out.append(f"            c{i} = numpy.clip(x{i} + t*d{i}, lo{i}, hi{i})")
    out += [f"            ({_names('a', n)}, {_names('b', n)}, {_names('v', n)},) = "
            f"F({_names('c', n)})",
            f"            better = pending & ({trial.replace('q', 'a')} < {norm})"]
    for i in range(n):
        out += [f"            y{i} = numpy.where(better, c{i}, y{i})",
                f"            q{i} = numpy.where(better, a{i}, q{i})",
                f"            e{i} = numpy.where(better, b{i}, e{i})",
                f"            w{i} = numpy.where(better, v{i}, w{i})"]
    out += ["            pending = pending & ~better",
            "            t = numpy.where(pending, t*0.5, t)",
            "        live = live & ~pending"]
    for i in range(n):
        out += [f"        x{i}, r{i}, d{i}, s{i} = y{i}, q{i}, e{i}, w{i}"]
    out += [f"        done = {small.format(tol=TOLERANCE)}",
            "        ok = ok | done",
            f"        live = live & ~done & {finite}",
            f"    ok = ok | ({small.format(tol=LOOSE)})"]
    out.append(f"    return ({', '.join(f'numpy.where(ok, x{i}, numpy.nan)' for i in range(n))},)")
    return out


def tear(residuals: list, unknowns: list):
    """(eliminated [(unknown, expression)], remaining residuals, tears): each eliminated
    unknown from an equation linear in it, in the order eliminated (an expression may use
    the unknowns eliminated after it and the tears)."""
    residuals, remaining = list(residuals), list(unknowns)
    eliminated = []
    while True:
        best, best_score = None, None
        for i, r in enumerate(residuals):
            for u in sorted((u for u in remaining if u in r.free_symbols), key=str):
                explicit = linear_solution(r, u)
                if explicit is None:
                    continue
                # a slope free of the other unknowns first (no division by an unknown)
                others = set(remaining) - {u}
                score = (bool(sp.diff(r, u).free_symbols & others),
                         len(explicit.free_symbols & others))
                if best_score is None or score < best_score:
                    best, best_score = (i, u, explicit), score
        if best is None:
            return eliminated, residuals, remaining
        i, u, explicit = best
        eliminated.append((u, explicit))
        remaining.remove(u)
        residuals = [x.xreplace({u: explicit}) for k, x in enumerate(residuals) if k != i]


def algebraic_in(expr, syms) -> bool:
    """No function of ``syms`` (exp, log, abs, a kink: Piecewise) and no power with one in
    its exponent: SymPy may find closed roots."""
    syms = set(syms)
    for f in expr.atoms(sp.Function, sp.Pow, sp.Piecewise):
        if isinstance(f, sp.Pow):
            if f.exp.free_symbols & syms:
                return False
        elif f.free_symbols & syms:
            return False
    return True


def register(block: Implicit) -> Implicit:
    """One block per key in this process: the same block compiled twice is one function."""
    return _BLOCKS.setdefault(block.key, block)
