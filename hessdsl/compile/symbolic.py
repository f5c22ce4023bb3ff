"""Flat expressions → SymPy. Imported only when something must be compiled (not on cache hits)."""

from __future__ import annotations

import sympy as sp

from hessdsl.lang import ast

_FUNCS = {
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt, "sin": sp.sin, "cos": sp.cos,
    "tan": sp.tan, "asin": sp.asin, "acos": sp.acos, "atan": sp.atan, "sinh": sp.sinh,
    "cosh": sp.cosh, "tanh": sp.tanh, "abs": sp.Abs, "sign": sp.sign, "ceil": sp.ceiling,
    "floor": sp.floor, "min": sp.Min, "max": sp.Max,
    "log10": lambda x: sp.log(x, 10),
}
_REL = {"<": sp.StrictLessThan, "<=": sp.LessThan, ">": sp.StrictGreaterThan,
        ">=": sp.GreaterThan, "==": sp.Eq, "<>": sp.Ne}


def symbol(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def der_symbol(name: str) -> sp.Symbol:
    return sp.Symbol(f"der({name})", real=True)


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
    if isinstance(e, ast.Call):
        name = e.func[0]
        if name == "der":
            return der_symbol(e.args[0].name[0])
        return _FUNCS[name](*[to_sympy(a) for a in e.args])
    raise TypeError(f"cannot convert {type(e).__name__} to SymPy")
