"""Operators and built-in calls: unary/binary arithmetic on scalars and arrays, if
expressions, interpolation and the built-in functions, each with its dimension rule."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast
from hessdsl.lang.builtins import ARITY, FUNCTIONS, FUNCTIONS_DIMENSIONLESS
from hessdsl.model import arrays, tables, units
from hessdsl.model.arrays import Arr
from hessdsl.model.evaluate import evaluate, references
from hessdsl.model.instances import ANY, BOOLEAN, STRING
from hessdsl.model.library import ClassEntry


class OperatorsMixin:
    """The Resolver's methods for operators and calls (see resolve.Resolver)."""

    def _unary(self, e: ast.Unary, inst, scope):
        operand, d = self.expr(e.operand, inst, scope)
        if isinstance(operand, Arr):
            if e.op == "not":
                raise HessError(Diagnostic(e.span, "'not' needs a condition, not an array"))
            self._numeric(d, e.operand)
            return Arr([ast.Unary(e.op, x, span=e.span) for x in operand.items],
                       operand.shape), d
        if e.op == "not":
            if d != BOOLEAN:
                raise HessError(Diagnostic(e.span, "'not' needs a condition"))
            return ast.Unary("not", operand, span=e.span), BOOLEAN
        self._numeric(d, e.operand)
        return ast.Unary(e.op, operand, span=e.span), d

    def _numeric(self, d, e):
        if d in (STRING, BOOLEAN):
            raise HessError(Diagnostic(e.span, f"expected a number, found a {d}"))

    def _binary(self, e: ast.Binary, inst, scope):
        left, dl = self.expr(e.left, inst, scope)
        right, dr = self.expr(e.right, inst, scope)
        if isinstance(left, Arr) or isinstance(right, Arr):
            return self._array_binary(e, left, right, dl, dr)
        return self._scalar_binary(e, left, right, dl, dr)

    def _array_binary(self, e: ast.Binary, left, right, dl, dr):
        """Modelica's array arithmetic: + - between equal sizes, * / by a scalar, * between
        arrays the scalar or matrix product; the units as for scalars."""
        la, ra = isinstance(left, Arr), isinstance(right, Arr)
        one = ast.Num(1.0, "1", span=e.span)
        _, d = self._scalar_binary(e, one, right if not ra else one, dl, dr)

        def scalar(a, b):
            return ast.Binary(e.op, a, b, span=e.span)

        if e.op in ("+", "-") and la and ra:
            if left.shape != right.shape:
                raise HessError(Diagnostic(e.span, f"size mismatch for '{e.op}': "
                                                   f"{arrays.shape_text(left.shape)} and "
                                                   f"{arrays.shape_text(right.shape)}"))
            pairs = zip(left.items, right.items, strict=True)
            return Arr([scalar(a, b) for a, b in pairs], left.shape), d
        if e.op == "*" and la and ra:
            return arrays.product(left, right, e.span, scalar), d
        if e.op == "*" or (e.op == "/" and not ra):
            if la:
                return Arr([scalar(a, right) for a in left.items], left.shape), d
            return Arr([scalar(left, b) for b in right.items], right.shape), d
        hint = {"+": "'+' and '-' join arrays of one size; for a scalar, write a for loop",
                "-": "'+' and '-' join arrays of one size; for a scalar, write a for loop",
                "/": "divide an array by a scalar"}.get(e.op, "write a for loop over the "
                                                              "elements")
        raise HessError(Diagnostic(e.span, f"'{e.op}' is not defined between "
                                           f"{'an array' if la else 'a scalar'} and "
                                           f"{'an array' if ra else 'a scalar'}", (hint,)))

    def _scalar_binary(self, e: ast.Binary, left, right, dl, dr):
        out = ast.Binary(e.op, left, right, span=e.span)
        if e.op in ("and", "or"):
            if dl != BOOLEAN or dr != BOOLEAN:
                raise HessError(Diagnostic(e.span, f"'{e.op}' joins two conditions"))
            return out, BOOLEAN
        self._numeric(dl, e.left)
        self._numeric(dr, e.right)
        if e.op in ("+", "-", "<", "<=", ">", ">=", "==", "<>"):
            d = self._same(dl, dr, e, f"'{e.op}'")
            return out, (BOOLEAN if e.op not in ("+", "-") else d)
        a = units.DIMENSIONLESS if dl == ANY else dl
        b = units.DIMENSIONLESS if dr == ANY else dr
        if e.op == "*":
            return out, units.mul(a, b)
        if e.op == "/":
            return out, units.div(a, b)
        # "^": a dimensional base needs a constant exponent
        if b != units.DIMENSIONLESS:
            raise HessError(Diagnostic(e.right.span, "an exponent must be dimensionless, "
                                                     f"found {units.describe(b)}"))
        if a == units.DIMENSIONLESS:
            return out, a
        exponent = constant_value(right)
        if exponent is None or not math.isfinite(exponent):
            raise HessError(Diagnostic(e.right.span, "the exponent of a quantity with a unit "
                                                     "must be a constant number"))
        return out, units.power(a, Fraction(exponent).limit_denominator(1000))

    def _same(self, dl, dr, e, what):
        if dl == ANY:
            return dr
        if dr == ANY or dl == dr:
            return dl
        def describe(d):  # the branches of an if may be strings or conditions
            return f"a {d}" if d in (STRING, BOOLEAN) else units.describe(d)

        raise HessError(Diagnostic(e.span, f"{what} needs operands with the same unit, found "
                                           f"{describe(dl)} and {describe(dr)}"))

    def _if(self, e: ast.If, inst, scope):
        branches = []
        d = ANY
        for cond, value in e.branches:
            c, dc = self.expr(cond, inst, scope)
            if dc != BOOLEAN:
                raise HessError(Diagnostic(cond.span, "an if needs a condition, like x > 0"))
            v, dv = self.expr(value, inst, scope)
            d = self._same(d, dv, value, "the branches of an if")
            branches.append((c, v))
        other, do = self.expr(e.otherwise, inst, scope)
        d = self._same(d, do, e.otherwise, "the branches of an if")
        values = [v for _, v in branches] + [other]
        if any(isinstance(v, Arr) for v in values):  # elementwise, one condition for all
            shapes = {v.shape if isinstance(v, Arr) else None for v in values}
            if len(shapes) > 1:
                raise HessError(Diagnostic(e.span, "the branches of an if are arrays of "
                                                   "different sizes (or arrays and scalars)"))
            (shape,) = shapes
            return Arr([ast.If(tuple((c, v.items[k]) for c, v in branches), other.items[k],
                               span=e.span) for k in range(arrays.size(shape))], shape), d
        return ast.If(tuple(branches), other, span=e.span), d

    def _call(self, e: ast.Call, inst, scope):
        name = ".".join(e.func)
        if name == "interpolate":
            return self._interpolate(e, inst, scope)
        if name == "readColumn":
            values = self.elab.read_column(e)
            return Arr([ast.Num(v, repr(v), span=e.span) for v in values], (len(values),)), \
                units.DIMENSIONLESS
        if name not in FUNCTIONS:
            try:
                entry = self.elab.lib.resolve(scope, e.func, e.span)
            except HessError:
                entry = None
            if isinstance(entry, ClassEntry) and entry.kind == "function":
                return self._user_function(e, entry, inst, scope)
            raise HessError(Diagnostic(e.span, f"unknown function '{name}'",
                                       (did_you_mean(name, FUNCTIONS),)))
        if e.kwargs:
            raise HessError(Diagnostic(e.span, f"'{name}' takes no named arguments"))
        lo, hi = ARITY.get(name, (1, 1))
        if not lo <= len(e.args) <= hi:
            raise HessError(Diagnostic(e.span, f"'{name}' takes {lo} argument"
                                               f"{'s' if lo > 1 else ''}, found {len(e.args)}"))
        if name in ("zeros", "ones", "fill"):
            return self._filled(e, name, inst, scope)
        args, dims = [], []
        for a in e.args:
            r, d = self.expr(a, inst, scope)
            self._numeric(d, a)
            args.append(r)
            dims.append(d)
        if name in ("sum", "size") or any(isinstance(a, Arr) for a in args):
            return self._array_call(e, name, args, dims)
        if name in ("min", "max") and len(args) == 1:
            raise HessError(Diagnostic(e.span, f"{name}() of one argument takes an array"))
        return self._scalar_call(e, name, args, dims)

    def _interpolate(self, e: ast.Call, inst, scope):
        """`interpolate(x, y, u, extrapolation = "hold")`, or on a grid `interpolate(x, y, z,
        u, v, …)`: a Table of the points (known when the model is built) at the arguments."""
        kwargs = dict(e.kwargs)
        rule = kwargs.pop("extrapolation", None)
        if kwargs:
            raise HessError(Diagnostic(e.span, f"interpolate() has no argument "
                                               f"'{next(iter(kwargs))}'",
                                       ("its named argument is extrapolation",)))
        if not isinstance(rule, ast.Str) or rule.value not in tables.EXTRAPOLATION:
            raise HessError(Diagnostic(rule.span if rule is not None else e.span,
                                       "interpolate() needs its extrapolation rule: "
                                       "extrapolation = \"hold\" (the end values) or "
                                       "\"refuse\" (no value outside the points)"))
        if len(e.args) not in (3, 5):
            raise HessError(Diagnostic(e.span, "interpolate() takes x, y, u (1-D) or x, y, z, "
                                               f"u, v (2-D), found {len(e.args)} arguments"))
        dims = len(e.args) // 2
        grid, grid_dims = [], []
        for arg, what in zip(e.args[:dims], ("x", "y"), strict=False):
            values, d = self._table_points(arg, inst, scope, 1)
            if not values and self.elab._root_partial:
                # a partial class's table is given by its subclasses (Cells.TableCell)
                _, d_out = self._table_points(e.args[dims], inst, scope, dims)
                return ast.Num(math.nan, "nan", span=e.span), d_out
            tables.check_breakpoints(values, arg.span, what)
            grid.append(tuple(values))
            grid_dims.append(d)
        data = e.args[dims]
        values, d_out = self._table_points(data, inst, scope, dims)
        want = tuple(len(g) for g in grid)
        got = self._arrays_shape
        if got != want:
            raise HessError(Diagnostic(data.span, f"size mismatch: the table's points are "
                                                  f"{arrays.shape_text(want)}, its values "
                                                  f"{arrays.shape_text(got)}"))
        args = []
        for arg, d in zip(e.args[dims + 1:], grid_dims, strict=True):
            value, da = self.expr(arg, inst, scope)
            if isinstance(value, Arr):
                raise HessError(Diagnostic(arg.span, "interpolate() looks up one value: the "
                                                     "argument must be a scalar"))
            if d != da and ANY not in (d, da):
                raise HessError(Diagnostic(arg.span, "a table's argument has the unit of its "
                                                     f"points, {units.describe(d)}; found "
                                                     f"{units.describe(da)}"))
            args.append(value)
        return tables.table(args, grid, values, rule.value, e.span,
                            [a.span for a in e.args[:dims]], ("x", "y")), d_out

    def _table_points(self, arg, inst, scope, rank: int) -> tuple[list[float], object]:
        value, dims = self.expr(arg, inst, scope)
        if not isinstance(value, Arr) or len(value.shape) != rank:
            raise HessError(Diagnostic(arg.span, f"a table's points are an array of "
                                                 f"{rank} dimension{'s' if rank > 1 else ''}"))
        self._numeric(dims, arg)
        self._arrays_shape = value.shape
        return [self._known(x, arg.span) for x in value.items], dims

    def _known(self, e: ast.Expr, span: Span) -> float:
        """The number a resolved expression has when the model is built (its parameters
        become fixed: they cannot be swept)."""
        env = {}
        for name in references(e):
            var = self.flat.variables[name]
            if not var.is_parameter or var.value is None or isinstance(var.value, ast.Str):
                state = ("has no value" if var.is_parameter else f"is a {var.variability}")
                raise HessError(Diagnostic(span, "the points of a table must be known when the "
                                                 f"model is built, but '{name}' {state}"))
            if name not in self._known_values:
                self._known_values[name] = None  # a cycle was reported by parameter_order
                self._known_values[name] = self._known(var.value, span)
            if self._known_values[name] is None:
                raise HessError(Diagnostic(span, f"'{name}' is defined in terms of itself"))
            env[name] = self._known_values[name]
            self.fixed.add(name)
        with np.errstate(all="ignore"):
            value = float(evaluate(e, env))
        if not math.isfinite(value):
            raise HessError(Diagnostic(span, f"a table point is not a finite number ({value})"))
        return value

    def _filled(self, e: ast.Call, name: str, inst, scope):
        """zeros(n, …), ones(n, …), fill(value, n, …): sizes known when the model is built."""
        sizes = e.args[1:] if name == "fill" else e.args
        shape = []
        for a in sizes:
            n = self.elab.structural_value(a, inst, scope, self.loop, f"the size of {name}()")
            if n != int(n) or n < 0:
                raise HessError(Diagnostic(a.span, f"a size must be a whole number >= 0, "
                                                   f"found {n:g}"))
            shape.append(int(n))
        arrays.check_size(tuple(shape), e.span, f"{name}()")
        if name == "fill":
            value, d = self.expr(e.args[0], inst, scope)
            if isinstance(value, Arr):
                raise HessError(Diagnostic(e.args[0].span, "fill() repeats a scalar"))
        else:
            value, d = ast.Num(float(name == "ones"), "1" if name == "ones" else "0",
                               span=e.span), (units.DIMENSIONLESS if name == "ones" else ANY)
        return Arr([value] * arrays.size(tuple(shape)), tuple(shape)), d

    def _array_call(self, e: ast.Call, name: str, args, dims):
        """sum(), size(), min()/max() of an array, and the scalar functions elementwise."""
        first = args[0]
        if name in ("sum", "size") or (name in ("min", "max") and len(args) == 1):
            if not isinstance(first, Arr) or len([a for a in args if isinstance(a, Arr)]) > 1:
                raise HessError(Diagnostic(e.span, f"{name}() takes an array"
                                                   + (" and a dimension" if name == "size"
                                                      else "")))
        if name == "sum":
            return arrays.total(first.items, e.span), dims[0]
        if name == "size":
            if len(args) == 1:
                if len(first.shape) != 1:
                    raise HessError(Diagnostic(e.span, "size(a) of an array with several "
                                                       "dimensions: write size(a, k)"))
                n = first.shape[0]
            else:
                k = constant_value(args[1])
                if k is None or k != int(k) or not 1 <= k <= len(first.shape):
                    raise HessError(Diagnostic(e.args[1].span, "the dimension of size() must "
                                                               f"be 1..{len(first.shape)}"))
                n = first.shape[int(k) - 1]
            return ast.Num(float(n), str(n), span=e.span), units.DIMENSIONLESS
        if name in ("min", "max") and len(args) == 1:
            if not first.items:
                raise HessError(Diagnostic(e.span, f"{name}() of an empty array"))
            out = first.items[0]
            for x in first.items[1:]:
                out = ast.Call((name,), (out, x), span=e.span)
            return out, dims[0]
        if len(args) != 1:
            raise HessError(Diagnostic(e.span, f"{name}() of arrays: write a for loop over "
                                               "the elements"))
        results = [self._scalar_call(e, name, [x], dims) for x in first.items]
        d = results[0][1] if results else dims[0]
        return Arr([r for r, _ in results], first.shape), d

    def _scalar_call(self, e: ast.Call, name: str, args, dims):
        out = ast.Call((name,), tuple(args), span=e.span)
        d0 = units.DIMENSIONLESS if dims[0] == ANY else dims[0]
        if name == "der":
            if not isinstance(args[0], ast.Ref):
                raise HessError(Diagnostic(e.args[0].span, "der() takes a variable"))
            var = self.flat.variables[args[0].name[0]]
            if var.variability != "variable":
                raise HessError(Diagnostic(e.args[0].span,
                                           f"der() of {var.variability} '{var.name}' is always 0",
                                           ("a state must be a plain variable",)))
            var.is_state = True
            return out, units.div(d0, units.unit("s", e.span).dims)
        if name == "sqrt":
            return out, units.power(d0, Fraction(1, 2))
        if name == "sign":
            return out, units.DIMENSIONLESS
        if name in FUNCTIONS_DIMENSIONLESS:
            if d0 != units.DIMENSIONLESS:
                raise HessError(Diagnostic(e.args[0].span,
                                           f"the argument of {name}() must be dimensionless, "
                                           f"found {units.describe(d0)}"))
            return out, units.DIMENSIONLESS
        if name in ("min", "max"):
            return out, self._same(dims[0], dims[1], e, f"{name}()")
        return out, dims[0]


def constant_value(e: ast.Expr) -> float | None:
    """The value of a literal number or arithmetic on literals; None if it names anything."""
    if isinstance(e, ast.Num):
        return e.value
    if isinstance(e, ast.Unary) and e.op == "-":
        v = constant_value(e.operand)
        return None if v is None else -v
    if isinstance(e, ast.Binary) and e.op in "+-*/":
        a, b = constant_value(e.left), constant_value(e.right)
        if a is None or b is None or (e.op == "/" and b == 0):
            return None
        return {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else None}[e.op]
    return None
