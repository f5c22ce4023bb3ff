"""SymPy assignments → Python source of vectorised numpy functions (with CSE), and loading it.

Generated source is plain text, so it can be cached on disk and loaded without SymPy.
"""

from __future__ import annotations

import functools
import marshal
import math
import re
import sys

import numpy

from hessdsl import diskcache
from hessdsl.model.tables import uniform_step

_SAFE = re.compile(r"[^A-Za-z0-9_]")
# SymPy's functions that the math module has too, with the same meaning on one float (in
# numba: nan, not an exception, outside the domain)
_SCALAR_MATH = {"acos": "acos", "acosh": "acosh", "asin": "asin", "asinh": "asinh",
                "atan": "atan", "atan2": "atan2", "atanh": "atanh", "cos": "cos", "cosh": "cosh",
                "exp": "exp", "expm1": "expm1", "hypot": "hypot", "isinf": "isinf",
                "isnan": "isnan", "log": "log", "ln": "log", "log10": "log10",
                "log1p": "log1p", "log2": "log2", "sin": "sin", "sinh": "sinh", "tan": "tan",
                "tanh": "tanh"}


class _Identifiers(dict):
    """Injective flat name → Python identifier: 'hess.hp.cell.I' → 'v3_hess_hp_cell_I'."""

    def __missing__(self, name: str) -> str:
        ident = f"v{len(self)}_{_SAFE.sub('_', name)}"
        self[name] = ident
        return ident


def _printer(scalar: bool):
    """numpy code over arrays (maximum/minimum, nested where for Piecewise), or scalar code
    for the compiled kernel (max/min builtins, conditional expressions)."""
    # SymPy (~0.5 s to import): only when code is generated, never on cached code
    import sympy as sp
    from sympy.printing.numpy import NumPyPrinter
    from sympy.printing.precedence import PRECEDENCE

    maximum, minimum = ("max", "min") if scalar else ("numpy.maximum", "numpy.minimum")
    # scalar code calls the math module and writes comparisons as operators: numba types a
    # numpy ufunc on a scalar far more slowly than math's function, for the same machine code
    # (the paper study's kernel compiled in 7.3 s instead of 10.2 s)
    math_names = {k: f"math.{v}" for k, v in _SCALAR_MATH.items()}

    class Printer(NumPyPrinter):
        if scalar:
            _kf = {**NumPyPrinter._kf, **math_names}

            # a negative integer exponent as a division, (1/x**n): x**-n.0 (NumPyPrinter's float
            # exponent, for numpy's integer arrays) calls libm's pow, which the vectorised
            # kernel (compile/kernel_lanes) can only call lane by lane (a third of the paper
            # study's kernel time), and numba's x**-n raises at x = 0 where 1/x is inf
            def _print_Pow(self, expr, rational=False):
                if expr.exp.is_integer and expr.exp.is_negative:
                    positive = expr.base if expr.exp == -1 else \
                        sp.Pow(expr.base, -expr.exp, evaluate=False)
                    return f"(1/{self.parenthesize(positive, PRECEDENCE['Mul'], strict=True)})"
                return self._hprint_Pow(expr, rational=rational, sqrt="math.sqrt")

            def _print_Relational(self, expr):
                return f"({self._print(expr.lhs)} {expr.rel_op} {self._print(expr.rhs)})"

            # a condition of several comparisons (compile/convexity's) as Python's own
            # operators: numpy's logical_and.reduce of a tuple does not compile in numba
            def _print_And(self, expr):
                return "(" + " and ".join(self._print(a) for a in expr.args) + ")"

            def _print_Or(self, expr):
                return "(" + " or ".join(self._print(a) for a in expr.args) + ")"

            def _print_Not(self, expr):
                return f"(not {self._print(expr.args[0])})"

        def _print_Max(self, expr):
            return self._nested(maximum, expr.args)

        def _print_Min(self, expr):
            return self._nested(minimum, expr.args)

        def _print_Piecewise(self, expr):
            # cheaper than numpy.select for the two or three pieces models have
            out = "numpy.nan"
            for value, cond in reversed(expr.args):
                v, c = self._print(value), self._print(cond)
                if cond == sp.true:
                    out = v
                elif scalar:
                    out = f"(({v}) if ({c}) else ({out}))"
                else:
                    out = f"numpy.where({c}, {v}, {out})"
            return out

        def _print_ImplicitBase(self, expr):  # a block solved by Newton (compile/implicit)
            return f"{type(expr).__name__}({', '.join(self._print(a) for a in expr.args)})"

        def _print_TableLookupBase(self, expr):
            return f"{type(expr).__name__}({', '.join(self._print(a) for a in expr.args)})"

        def _nested(self, fn, args):
            out = self._print(args[0])
            for a in args[1:]:
                out = f"{fn}({out}, {self._print(a)})"
            return out

    return Printer({"fully_qualified_modules": True, "allow_unknown_functions": False})


def _table_source(fn, scalar: bool) -> list[str]:
    """Constants and a function for one table lookup (compile/symbolic.TableLookupBase): the
    arithmetic of model/tables.lookup, O(1) per lookup on evenly spaced points."""
    table, name = fn.table, type(fn).__name__
    base = name.rsplit("_", 1)[0]
    n_dims = len(table.grid)
    lines = []
    for d, g in enumerate(table.grid):
        lines.append(f"{base}_g{d} = numpy.array({list(g)!r})")
    shape = tuple(len(g) for g in table.grid)
    lines.append(f"{base}_v = numpy.array({list(table.values)!r}).reshape({shape!r})")
    params = [f"u{d}" for d in range(n_dims)]
    body = [f"def {name}({', '.join(params)}):"]
    clip = "min(max({u}, {lo!r}), {hi!r})" if scalar else "numpy.clip({u}, {lo!r}, {hi!r})"
    for d, g in enumerate(table.grid):
        u, n, h = f"u{d}", len(g), uniform_step(g)
        if not scalar:
            body.append(f"    {u} = numpy.asarray({u}, dtype=numpy.float64)")
        body.append(f"    c{d} = {clip.format(u=u, lo=g[0], hi=g[-1])}")
        if h is not None:
            body.append(f"    s{d} = (c{d} - {g[0]!r})*{1 / h!r}")
            index = f"min(int(s{d}), {n - 2})" if scalar else \
                f"numpy.minimum(s{d}.astype(numpy.int64), {n - 2})"
            body.append(f"    k{d} = {index}")
        else:
            found = f"numpy.searchsorted({base}_g{d}, c{d}, side='right') - 1"
            body.append(f"    k{d} = " + (f"min(max({found}, 0), {n - 2})" if scalar else
                                        f"numpy.clip({found}, 0, {n - 2})"))
        body.append(f"    w{d} = {base}_g{d}[k{d} + 1] - {base}_g{d}[k{d}]")
        body.append(f"    t{d} = (c{d} - {base}_g{d}[k{d}])/w{d}")
        body.append(f"    o{d} = " + (f"({u} < {g[0]!r}) or ({u} > {g[-1]!r})" if scalar else
                                     f"({u} < {g[0]!r}) | ({u} > {g[-1]!r})"))
    v = f"{base}_v"
    by = set(fn.kind[1:]) if fn.kind != "value" else set()
    if n_dims == 1:
        z0, z1 = f"{v}[k0]", f"{v}[k0 + 1]"
        value = f"({z1} - {z0})/w0" if by else f"{z0} + t0*({z1} - {z0})"
    else:
        z = {(a, b): f"{v}[k0 + {a}, k1 + {b}]" for a in (0, 1) for b in (0, 1)}
        if by == {"0", "1"}:
            value = f"({z[1, 1]} - {z[1, 0]} - {z[0, 1]} + {z[0, 0]})/(w0*w1)"
        elif by == {"0"}:
            value = f"((1 - t1)*({z[1, 0]} - {z[0, 0]}) + t1*({z[1, 1]} - {z[0, 1]}))/w0"
        elif by == {"1"}:
            value = f"((1 - t0)*({z[0, 1]} - {z[0, 0]}) + t0*({z[1, 1]} - {z[1, 0]}))/w1"
        else:
            value = (f"(1 - t0)*(1 - t1)*{z[0, 0]} + t0*(1 - t1)*{z[1, 0]} + "
                     f"(1 - t0)*t1*{z[0, 1]} + t0*t1*{z[1, 1]}")
    # outside the points: a held table is flat there (its slopes 0), a refusing one has none
    outside = " or ".join(f"o{d}" for d in range(n_dims)) if scalar else \
        " | ".join(f"o{d}" for d in range(n_dims))
    flat_outside = " or ".join(f"o{d}" for d in sorted(by)) if scalar else \
        " | ".join(f"o{d}" for d in sorted(by))
    if table.extrapolation == "refuse":
        body.append(f"    value = {value}")
        body.append(f"    return numpy.nan if ({outside}) else value" if scalar else
                    f"    return numpy.where({outside}, numpy.nan, value)")
    elif by:
        body.append(f"    value = {value}")
        body.append(f"    return 0.0 if ({flat_outside}) else value" if scalar else
                    f"    return numpy.where({flat_outside}, 0.0, value)")
    else:
        body.append(f"    return {value}")
    lines += body
    if scalar:
        lines.append(f"{name} = numba.njit(cache=True, error_model='numpy')({name})")
    return lines


def generate_function(fname: str, args: list[str], assignments, outputs: list[str],
                      scalar: bool = False) -> str:
    """Source of `def fname(args...)` computing ``assignments`` [(name, expr)] in order and
    returning the ``outputs`` as a tuple. Common subexpressions are shared. ``scalar``
    writes code for one design point (for the compiled kernel) instead of numpy arrays."""
    # SymPy and compile/symbolic (built on it): only when code is generated
    import sympy as sp

    from hessdsl.compile.implicit import ImplicitBase
    from hessdsl.compile.symbolic import TableLookupBase

    printer = _printer(scalar)
    identifier = _Identifiers()
    rename = {sp.Symbol(a, real=True): sp.Symbol(identifier[a], real=True) for a in args}
    names = [n for n, _ in assignments]
    exprs = [sp.sympify(e).xreplace(rename) for _, e in assignments]
    local = {sp.Symbol(n, real=True): sp.Symbol(identifier[n], real=True) for n in names}
    exprs = [e.xreplace(local) for e in exprs]
    lookups = sorted({f for e in exprs for f in e.atoms(TableLookupBase)}, key=lambda f: type(
        f).__name__)
    lines = []
    for fn in {type(f).__name__: f for f in lookups}.values():
        lines += _table_source(fn, scalar)
    implicit = {f.block.name: f.block for e in exprs for f in e.atoms(ImplicitBase)}
    for name in sorted(implicit):
        lines += implicit[name].source(scalar)
    lines.append(f"def {fname}({', '.join(identifier[a] for a in args)}):")
    temporaries = sp.numbered_symbols("c_")
    for name, expr in zip(names, exprs, strict=True):
        # CSE per assignment: later assignments share work through the named variables
        replacements, (reduced,) = sp.cse([expr], symbols=temporaries, order="none")
        for sym, sub in replacements:
            lines.append(f"    {sym} = {printer.doprint(sub)}")
        lines.append(f"    {identifier[name]} = {printer.doprint(reduced)}")
    returned = ", ".join(identifier[o] for o in outputs)
    lines.append(f"    return ({returned}{',' if outputs else ''})")
    return "\n".join(lines) + "\n"


def load_functions(source: str) -> dict:
    """Execute generated source; returns its namespace (functions by name)."""
    namespace: dict = {"numpy": numpy, "math": math}  # scalar code calls math
    exec(_bytecode(source), namespace)  # noqa: S102 - our own code
    return namespace


@functools.lru_cache(maxsize=32)
def _bytecode(source: str):
    """The compiled source, from the cache folder when compiled before: Python compiles the
    paper study's functions in 20 ms a time, and reads them back in 1 ms."""
    key = diskcache.digest(sys.implementation.cache_tag, sys.version, source)
    data = diskcache.load_pickle("bytecode", key)
    if isinstance(data, bytes):
        try:
            return marshal.loads(data)
        except (EOFError, ValueError, TypeError):
            pass
    code = compile(source, "<hessdsl generated>", "exec")
    diskcache.store_pickle("bytecode", key, marshal.dumps(code))
    return code
