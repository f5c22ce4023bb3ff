"""SymPy assignments → Python source of vectorised numpy functions (with CSE), and loading it.

Generated source is plain text, so it can be cached on disk and loaded without SymPy.
"""

from __future__ import annotations

import re

import numpy

_SAFE = re.compile(r"[^A-Za-z0-9_]")


class _Identifiers(dict):
    """Injective flat name → Python identifier: 'hess.hp.cell.I' → 'v3_hess_hp_cell_I'."""

    def __missing__(self, name: str) -> str:
        ident = f"v{len(self)}_{_SAFE.sub('_', name)}"
        self[name] = ident
        return ident


def _printer(scalar: bool):
    """numpy code over arrays (maximum/minimum, nested where for Piecewise), or scalar code
    for the compiled kernel (max/min builtins, conditional expressions)."""
    import sympy as sp
    from sympy.printing.numpy import NumPyPrinter

    maximum, minimum = ("max", "min") if scalar else ("numpy.maximum", "numpy.minimum")

    class Printer(NumPyPrinter):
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

        def _nested(self, fn, args):
            out = self._print(args[0])
            for a in args[1:]:
                out = f"{fn}({out}, {self._print(a)})"
            return out

    return Printer({"fully_qualified_modules": True, "allow_unknown_functions": False})


def generate_function(fname: str, args: list[str], assignments, outputs: list[str],
                      scalar: bool = False) -> str:
    """Source of `def fname(args...)` computing ``assignments`` [(name, expr)] in order and
    returning the ``outputs`` as a tuple. Common subexpressions are shared. ``scalar``
    writes code for one design point (for the compiled kernel) instead of numpy arrays."""
    import sympy as sp

    printer = _printer(scalar)
    identifier = _Identifiers()
    rename = {sp.Symbol(a, real=True): sp.Symbol(identifier[a], real=True) for a in args}
    names = [n for n, _ in assignments]
    exprs = [sp.sympify(e).xreplace(rename) for _, e in assignments]
    local = {sp.Symbol(n, real=True): sp.Symbol(identifier[n], real=True) for n in names}
    exprs = [e.xreplace(local) for e in exprs]
    lines = [f"def {fname}({', '.join(identifier[a] for a in args)}):"]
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
    namespace: dict = {"numpy": numpy}
    exec(compile(source, "<hessdsl generated>", "exec"), namespace)  # noqa: S102 - our own code
    return namespace
