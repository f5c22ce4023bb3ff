"""The Resolver: equations, for/if, connect and assert of one flat model, resolved in the
scope where they were written, with their dimensions checked."""

from __future__ import annotations

from typing import TYPE_CHECKING

from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.lang import ast, printer
from hessdsl.model import arrays, connections, units
from hessdsl.model.arrays import Arr, ElementOf
from hessdsl.model.evaluate import references
from hessdsl.model.expressions import OperatorsMixin
from hessdsl.model.flat import FlatAssert, FlatEquation, FlatModel, FlatVar
from hessdsl.model.instances import ANY, BOOLEAN, STRING, Bound, Instance, VarSlot
from hessdsl.model.library import ClassEntry
from hessdsl.model.references import ReferencesMixin

if TYPE_CHECKING:
    from hessdsl.model.elaborate import Elaborator


class Resolver(ReferencesMixin, OperatorsMixin):
    """Resolves names and converts literals to SI while checking dimensions."""

    def __init__(self, elab: Elaborator, flat: FlatModel):
        self.elab = elab
        self.flat = flat
        self.failed: set[str] = set()  # variables whose binding failed (already reported)
        self._inlining: set[tuple] = set()  # package constants being inlined (cycle guard)
        self.loop: dict[str, float] = {}  # for-loop iterators in scope and their values
        self.connections: list[connections.Connection] = []
        self.initial = False  # resolving an initial equation section
        self.frames: list[dict[str, tuple]] = []  # the variables of the functions being inlined
        self.fixed: set[str] = set()  # parameters whose values are table points
        self._known_values: dict[str, float | None] = {}
        self._arrays_shape: tuple = ()
        self._calling: list[tuple[str, ...]] = []
        self._arrays: dict[tuple, tuple] = {}  # array values resolved once for their elements

    # -- variables
    def finish_variable(self, slot: VarSlot) -> None:
        v = slot.flat
        try:
            if slot.binding is not None:
                b = slot.binding
                if slot.base_type == "String":
                    if not isinstance(b.expr, ast.Str):
                        raise HessError(Diagnostic(b.expr.span, f"'{v.name}' is a String; "
                                                                "write a quoted string"))
                    v.value, v.value_file = b.expr, b.expr.span.path
                else:
                    v.value, dims = self._scalar(self.expr(b.expr, b.instance, b.scope), b, v,
                                                 "value")
                    self.require(dims, v, b.expr, "value")
            if "nominal" in slot.attrs:
                raise HessError(Diagnostic(slot.attrs["nominal"].expr.span,
                                           "'nominal' is not supported: the solver does not "
                                           "scale variables", ("remove it",)))
            if "fixed" in slot.attrs and not (isinstance(slot.attrs["fixed"].expr, ast.Bool)
                                              and slot.attrs["fixed"].expr.value):
                raise HessError(Diagnostic(slot.attrs["fixed"].expr.span,
                                           "only 'fixed = true' is supported: every state "
                                           "starts from its start value",
                                           ("remove it, or give the state an initial "
                                            "equation",)))
            for key in ("start", "min", "max"):
                if key in slot.attrs:
                    b = slot.attrs[key]
                    e, dims = self._scalar(self.expr(b.expr, b.instance, b.scope), b, v, key)
                    self.require(dims, v, b.expr, key)
                    setattr(v, key, e)
            v.limit_notes = {k: slot.notes[k] for k in ("min", "max") if k in slot.notes}
        except HessError as err:
            self.elab.report(err)
            self.failed.add(v.name)

    def _scalar(self, resolved, b: Bound, var: FlatVar, what: str):
        if isinstance(resolved[0], Arr):
            raise HessError(Diagnostic(b.expr.span, f"'{var.name}' is a scalar, but its {what} "
                                                    "is an array of size "
                                                    f"{arrays.shape_text(resolved[0].shape)}",
                                       ("declare it as an array, e.g. "
                                        f"{var.name.rsplit('.', 1)[-1]}[:]",)))
        return resolved

    def require(self, dims, var: FlatVar, expr: ast.Expr, what: str) -> None:
        if dims == ANY or var.dims is None:
            return
        if dims in (STRING, BOOLEAN):
            raise HessError(Diagnostic(expr.span, f"{what} of '{var.name}' must be a number"))
        if dims != var.dims:
            hints = []
            if isinstance(expr, ast.Num) and expr.unit is None:
                hints.append(f"write {expr.text} [{var.unit or '…'}]")
            raise HessError(Diagnostic(
                expr.span,
                f"{what} of '{var.name}' has unit {units.describe(dims)}, "
                f"but '{var.name}' is declared in {var.unit or '1'} "
                f"({units.describe(var.dims)})", tuple(hints)))

    # -- equations
    def equation(self, eq, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        if isinstance(eq, ast.Assert):
            self._assertion(eq, inst, scope)
            return []
        if isinstance(eq, ast.Connect):
            return self.connect(eq, inst, scope)
        if isinstance(eq, ast.For):
            return self._for(eq, inst, scope)
        lhs, dl = self.expr(eq.lhs, inst, scope)
        rhs, dr = self.expr(eq.rhs, inst, scope)
        if isinstance(lhs, Arr) or isinstance(rhs, Arr):
            shapes = [arrays.shape_text(x.shape) if isinstance(x, Arr) else "a scalar"
                      for x in (lhs, rhs)]
            if shapes[0] != shapes[1]:
                raise HessError(Diagnostic(eq.span, f"size mismatch: the left side is "
                                                    f"{shapes[0]}, the right side {shapes[1]}"))
            self._unit_consistent(eq, dl, dr)
            return [FlatEquation(a, b, eq.span, inst.path, eq.description)
                    for a, b in zip(lhs.items, rhs.items, strict=True)]
        self._unit_consistent(eq, dl, dr)
        return [FlatEquation(lhs, rhs, eq.span, inst.path, eq.description)]

    def _assertion(self, eq: ast.Assert, inst: Instance, scope: ClassEntry) -> None:
        """assert(condition, message) on parameters: kept for the design points (see
        evaluate.assertion_failures); one on variables is refused, not ignored."""
        condition, dims = self.expr(eq.condition, inst, scope)
        if dims != BOOLEAN:
            raise HessError(Diagnostic(eq.condition.span, "the first argument of assert() is a "
                                                          "condition, e.g. V_max > V_min"))
        others = sorted(r for r in references(condition)
                        if r in self.flat.variables and not self.flat.variables[r].is_parameter)
        if others:
            raise HessError(Diagnostic(
                eq.condition.span, f"assert() on '{others[0]}', which is a "
                                   f"{self.flat.variables[others[0]].variability}: only rules "
                                   "on parameters are checked",
                ("limit a variable with min/max in its declaration instead",)))
        self.flat.assertions.append(FlatAssert(condition, eq.message, eq.span, inst.path))

    def _for(self, eq: ast.For, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        """The equations once per value of the iterator (which hides a name of the model)."""
        values = self.elab.structural_array(eq.range, inst, scope, self.loop,
                                            "the range of a for loop")
        out: list[FlatEquation] = []
        outer = self.loop.get(eq.iterator)
        try:
            for v in values:
                self.loop[eq.iterator] = v
                for inner in eq.equations:
                    out.extend(self.equation(inner, inst, scope))
                if len(out) > arrays.MAX_ELEMENTS:
                    raise HessError(Diagnostic(eq.span, "the for loop makes more than "
                                                        f"{arrays.MAX_ELEMENTS} equations"))
        finally:
            if outer is None:
                self.loop.pop(eq.iterator, None)
            else:
                self.loop[eq.iterator] = outer
        return out

    def _unit_consistent(self, eq, dl, dr) -> None:
        if dl not in (ANY,) and dr not in (ANY,) and dl != dr:
            raise HessError(Diagnostic(
                eq.span, "equation is not unit-consistent: left side has unit "
                         f"{units.describe(dl) if dl not in (STRING, BOOLEAN) else dl}, "
                         f"right side has unit "
                         f"{units.describe(dr) if dr not in (STRING, BOOLEAN) else dr}"))

    def connect(self, eq: ast.Connect, inst: Instance, scope: ClassEntry) -> list[FlatEquation]:
        """connect(a, b) joins two connection sets; their equations are made once all
        connects are known (connections.equations)."""
        if self.initial:
            raise HessError(Diagnostic(eq.span, "connect() belongs in an equation section, not "
                                                "an initial equation section"))
        a = self._lookup_instance(eq.a, inst, scope)
        b = self._lookup_instance(eq.b, inst, scope)
        for ref, c in ((eq.a, a), (eq.b, b)):
            if c.entry.kind != "connector":
                raise HessError(Diagnostic(ref.span, "connect() joins two connectors",
                                           (f"'{printer.expr(ref)}' is a {c.entry.kind}",)))
        if a is b:
            raise HessError(Diagnostic(eq.span, f"'{printer.expr(eq.a)}' is connected to "
                                                "itself"))
        (pa, fa), (pb, fb) = connections.variables(a), connections.variables(b)
        for what, xs, ys in (("potential", pa, pb), ("flow", fa, fb)):
            names_a, names_b = [x.label or x.decl.name for x in xs], \
                [y.label or y.decl.name for y in ys]
            if names_a != names_b:
                raise HessError(Diagnostic(eq.span, f"connectors differ: {what} variables "
                                                    f"{names_a} of '{printer.expr(eq.a)}' and "
                                                    f"{names_b} of '{printer.expr(eq.b)}'",
                                           ("connect two connectors of one class",)))
            for x, y in zip(xs, ys, strict=True):
                if x.dims != y.dims:
                    raise HessError(Diagnostic(eq.span, f"connectors differ: '{x.decl.name}' "
                                                        f"has unit {units.describe(x.dims)} in "
                                                        f"'{printer.expr(eq.a)}' and "
                                                        f"{units.describe(y.dims)} in "
                                                        f"'{printer.expr(eq.b)}'"))
        self.connections.append(connections.Connection(
            a, len(eq.a.name) == 1, b, len(eq.b.name) == 1, eq.span, inst.path))
        return []

    def _lookup_instance(self, ref: ast.Ref, inst: Instance, scope: ClassEntry) -> Instance:
        el = self.elab._element_at(ref, inst, scope, self.loop)
        if not isinstance(el, Instance):
            raise HessError(Diagnostic(ref.span, f"'{printer.expr(ref)}' is not a component"))
        return el

    # -- expressions
    def expr(self, e: ast.Expr, inst: Instance, scope: ClassEntry):
        """(resolved expression, dims) — dims is a Dims, ANY, STRING or BOOLEAN."""
        method = getattr(self, "_" + type(e).__name__.lower())
        return method(e, inst, scope)

    def _num(self, e: ast.Num, inst, scope):
        if e.unit is None:
            return ast.Num(e.value, e.text, span=e.span), (ANY if e.value == 0 else
                                                           units.DIMENSIONLESS)
        info = units.unit(e.unit, e.span)
        return ast.Num(e.value * info.factor + info.offset, e.text, span=e.span), info.dims

    def _str(self, e, inst, scope):
        return e, STRING

    def _bool(self, e, inst, scope):
        return e, BOOLEAN

    def _setlit(self, e: ast.SetLit, inst, scope):
        """An array literal `{1, 2, 3}`, `{{1, 2}, {3, 4}}`, `{0, 0.5, 1} [V]`."""
        parts, d = [], ANY
        for item in e.items:
            value, di = self.expr(item, inst, scope)
            self._numeric(di, item)
            d = self._same(d, di, item, "the elements of an array")
            parts.append(value)
        arr = arrays.stack(parts, e.span)
        if e.unit is None:
            return arr, d
        info = units.unit(e.unit, e.span)
        if d not in (ANY, units.DIMENSIONLESS):
            raise HessError(Diagnostic(e.span, "the unit after an array applies to plain "
                                               f"numbers; these have {units.describe(d)}"))
        scaled = [ast.Num(x.value * info.factor + info.offset, x.text, span=x.span)
                  if isinstance(x, ast.Num) else
                  ast.Binary("*", x, ast.Num(info.factor, repr(info.factor), span=e.span),
                             span=e.span) for x in arr.items]
        return Arr(scaled, arr.shape), info.dims

    def _range(self, e: ast.Range, inst, scope):
        values = self.elab.range_of(e, inst, scope, self.loop)
        info = units.unit(e.unit, e.span) if e.unit else None
        if info is not None:
            values = [v * info.factor + info.offset for v in values]
        return Arr([ast.Num(v, f"{v:g}", span=e.span) for v in values], (len(values),)), \
            (info.dims if info else units.DIMENSIONLESS)

    def _colon(self, e, inst, scope):
        raise HessError(Diagnostic(e.span, "':' is an array size or a subscript, not a value"))

    def _elementof(self, e: ElementOf, inst, scope):
        key = (id(e.array), id(inst), id(scope))
        if key not in self._arrays:  # resolved once for all the elements of the array
            try:
                self._arrays[key] = self.expr(e.array, inst, scope)
            except HessError as err:
                # and its error once: a table of 1600 points whose rows differ in size was
                # read again for each of them (13 s, fuzzing found it)
                self._arrays[key] = err
        if isinstance(self._arrays[key], HessError):
            raise self._arrays[key]
        value, dims = self._arrays[key]
        if isinstance(value, Arr):
            if value.shape != e.shape:
                raise HessError(Diagnostic(e.array.span, f"size mismatch: '{e.target}' has size "
                                                         f"{arrays.shape_text(e.shape)}, its "
                                                         "value has size "
                                                         f"{arrays.shape_text(value.shape)}"))
            return value.items[e.position], dims
        if e.strict:
            raise HessError(Diagnostic(e.array.span, f"'{e.target}' is an array of size "
                                                     f"{arrays.shape_text(e.shape)}; its value "
                                                     "must be an array of that size",
                                       ("e.g. {…} or fill(value, n)",)))
        return value, dims
