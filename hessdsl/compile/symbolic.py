"""Flat expressions → SymPy. Imported only when something must be compiled (not on cache hits)."""

from __future__ import annotations

import hashlib

import sympy as sp

from hessdsl import diskcache
from hessdsl.lang import ast
from hessdsl.model import tables

_FUNCS = {
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt, "sin": sp.sin, "cos": sp.cos,
    "tan": sp.tan, "asin": sp.asin, "acos": sp.acos, "atan": sp.atan, "sinh": sp.sinh,
    "cosh": sp.cosh, "tanh": sp.tanh, "asinh": sp.asinh, "abs": sp.Abs, "sign": sp.sign,
    "ceil": sp.ceiling,
    "floor": sp.floor, "min": sp.Min, "max": sp.Max,
    "log10": lambda x: sp.log(x, 10),
}
_REL = {"<": sp.StrictLessThan, "<=": sp.LessThan, ">": sp.StrictGreaterThan,
        ">=": sp.GreaterThan, "==": sp.Eq, "<>": sp.Ne}


def symbol(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def der_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(f"der({name})", real=True)


class TableLookupBase(sp.Function):
    """A table lookup (ast.Table) or one of its derivatives, kept whole in SymPy: ``table``
    is the ast.Table, ``kind`` "value" or the derivative, e.g. "d0" (by the first argument),
    "d01". Linear pieces: a derivative by the same argument twice is 0."""

    table: ast.Table
    kind: str

    def fdiff(self, argindex=1):
        done = self.kind[1:] if self.kind != "value" else ""
        axis = str(argindex - 1)
        if axis in done:
            return sp.Integer(0)
        return table_function(self.table, "d" + "".join(sorted(done + axis)))(*self.args)


_TABLE_CLASSES: dict[tuple, type] = {}


def table_key(table: ast.Table) -> str:
    """A name for the table's points, the same in every process (code is cached by text)."""
    text = repr((table.grid, table.values, table.extrapolation))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def table_function(table: ast.Table, kind: str = "value") -> type:
    key = (table_key(table), kind)
    if key not in _TABLE_CLASSES:
        by = kind[1:] if kind != "value" else ""

        def numeric(*points, table=table, by=by):  # what lambdify calls (compile/solve.py)
            return tables.lookup(table, *points, by=by)

        _TABLE_CLASSES[key] = type(f"tbl_{key[0]}_{kind}", (TableLookupBase,),
                                   {"table": table, "kind": kind, "nargs": len(table.grid),
                                    "_imp_": staticmethod(numeric)})
    return _TABLE_CLASSES[key]


def to_sympy(e: ast.Expr):
    if isinstance(e, ast.Num):
        return sp.Integer(int(e.value)) if float(e.value).is_integer() and abs(e.value) < 2**53 \
            else sp.Float(e.value, 17)
    if isinstance(e, ast.Bool):
        return sp.true if e.value else sp.false
    if isinstance(e, ast.Ref):
        return symbol(e.name[0])
    if isinstance(e, ast.Unary):
        x = to_sympy(e.operand)
        return {"-": lambda: -x, "+": lambda: x, "not": lambda: sp.Not(x)}[e.op]()
    if isinstance(e, ast.Binary):
        a, b = to_sympy(e.left), to_sympy(e.right)
        if e.op in _REL:
            return _REL[e.op](a, b)
        return {"+": lambda: a + b, "-": lambda: a - b, "*": lambda: a * b, "/": lambda: a / b,
                "^": lambda: a ** b, "and": lambda: sp.And(a, b),
                "or": lambda: sp.Or(a, b)}[e.op]()
    if isinstance(e, ast.If):
        pieces = [(to_sympy(v), to_sympy(c)) for c, v in e.branches]
        pieces.append((to_sympy(e.otherwise), True))
        return sp.Piecewise(*pieces)
    if isinstance(e, ast.Table):
        return table_function(e)(*[to_sympy(a) for a in e.args])
    if isinstance(e, ast.Call):
        name = e.func[0]
        if name == "der":
            return der_symbol(e.args[0].name[0])
        return _FUNCS[name](*[to_sympy(a) for a in e.args])
    raise TypeError(f"cannot convert {type(e).__name__} to SymPy")


def linear_solution(residual, u):
    """u when the residual is linear in u (keeps the expression as the user wrote it)."""
    slope = sp.diff(residual, u)
    if u in slope.free_symbols or slope == 0 or slope.has(sp.Piecewise, sp.Derivative):
        return None
    rest = residual.subs(u, 0)
    return -rest if slope == 1 else (rest if slope == -1 else -rest / slope)


def cached_solve(f, symbols, **options):
    """``sp.solve(f, symbols, **options)``, kept in the cache folder under the exact forms
    of its arguments: a structural edit leaves most of a model's blocks as they were, and
    SymPy spends about a second of the paper's topology on the packs' quadratics and as
    much on the energy rate's stationary points (written with abstract coefficients, the
    same for many models). What involves a function of the study's own (a table) is solved
    each time: its pickled form would not be the same function. Raises as ``sp.solve``."""
    exprs = list(f) if isinstance(f, (list, tuple)) else [f]
    unknowns = list(symbols) if isinstance(symbols, (list, tuple)) else [symbols]
    own = any(not type(g).__module__.startswith("sympy")
              for e in (*exprs, *unknowns) for g in e.atoms(sp.Function))
    key = None if own or not diskcache.enabled() else diskcache.digest(
        "solve", diskcache.installed("sympy"), sp.srepr(f), sp.srepr(symbols),
        repr(sorted(options.items())))
    found = diskcache.load_pickle("solutions", key) if key else None
    if found is not None:
        return found
    solutions = sp.solve(f, symbols, **options)
    if key:
        diskcache.store_pickle("solutions", key, solutions)
    return solutions
