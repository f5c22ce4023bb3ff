"""Name resolution: a reference to a variable, a component, a package constant, time or a
user function, walked from the scope where it was written."""

from __future__ import annotations

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import arrays, units
from hessdsl.model.arrays import Arr
from hessdsl.model.flat import FlatVar
from hessdsl.model.instances import ANY, BOOLEAN, STRING, ArraySlot, Instance, VarSlot
from hessdsl.model.library import ClassEntry


class ReferencesMixin:
    """The Resolver's methods for names (see resolve.Resolver)."""

    def _ref(self, e: ast.Ref, inst: Instance, scope: ClassEntry):
        if len(e.name) == 1 and not e.subscripts and e.name[0] in self.loop:
            value = self.loop[e.name[0]]
            return ast.Num(float(value), f"{value:g}", span=e.span), units.DIMENSIONLESS
        if inst.entry.kind == "function":
            return self._function_ref(e, inst, scope)
        if e.name == ("time",) and not e.subscripts and "time" not in inst.elements:
            return self._time(e)
        return self._walk(e, inst, scope, inst, 0)

    def _time(self, e: ast.Ref):
        """The built-in `time`, in s: a known input of the model (the vehicle's clock)."""
        if "time" not in self.flat.variables:
            self.flat.variables["time"] = FlatVar("time", "input", "Real",
                                                  units.unit("s", e.span).dims, "s", (), e.span,
                                                  "the built-in time")
        return ast.Ref(("time",), span=e.span), self.flat.variables["time"].dims

    def _function_ref(self, e: ast.Ref, inst: Instance, scope: ClassEntry):
        """A name in a function body: one of its own variables, once it has a value."""
        if len(e.name) > 1 and not e.subscripts:
            const = self._package_constant(e, scope)
            if const is not None:
                return const
        name = e.name[0]
        frame = self.frames[-1]
        if len(e.name) > 1 or name not in frame:
            if name in inst.elements and len(e.name) == 1:
                raise HessError(Diagnostic(e.span, f"'{name}' is used before it is assigned"))
            raise HessError(Diagnostic(e.span, f"unknown name '{printer.expr(e)}' in function "
                                               f"'{inst.entry.name}'",
                                       ("a function sees its inputs, outputs and locals only",
                                        did_you_mean(name, list(inst.elements)))))
        value, dims = frame[name]
        subs = e.subscripts[0] if e.subscripts else ()
        if not subs:
            return value, dims
        shape = value.shape if isinstance(value, Arr) else ()
        picks = self.elab.picks(shape, name, subs, e, inst, scope, self.loop)
        items, shape = arrays.select(value.items, value.shape, picks)
        return (Arr(items, shape) if shape else items[0]), dims

    def _user_function(self, e: ast.Call, entry: ClassEntry, inst: Instance, scope: ClassEntry):
        """A call of a `function` class, inlined: its algorithm run on the resolved
        arguments, so the caller's equation holds the function's closed form."""
        if entry.qname in self._calling:
            raise HessError(Diagnostic(e.span, f"'{entry.name}' calls itself; recursive "
                                               "functions are not supported"))
        fn = self.elab.function(entry)
        inputs = [n for n, el in fn.elements.items() if "input" in el.decl.prefixes]
        outputs = [n for n, el in fn.elements.items() if "output" in el.decl.prefixes]
        if not outputs:
            raise HessError(Diagnostic(entry.node.span, f"function '{entry.name}' has no "
                                                        "output"))
        if len(e.args) > len(inputs):
            raise HessError(Diagnostic(e.span, f"'{entry.name}' takes {len(inputs)} inputs, "
                                               f"found {len(e.args)} arguments"))
        given = dict(zip(inputs, e.args, strict=False))
        for key, value in e.kwargs:
            if key not in inputs:
                raise HessError(Diagnostic(value.span, f"'{entry.name}' has no input '{key}'",
                                           (did_you_mean(key, inputs),)))
            if key in given:
                raise HessError(Diagnostic(value.span, f"input '{key}' is given twice"))
            given[key] = value
        frame: dict[str, tuple] = {}
        for name in inputs:
            if name in given:
                value, dims = self.expr(given[name], inst, scope)
                where = given[name].span
            else:
                slot = fn.elements[name]
                default = getattr(slot, "binding", None)
                if default is None:
                    raise HessError(Diagnostic(e.span, f"'{entry.name}' needs its input "
                                                       f"'{name}'"))
                self.frames.append(frame)
                try:
                    value, dims = self.expr(default.expr, fn, entry)
                finally:
                    self.frames.pop()
                where = default.expr.span
            frame[name] = self._assigned(fn.elements[name], value, dims, where, entry, "input")
        self.frames.append(frame)
        self._calling.append(entry.qname)
        try:
            for name, el in fn.elements.items():
                binding = getattr(el, "binding", None)
                if name not in inputs and binding is not None:
                    value, dims = self.expr(binding.expr, fn, entry)
                    frame[name] = self._assigned(el, value, dims, binding.expr.span, entry,
                                                 "value")
            for stmt in self.elab.function_body(entry):
                target = stmt.target
                if len(target.name) > 1 or target.subscripts or \
                        target.name[0] not in fn.elements:
                    raise HessError(Diagnostic(target.span, "an assignment sets an output or "
                                                            "a local of the function"))
                if target.name[0] in inputs:
                    raise HessError(Diagnostic(target.span, f"cannot assign to input "
                                                            f"'{target.name[0]}'"))
                value, dims = self.expr(stmt.value, fn, entry)
                frame[target.name[0]] = self._assigned(fn.elements[target.name[0]], value,
                                                       dims, stmt.span, entry, "value")
            if outputs[0] not in frame:
                raise HessError(Diagnostic(entry.node.span, f"output '{outputs[0]}' of "
                                                            f"'{entry.name}' is never "
                                                            "assigned"))
            return frame[outputs[0]]
        finally:
            self.frames.pop()
            self._calling.pop()

    def _assigned(self, el, value, dims, span: Span, entry: ClassEntry, what: str):
        """A value for a function variable, checked against its declaration."""
        slot = el.items[0] if isinstance(el, ArraySlot) else el
        name = el.decl.name
        if isinstance(el, ArraySlot) != isinstance(value, Arr):
            kind = "an array" if isinstance(el, ArraySlot) else "a scalar"
            raise HessError(Diagnostic(span, f"the {what} of '{name}' in '{entry.name}' must be "
                                             f"{kind}"))
        if isinstance(el, ArraySlot) and el.shape is not None and el.shape != value.shape:
            raise HessError(Diagnostic(span, f"size mismatch: '{name}' of '{entry.name}' has size "
                                             f"{arrays.shape_text(el.shape)}, its {what} "
                                             f"{arrays.shape_text(value.shape)}"))
        if isinstance(el, ArraySlot) and el.shape is None and len(value.shape) != len(
                el.decl.subscripts):
            raise HessError(Diagnostic(span, f"'{name}' of '{entry.name}' has "
                                             f"{len(el.decl.subscripts)} dimensions, its {what} "
                                             f"{len(value.shape)}"))
        want = self._var_dims(slot)
        if dims != ANY and want is not None and dims != want:
            def describe(d):
                return f"a {d}" if d in (STRING, BOOLEAN) else units.describe(d)

            what = (f"the argument '{name}' of '{entry.name}'" if what == "input" else
                    f"the value of '{name}' in '{entry.name}'")
            raise HessError(Diagnostic(span, f"{what} has unit {describe(dims)}, but '{name}' "
                                             f"is declared in {slot.unit_text or '1'} "
                                             f"({describe(want)})"))
        return value, (want if want is not None else dims)

    def _walk(self, e: ast.Ref, inst: Instance, scope: ClassEntry, cur: Instance, i: int):
        """Part ``i`` of ``e`` in ``cur``: a scalar, or an Arr over array elements (and over
        the elements of component arrays on the way: `p.E` of `Packs.Pack p[3]`)."""
        part = e.name[i]
        if i and cur.interface_names is not None and part not in cur.interface_names:
            raise HessError(Diagnostic(
                e.span, f"'{part}' is not an element of '{cur.interface.name}', the class "
                        f"'{'.'.join(e.name[:i])}' is constrained by",
                ("a replaceable component is used through its constraining class only",
                 did_you_mean(part, sorted(cur.interface_names)))))
        el = cur.elements.get(part)
        if el is None:
            if part in cur.broken:  # its declaration failed and was reported: no cascade
                raise HessError([])
            if i == 0 and not e.subscripts:
                const = self._package_constant(e, scope)
                if const is not None:
                    return const
            raise HessError(Diagnostic(
                e.span, f"unknown name '{'.'.join(e.name[:i + 1])}'"
                        + (f" in '{'.'.join(cur.path)}'" if i else ""),
                (did_you_mean(part, list(cur.elements)),)))
        subs = e.subscripts[i] if e.subscripts else ()
        if isinstance(el, ArraySlot):
            picks = (self.elab.picks(el.shape, el.decl.name, subs, e, inst, scope, self.loop)
                     if subs else [None] * len(el.shape))
            items, shape = arrays.select(el.items, el.shape, picks)
        elif subs:
            raise HessError(Diagnostic(e.span, f"'{part}' is not an array, it has no subscripts"))
        else:
            items, shape = [el], None
        last = i == len(e.name) - 1
        values = []
        for item in items:
            if isinstance(item, VarSlot):
                if not last:
                    raise HessError(Diagnostic(e.span, f"'{part}' is a variable, not a component"))
                values.append((ast.Ref((item.flat.name,), span=e.span), self._var_dims(item)))
            elif last:
                raise HessError(Diagnostic(
                    e.span, f"'{printer.expr(e)}' is a component, not a value",
                    (f"use one of its variables, e.g. {printer.expr(e)}."
                     f"{next(iter(item.elements), 'x')}",)))
            else:
                values.append(self._walk(e, inst, scope, item, i + 1))
        if shape is None or shape == ():  # a scalar, or every dimension indexed
            return values[0]
        dims = values[0][1] if values else ANY
        if values and isinstance(values[0][0], Arr):
            inner = values[0][0].shape
            return Arr([x for v, _ in values for x in v.items], shape + inner), dims
        return Arr([v for v, _ in values], shape), dims

    def _var_dims(self, slot: VarSlot):
        if slot.base_type == "String":
            return STRING
        if slot.base_type == "Boolean":
            return BOOLEAN
        return slot.dims

    def _package_constant(self, e: ast.Ref, scope: ClassEntry):
        """`Constants.g_n`: a constant declared in a package, inlined as its SI value."""
        if len(e.name) < 2:
            return None
        try:
            pkg = self.elab.lib.resolve(scope, e.name[:-1], e.span)
        except HessError:
            return None
        if not isinstance(pkg, ClassEntry) or pkg.node is None:
            return None
        decl = pkg.node.declaration(e.name[-1])
        if decl is None or "constant" not in decl.prefixes or decl.value is None:
            return None
        key = (pkg.qname, decl.name)
        if key in self._inlining:  # `constant Real g = P.g;`: would recurse forever
            raise HessError(Diagnostic(decl.span, f"constant '{'.'.join(key[0] + (key[1],))}'"
                                                  " is defined in terms of itself"))
        self._inlining.add(key)
        try:
            dummy = Instance(pkg.qname, pkg)
            return self.expr(decl.value, dummy, pkg)
        finally:
            self._inlining.discard(key)
