"""Structural values: sizes, indices, ranges and file columns known when the model is built,
and the checks of user functions (their bodies and arities)."""

from __future__ import annotations

import math
from pathlib import Path

from hessdsl.diagnostics import Diagnostic, HessError, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import arrays, tables, units
from hessdsl.model.arrays import ElementOf
from hessdsl.model.flat import FlatModel, FlatVar
from hessdsl.model.instances import ArraySlot, Instance, VarSlot
from hessdsl.model.library import ClassEntry
from hessdsl.model.resolve import Resolver


class StructuralMixin:
    """The Elaborator's methods for values known before names are resolved."""

    def value_shape(self, e: ast.Expr, inst: Instance, scope: ClassEntry) -> tuple[int, ...]:
        """The shape of an array value, known before names are resolved: a literal, a range,
        or another array."""
        if isinstance(e, ast.SetLit):
            if not e.items:
                return (0,)
            inner = self.value_shape(e.items[0], inst, scope) if isinstance(
                e.items[0], (ast.SetLit, ast.Range)) else ()
            return (len(e.items), *inner)
        if isinstance(e, ast.Range):
            return (len(self.range_of(e, inst, scope, {})),)
        if isinstance(e, ast.Call) and e.func == ("readColumn",):
            return (len(self.read_column(e)),)
        if isinstance(e, (ast.Binary, ast.Unary)):  # an array scaled: readColumn(…)*(1 [V])
            for part in (getattr(e, "left", None), getattr(e, "right", None),
                         getattr(e, "operand", None)):
                if part is not None:
                    try:
                        return self.value_shape(part, inst, scope)
                    except HessError:
                        continue
        if isinstance(e, ast.Call) and e.func in (("fill",), ("zeros",), ("ones",)):
            sizes = e.args[1:] if e.func == ("fill",) else e.args
            return tuple(int(self.structural_value(a, inst, scope, {}, "a size")) for a in sizes)
        if isinstance(e, ast.Ref):
            el = self._element_at(e, inst, scope, {})
            if isinstance(el, ArraySlot):
                return el.shape
        raise HessError(Diagnostic(e.span, "the size of this value is not known when the "
                                           "model is built",
                                   ("write the size in the declaration, e.g. v[3]",)))

    def range_of(self, e: ast.Range, inst: Instance, scope: ClassEntry, loop) -> list[float]:
        what = "a range"
        start = self.structural_value(e.start, inst, scope, loop, what)
        step = 1.0 if e.step is None else self.structural_value(e.step, inst, scope, loop, what)
        stop = self.structural_value(e.stop, inst, scope, loop, what)
        return arrays.range_values(start, step, stop, e.span)

    def _element_at(self, e: ast.Ref, inst: Instance, scope: ClassEntry, loop):
        """The element a reference names (a VarSlot, Instance or ArraySlot), subscripts
        applied; for sizes and indices, before the flat model exists."""
        cur = inst
        subs = e.subscripts or ((),) * len(e.name)
        el = None
        for i, part in enumerate(e.name):
            if not isinstance(cur, Instance):
                raise HessError(Diagnostic(e.span, f"'{'.'.join(e.name[:i])}' is not a "
                                                   "component"))
            el = cur.elements.get(part)
            if el is None:
                if part in cur.broken:
                    raise HessError([])
                raise HessError(Diagnostic(e.span, f"unknown name '{'.'.join(e.name[:i + 1])}'",
                                           (did_you_mean(part, list(cur.elements)) or
                                            "a size can use the parameters declared before it",
                                            )))
            if subs[i]:
                if not isinstance(el, ArraySlot):
                    raise HessError(Diagnostic(e.span, f"'{part}' is not an array"))
                picks = self.picks(el.shape, el.decl.name, subs[i], e, inst, scope, loop)
                if None in picks:
                    raise HessError(Diagnostic(e.span, "':' selects several elements; one "
                                                       "is needed here"))
                el = arrays.select(el.items, el.shape, picks)[0][0]
            cur = el
        return el

    def picks(self, shape: tuple[int, ...], name: str, subs, e: ast.Ref, inst, scope,
              loop) -> list[int | None]:
        """0-based indices (None for `:`) of the subscripts of array ``name`` of ``shape``,
        each checked against its size (arrays of the model and of a function body alike)."""
        if len(subs) != len(shape):
            raise HessError(Diagnostic(e.span, f"'{name}' has {len(shape)} "
                                               f"dimension{'s' if len(shape) != 1 else ''}, "
                                               f"found {len(subs)} subscripts"))
        out: list[int | None] = []
        for sub, n in zip(subs, shape, strict=True):
            if isinstance(sub, ast.Colon):
                out.append(None)
                continue
            k = self.structural_value(sub, inst, scope, loop, "an index")
            if k != int(k):
                raise HessError(Diagnostic(sub.span, f"an index must be a whole number, "
                                                     f"found {k:g}"))
            if not 1 <= k <= n:
                raise HessError(Diagnostic(sub.span, f"index {int(k)} is out of range 1..{n} "
                                                     f"of '{name}'"))
            out.append(int(k) - 1)
        return out

    def structural_value(self, e: ast.Expr, inst: Instance, scope: ClassEntry, loop,
                         what: str, guard: tuple = ()) -> float:
        """The number a size, an index or a for range stands for, known when the model is
        built: literals, for-loop iterators and parameters with values (those parameters
        cannot be swept, see check_value_sweeps)."""
        def again(x, i=inst, s=scope, g=guard):
            return self.structural_value(x, i, s, loop, what, g)

        if isinstance(e, ast.Num):
            if e.unit is None:
                return e.value
            info = units.unit(e.unit, e.span)
            if info.dims != units.DIMENSIONLESS:
                raise HessError(Diagnostic(e.span, f"{what} is a count, without a unit"))
            return e.value * info.factor
        if isinstance(e, ast.Unary) and e.op in "+-":
            return -again(e.operand) if e.op == "-" else again(e.operand)
        if isinstance(e, ast.Binary) and e.op in ("+", "-", "*", "/", "^"):
            a, b = again(e.left), again(e.right)
            if e.op == "/" and b == 0:
                raise HessError(Diagnostic(e.span, f"{what} divides by zero"))
            return {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else 0.0,
                    "^": a ** b if a > 0 or b == int(b) else math.nan}[e.op]
        if isinstance(e, ast.Call) and len(e.func) == 1 and e.func[0] in (
                "ceil", "floor", "abs", "min", "max", "size") and not e.kwargs:
            name = e.func[0]
            if name == "size" and e.args and isinstance(e.args[0], ast.Ref):
                el = self._element_at(e.args[0], inst, scope, loop)
                if not isinstance(el, ArraySlot):
                    raise HessError(Diagnostic(e.args[0].span, "size() takes an array"))
                dim = int(again(e.args[1])) if len(e.args) == 2 else 1
                if not 1 <= dim <= len(el.shape):
                    raise HessError(Diagnostic(e.span, f"'{el.decl.name}' has no dimension "
                                                       f"{dim}"))
                return float(el.shape[dim - 1])
            values = [again(a) for a in e.args]
            if name in ("min", "max") and len(values) == 2:
                return min(values) if name == "min" else max(values)
            if len(values) == 1 and name != "size":
                x = values[0]
                return float({"ceil": math.ceil, "floor": math.floor, "abs": abs,
                              "min": float, "max": float}[name](x))
        if isinstance(e, ast.Ref):
            if len(e.name) == 1 and not e.subscripts and e.name[0] in loop:
                return float(loop[e.name[0]])
            el = self._element_at(e, inst, scope, loop)
            if not isinstance(el, VarSlot):
                raise HessError(Diagnostic(e.span, f"{what} must be a number; "
                                                   f"'{printer.expr(e)}' is not a scalar"))
            return self._slot_value(el, e, what, guard)
        if isinstance(e, ElementOf):
            if isinstance(e.array, ast.Call) and e.array.func == ("readColumn",):
                return self.read_column(e.array)[e.position]
            if isinstance(e.array, (ast.SetLit, ast.Range)):
                values = self.structural_array(e.array, inst, scope, loop, what)
                return values[e.position]
            if isinstance(e.array, ast.Ref):
                el = self._element_at(e.array, inst, scope, loop)
                if isinstance(el, ArraySlot) and isinstance(el.items[e.position], VarSlot):
                    return self._slot_value(el.items[e.position], e.array, what, guard)
            return again(e.array)
        raise HessError(Diagnostic(e.span, f"{what} must be a number known when the model is "
                                           f"built, found '{printer.expr(e)}'"))

    def _slot_value(self, el: VarSlot, e: ast.Expr, what: str, guard: tuple) -> float:
        """A parameter's value as a size or index (it cannot be swept from then on)."""
        if el.decl.variability not in ("parameter", "constant") or el.binding is None:
            state = (f"is a {el.decl.variability}" if el.decl.variability not in
                     ("parameter", "constant") else "has no value")
            raise HessError(Diagnostic(e.span, f"{what} must be known when the model is built, "
                                               f"but '{el.label or el.decl.name}' {state}",
                                       ("use a parameter with a value",)))
        if id(el) in guard:
            raise HessError(Diagnostic(e.span, f"'{el.label or el.decl.name}' is defined in "
                                               "terms of itself"))
        self.structural.add(id(el))
        b = el.binding
        return self.structural_value(b.expr, b.instance, b.scope, {}, what, (*guard, id(el)))

    def structural_array(self, e: ast.Expr, inst: Instance, scope: ClassEntry, loop,
                         what: str) -> list[float]:
        """The numbers of a literal, range or parameter array (a for range), row-major."""
        if isinstance(e, ast.Range):
            return self.range_of(e, inst, scope, loop)
        if isinstance(e, ast.SetLit):
            out = []
            for item in e.items:
                if isinstance(item, ast.SetLit):
                    out.extend(self.structural_array(item, inst, scope, loop, what))
                else:
                    out.append(self.structural_value(item, inst, scope, loop, what))
            return out
        if isinstance(e, ast.Ref):
            el = self._element_at(e, inst, scope, loop)
            if isinstance(el, ArraySlot) and all(isinstance(x, VarSlot) for x in el.items):
                return [self._slot_value(x, e, what, ()) for x in el.items]
        raise HessError(Diagnostic(e.span, f"{what} must be a range like 1:n or an array of "
                                           "numbers known when the model is built"))


    def read_column(self, e: ast.Call) -> list[float]:
        """`readColumn("ocv.csv", "soc")`: a column of a CSV file next to the .hess file."""
        if len(e.args) != 2 or not all(isinstance(a, ast.Str) for a in e.args) or e.kwargs:
            raise HessError(Diagnostic(e.span, "readColumn() takes a file name and a column "
                                               "name, both strings",
                                       ('e.g. readColumn("data/ocv.csv", "soc")',)))
        path = (Path(e.span.path).parent / e.args[0].value).resolve()
        cache = self.__dict__.setdefault("_columns", {})
        key = (path, e.args[1].value)
        if key not in cache:
            cache[key] = tables.read_column(path, e.args[1].value, e.args[0].span)
        return cache[key]

    def columns_read(self) -> list[Path]:
        """The CSV files read so far (what a cached model depends on besides the library)."""
        return sorted({path for path, _ in self.__dict__.get("_columns", {})})

    def function(self, entry: ClassEntry) -> Instance:
        """A function class as an instance: its variables with their types (cached)."""
        cache = self.__dict__.setdefault("_functions", {})
        if entry.qname not in cache:
            cache[entry.qname] = self.instantiate(entry, (entry.qname[-1],), {})
        return cache[entry.qname]

    def function_body(self, entry: ClassEntry) -> list[ast.Assign]:
        """The algorithm, or an equation section of explicit `output = expression`."""
        body = list(entry.node.algorithm)
        for eq in entry.node.equations:
            if not isinstance(eq, ast.Equation) or not isinstance(eq.lhs, ast.Ref):
                raise HessError(Diagnostic(eq.span, "a function's equation sets one variable: "
                                                    "'y = expression'",
                                           ("or write an algorithm: y := expression;",)))
            body.append(ast.Assign(eq.lhs, eq.rhs, eq.description, span=eq.span))
        if entry.node.initial_equations:
            raise HessError(Diagnostic(entry.node.initial_equations[0].span,
                                       "a function has no initial equations"))
        return body

    def check_function(self, entry: ClassEntry) -> tuple[int, int]:
        """(inputs, outputs) of a function whose body resolves with every input given."""
        fn = self.function(entry)
        self.fail_if_errors()
        inputs = [n for n, el in fn.elements.items() if "input" in el.decl.prefixes]
        flat = FlatModel(entry.name, "function")
        args = []
        for n in inputs:
            el = fn.elements[n]
            if isinstance(el, ArraySlot):
                shape = el.shape or (2,) * len(el.decl.subscripts)
                args.append(ast.Call(("fill",), (ast.Ref((n,), span=el.decl.span),
                                                 *(ast.Num(float(k), str(k)) for k in shape)),
                                     span=el.decl.span))
            else:
                args.append(ast.Ref((n,), span=el.decl.span))
            item = el.items[0] if isinstance(el, ArraySlot) else el
            flat.variables[n] = FlatVar(n, "input", item.base_type, item.dims, item.unit_text,
                                        (), item.decl.span)
        probe = Instance((), entry)
        for n in inputs:  # the probe's own inputs stand for the arguments
            item = fn.elements[n].items[0] if isinstance(fn.elements[n], ArraySlot) \
                else fn.elements[n]
            probe.elements[n] = VarSlot(item.decl, probe, entry, item.base_type, item.unit_text,
                                        item.dims, None, {}, flat=flat.variables[n])
        probe.entry = ClassEntry(entry.qname + ("<call>",), ast.ClassDef("model", "call"),
                                 entry.file, entry)
        call = ast.Call(entry.qname, tuple(args), span=entry.node.span)
        Resolver(self, flat).expr(call, probe, entry)
        outputs = [n for n, el in fn.elements.items() if "output" in el.decl.prefixes]
        return len(inputs), len(outputs)
