"""Instantiation: a class and its modifiers → the instance tree (extends flattened, modifiers
merged outer-first, replaceable components redeclared, array declarations expanded)."""

from __future__ import annotations

import math

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast
from hessdsl.lang.builtins import ATTRIBUTES
from hessdsl.model import arrays, connections, units
from hessdsl.model.arrays import ElementOf
from hessdsl.model.instances import (
    MAX_INSTANCES,
    ArraySlot,
    Bound,
    Instance,
    ModNode,
    ModTree,
    VarSlot,
    element_mods,
    merge,
)
from hessdsl.model.library import ClassEntry


class InstantiateMixin:
    """The Elaborator's instantiation methods (see elaborate.Elaborator)."""

    # -- modifiers
    def mod_tree(self, mods, instance: Instance, scope: ClassEntry) -> ModTree:
        tree: ModTree = {}
        for m in mods:
            if isinstance(m, ast.Redeclaration):
                target = self.lib.resolve(scope, m.class_name, m.span)
                if not isinstance(target, ClassEntry):
                    raise HessError(Diagnostic(m.span, "redeclare needs a model class"))
                node = ModNode(redeclare=(target, self.mod_tree(m.mods, instance, scope)),
                               span=m.span)
            else:
                node = ModNode(value=Bound(m.value, instance, scope) if m.value else None,
                               sub=self.mod_tree(m.mods, instance, scope), span=m.span,
                               description=m.description)
            # a.b.c = v  →  a(b(c = v))
            for name in reversed(m.path[1:]):
                node = ModNode(sub={name: node}, span=m.span)
            head = m.path[0]
            tree = merge({head: node}, tree) if head not in tree else merge(tree, {head: node})
        return tree

    # -- instantiation
    def instantiate(self, entry: ClassEntry, path: tuple[str, ...], mods: ModTree,
                    depth: int = 0) -> Instance:
        if depth > 64:
            raise HessError(Diagnostic(entry.node.span if entry.node else Span(entry.name),
                                       f"components nest more than 64 deep in '{entry.name}'",
                                       ("does a model contain itself?",)))
        if not self._open:  # a model, or a function checked on its own: the budget's owner
            self._root_span = entry.node.span if entry.node else None
        # components of components …: exponential growth, refused before it is built when
        # the class's own declarations already guarantee too many instances
        if self._instances + self._fewest_instances(entry, ()) > MAX_INSTANCES:
            root = self._open[0] if self._open else entry.qname
            raise HessError(Diagnostic(self._root_span or Span(entry.name),
                                       f"'{'.'.join(root)}' has more than {MAX_INSTANCES} "
                                       "component instances",
                                       ("do components contain several components each, many "
                                        "levels deep?",)))
        self._instances += 1
        self._open.append(entry.qname)
        try:
            return self._instantiate(entry, path, mods, depth)
        finally:
            self._open.pop()

    def _fewest_instances(self, entry: ClassEntry, open_: tuple[tuple[str, ...], ...]) -> int:
        """A lower bound of the instances one `entry` makes: itself and its elements' (its
        bases' included), where no modifier can take them away. A replaceable component may
        become any class and an array sized by a parameter may be empty: they count 1 and 0;
        what is refused at its own line (a name declared twice, an array over the size
        limit) counts 0, so that its own error is the one reported."""
        return 1 + sum(self._fewest_elements(entry, open_).values())

    def _fewest_elements(self, entry: ClassEntry,
                         open_: tuple[tuple[str, ...], ...]) -> dict[str, int]:
        """Element name → fewest instances, the first declaration of a name winning as in
        _instantiate (bases first)."""
        known = self._fewest.get(entry.qname)
        if known is not None:
            return known
        node = entry.node
        if node is None or entry.qname in open_ or len(open_) > 64:
            return {}  # a cycle or a package: reported where it is instantiated
        open_ = (*open_, entry.qname)
        elements: dict[str, int] = {}
        for ext in node.extends:
            base = self._resolved_or_none(entry, ext.base)
            if base is not None and base.kind != "type":
                for name, n in self._fewest_elements(base, open_).items():
                    elements.setdefault(name, n)
        for decl in node.declarations:
            if decl.name in elements:
                continue
            declared = self._resolved_or_none(entry, decl.type_name)
            if declared is None or declared.kind in ("type", "package", "function"):
                elements[decl.name] = 0
                continue
            size = 1
            for sub in decl.subscripts:
                literal = (isinstance(sub, ast.Num) and math.isfinite(sub.value)
                           and sub.value >= 0 and sub.value == int(sub.value))
                size *= int(sub.value) if literal else 0
            if size > arrays.MAX_ELEMENTS:
                size = 0
            if size and "replaceable" not in decl.prefixes:
                size *= self._fewest_instances(declared, open_)
            elements[decl.name] = size
        self._fewest[entry.qname] = elements
        return elements

    def _resolved_or_none(self, scope: ClassEntry, name) -> ClassEntry | None:
        try:
            found = self.lib.resolve(scope, name, Span(scope.name))
        except HessError:
            return None  # reported where the class is instantiated
        return found if isinstance(found, ClassEntry) else None

    def _instantiate(self, entry: ClassEntry, path: tuple[str, ...], mods: ModTree,
                     depth: int) -> Instance:
        inst = Instance(path, entry)
        decls: list[tuple[ast.Declaration, ClassEntry]] = []
        inherited_mods: ModTree = {}
        self._collect(entry, inst, decls, (), lambda t: inherited_mods.update(
            merge(inherited_mods, t)))
        effective = merge(mods, inherited_mods)
        seen: dict[str, ast.Declaration] = {}
        for decl, scope in decls:
            if decl.name in seen:
                self.report(HessError(Diagnostic(
                    decl.span, f"'{decl.name}' is declared twice in '{entry.name}'",
                    (f"first declared at {seen[decl.name].span}",))))
                continue
            seen[decl.name] = decl
            node = effective.get(decl.name)
            if node is not None:
                node.used = True
            try:
                inst.elements[decl.name] = self._element(decl, scope, inst, node, depth)
            except HessError as err:
                self.report(err)
                inst.broken.add(decl.name)
        if entry.kind == "connector":
            for name, el in inst.elements.items():
                if isinstance(el, Instance) or (isinstance(el, ArraySlot) and el.items and
                                                isinstance(el.items[0], Instance)):
                    self.report(HessError(Diagnostic(
                        seen[name].span, f"connector '{entry.name}' holds a component "
                                         f"'{name}'; a connector holds variables only",
                        ("nested connectors are not supported: declare the variables "
                         "themselves",))))
            potential, flow = connections.variables(inst)
            if len(potential) != len(flow):
                self.report(HessError(Diagnostic(
                    entry.node.span, f"connector '{entry.name}' is unbalanced: {len(flow)} flow "
                                     f"and {len(potential)} potential variables",
                    ("Modelica needs as many flow as potential variables, e.g. a Pin with "
                     "Voltage v and flow Current i",))))
        for name, node in effective.items():
            if not node.used and name not in inst.elements:
                self.report(HessError(Diagnostic(
                    node.span or Span(entry.name),
                    f"'{entry.name}' has no element '{name}' to modify",
                    (did_you_mean(name, list(seen)),))))
        return inst

    def _collect(self, entry: ClassEntry, inst: Instance, decls, chain, add_mods) -> None:
        """Gather declarations and equations of ``entry`` and its bases (extends flattened)."""
        node = entry.node
        if node is None or node.kind == "package":
            raise HessError(Diagnostic(node.span if node else Span(entry.name),
                                       f"'{entry.name}' is a package, not a model"))
        if entry.qname in chain:
            cycle = " -> ".join(".".join(q) for q in (*chain, entry.qname))
            raise HessError(Diagnostic(node.span, f"extends cycle: {cycle}",
                                       ("a class cannot extend itself, directly or indirectly",)))
        if len(chain) >= 64:  # each level recurses: a long chain would hit the recursion limit
            raise HessError(Diagnostic(node.span, f"classes extend each other more than 64 deep"
                                                  f" above '{entry.name}'"))
        inst.bases.append(entry)
        for ext in node.extends:
            try:
                base = self.lib.resolve(entry, ext.base, ext.span)
                if not isinstance(base, ClassEntry):
                    raise HessError(Diagnostic(ext.span, f"cannot extend builtin type "
                                                         f"'{base.name}' in a model"))
                # modifiers of this extends clause win over those deeper in the chain
                own = self.mod_tree(ext.mods, inst, entry)
                inner: ModTree = {}
                self._collect(base, inst, decls, (*chain, entry.qname),
                              lambda t, inner=inner: inner.update(merge(inner, t)))
                add_mods(merge(own, inner))
            except HessError as err:
                self.report(err)
        decls.extend((d, entry) for d in node.declarations)
        inst.equations.extend((e, entry) for e in node.equations)
        inst.initial.extend((e, entry) for e in node.initial_equations)
        inst.objectives.extend((o, entry) for o in node.objectives)

    def _element(self, decl: ast.Declaration, scope: ClassEntry, owner: Instance,
                 node: ModNode | None, depth: int):
        own_mods = self.mod_tree(decl.mods, owner, scope)
        outer_sub = node.sub if node else {}
        mods = merge(outer_sub, own_mods)
        binding = node.value if node and node.value else (
            Bound(decl.value, owner, scope) if decl.value is not None else None)
        declared = self.lib.resolve(scope, decl.type_name,
                                    decl.type_span if decl.type_span.line else decl.span)
        if not owner.path:
            self._top_spans[decl.name] = decl.span
        if decl.constraint is not None and "replaceable" not in decl.prefixes:
            raise HessError(Diagnostic(decl.constraint_span, "constrainedby belongs to a "
                                                             "replaceable declaration",
                                       (f"write 'replaceable {'.'.join(decl.type_name)} "
                                        f"{decl.name} constrainedby …'",)))
        component = isinstance(declared, ClassEntry) and declared.kind != "type"
        if decl.constraint is not None and not component:
            raise HessError(Diagnostic(decl.constraint_span, "constrainedby applies to "
                                                             "components of a model class, "
                                                             f"not to a {declared.name}"))
        if not decl.subscripts:
            return self._one(decl, decl.name, scope, owner, declared, node, mods, binding,
                             depth, component)
        if owner.entry.kind == "function" and not component and binding is None and any(
                isinstance(sub, ast.Colon) for sub in decl.subscripts):
            # `input Real x[:]`: any size; one element stands for the declared type
            return ArraySlot(decl, None, [self._one(decl, decl.name, scope, owner, declared,
                                                    node, mods, None, depth, False)])
        shape = self._shape(decl, owner, scope, None if component else binding)
        items = []
        for k, index in enumerate(arrays.indices(shape)):
            item_binding = binding
            if binding is not None and not component:
                item_binding = Bound(ElementOf(binding.expr, k, shape, True, decl.name,
                                               span=binding.expr.span),
                                     binding.instance, binding.scope)
            items.append(self._one(decl, arrays.label(decl.name, index), scope, owner,
                                   declared, node, element_mods(mods, k, shape, decl.name),
                                   item_binding, depth, component))
        return ArraySlot(decl, shape, items)

    def _one(self, decl, label: str, scope, owner, declared, node, mods, binding, depth,
             component: bool):
        if component:
            return self._component(decl, label, scope, owner, declared, node, mods, binding,
                                   depth)
        slot = self._variable(decl, scope, owner, declared, mods, binding)
        slot.label = label
        return slot

    def _shape(self, decl: ast.Declaration, owner: Instance, scope: ClassEntry,
               binding: Bound | None) -> tuple[int, ...]:
        """The sizes of an array declaration: parameters known when the model is built, or
        `:` for the size of the value."""
        shape = []
        for dim, sub in enumerate(decl.subscripts):
            if isinstance(sub, ast.Colon):
                if binding is None:
                    raise HessError(Diagnostic(sub.span, f"'{decl.name}' has a size ':' but "
                                                         "no value to take it from",
                                               (f"give the size, e.g. {decl.name}[3]",)))
                value_shape = self.value_shape(binding.expr, binding.instance, binding.scope)
                if dim >= len(value_shape):
                    raise HessError(Diagnostic(binding.expr.span, f"the value of "
                                                                  f"'{decl.name}' has "
                                                                  f"{len(value_shape)} "
                                                                  "dimensions, fewer than "
                                                                  "its declaration"))
                shape.append(value_shape[dim])
                continue
            n = self.structural_value(sub, owner, scope, {}, "the size of an array")
            if not math.isfinite(n) or n != int(n) or n < 0:
                raise HessError(Diagnostic(sub.span, f"the size of '{decl.name}' must be a "
                                                     f"whole number >= 0, found {n:g}"))
            shape.append(int(n))
        arrays.check_size(tuple(shape), decl.span, f"'{decl.name}'")
        return tuple(shape)


    def _component(self, decl: ast.Declaration, label: str, scope: ClassEntry,
                   owner: Instance, declared: ClassEntry, node: ModNode | None, mods: ModTree,
                   binding, depth: int) -> Instance:
        """A component; a replaceable one may get another class that fits its constraint."""
        constraint = declared
        if decl.constraint is not None:
            constraint = self.lib.resolve(scope, decl.constraint, decl.constraint_span)
            if not isinstance(constraint, ClassEntry) or constraint.kind in ("type", "package"):
                raise HessError(Diagnostic(decl.constraint_span,
                                           f"constrainedby needs a model class, found "
                                           f"'{'.'.join(decl.constraint)}'"))
            # Modelica: the constraint's modifiers apply to the component too
            mods = merge(mods, self.mod_tree(decl.constraint_mods, owner, scope))
        redeclared = node.redeclare if node else None
        if redeclared is None and binding is not None:
            redeclared = self._class_value(binding)
        where = node.span if node and node.span else decl.span
        cls = declared
        if redeclared is not None:
            new_cls, new_mods = redeclared
            if "replaceable" not in decl.prefixes:
                raise HessError(Diagnostic(
                    where, f"'{decl.name}' is not replaceable, so its class cannot be changed",
                    (f"declare it 'replaceable {'.'.join(decl.type_name)} {decl.name}'",)))
            if new_cls.kind in ("type", "package"):
                raise HessError(Diagnostic(where, f"'{new_cls.name}' is a {new_cls.kind}; "
                                                  f"'{decl.name}' needs a model class"))
            if new_cls.node.partial and not self._root_partial:
                raise HessError(Diagnostic(where, f"'{new_cls.name}' is partial and cannot "
                                                  f"replace '{decl.name}'",
                                           ("use one of its subclasses",)))
            cls, mods = new_cls, merge(new_mods, mods)
        elif cls.node is not None and cls.node.partial and "replaceable" not in decl.prefixes:
            raise HessError(Diagnostic(decl.type_span if decl.type_span.line else decl.span,
                                       f"'{cls.name}' is partial and cannot be instantiated",
                                       ("use one of its subclasses",)))
        elif cls.node is not None and cls.node.partial:
            self._unreplaced.append((owner.path + (label,), cls, constraint, decl))
        if cls.kind == "function":
            raise HessError(Diagnostic(where, f"'{cls.name}' is a function; call it, e.g. "
                                              f"{cls.qname[-1]}(…)"))
        if redeclared is not None and cls.qname in self._open:  # blame the replacement
            raise HessError(Diagnostic(
                where, f"'{cls.name}' cannot replace '{decl.name}': a '{cls.name}' would "
                       "contain itself", (f"'{decl.name}' needs a class that fits "
                                          f"'{constraint.name}'",)))
        if cls.qname in self._open:
            raise HessError(Diagnostic(
                decl.span, f"'{decl.name}' is a '{cls.name}' inside a '{cls.name}': a model "
                           "cannot contain itself, directly or through its components"))
        inst = self.instantiate(cls, owner.path + (label,), mods, depth + 1)
        if "replaceable" in decl.prefixes:
            if cls is not constraint and not self.lib.is_subclass(cls, constraint):
                if constraint.qname in self._open:
                    raise HessError(Diagnostic(
                        decl.constraint_span, f"'{decl.name}' is constrained by "
                                              f"'{constraint.name}', which contains it",
                        ("a constraining class cannot contain the component it constrains",)))
                self._check_fits(inst, constraint, decl, redeclared is not None, where, depth)
            inst.interface = constraint
            inst.interface_names = frozenset(self._interface(constraint))
        return inst

    def _interface(self, entry: ClassEntry) -> dict[str, ast.Declaration]:
        """The elements a class declares, its bases' included (what a constraint requires)."""
        found: dict[str, ast.Declaration] = {}
        stack, seen = [entry], set()
        while stack:
            e = stack.pop()
            if e.qname in seen or e.node is None:
                continue
            seen.add(e.qname)
            for d in e.node.declarations:
                found.setdefault(d.name, d)
            for ext in e.node.extends:
                try:
                    base = self.lib.resolve(e, ext.base, ext.span)
                except HessError:
                    continue  # reported where the class itself is instantiated
                if isinstance(base, ClassEntry):
                    stack.append(base)
        return found

    def _check_fits(self, inst: Instance, constraint: ClassEntry, decl: ast.Declaration,
                    replaced: bool, where: Span, depth: int) -> None:
        """Modelica's plug compatibility: a class that does not extend the constraining class
        must still have each of its elements, of the same kind, variability and unit."""
        shadow = self.instantiate(constraint, inst.path, {}, depth + 1)
        problems = []
        for name, want in shadow.elements.items():
            got = inst.elements.get(name)
            if got is None:
                problems.append(f"it has no '{name}'")
            elif isinstance(want, Instance) != isinstance(got, Instance):
                kinds = ("variable", "component")
                problems.append(f"'{name}' is a {kinds[isinstance(got, Instance)]} in it, "
                                f"not a {kinds[isinstance(want, Instance)]}")
            elif isinstance(want, VarSlot):
                for what, a, b in (("variability", want.decl.variability, got.decl.variability),
                                   ("type", want.base_type, got.base_type),
                                   ("flow prefix", "flow" in want.decl.prefixes,
                                    "flow" in got.decl.prefixes)):
                    if a != b:
                        problems.append(f"'{name}' has {what} {b}, not {a}")
                if want.dims is not None and got.dims is not None and want.dims != got.dims:
                    problems.append(f"'{name}' has unit {units.describe(got.dims)}, not "
                                    f"{units.describe(want.dims)}")
        if problems:
            verb = "cannot replace" if replaced else "does not fit the constraint of"
            raise HessError(Diagnostic(
                where, f"'{inst.entry.name}' does not extend '{constraint.name}' and {verb} "
                       f"'{decl.name}': "
                       f"{'; '.join(problems[:6])}{' …' if len(problems) > 6 else ''}",
                (f"'{decl.name}' is constrained by '{constraint.name}' "
                 f"(declared at {decl.span}); extend it, or declare the missing elements",)))

    def _class_value(self, bound: Bound) -> tuple[ClassEntry, ModTree] | None:
        expr = bound.expr
        if isinstance(expr, ElementOf):  # an element of a component array: {A, B} or one class
            many = isinstance(expr.array, ast.SetLit) and len(expr.array.items) == \
                arrays.size(expr.shape)
            expr = expr.array.items[expr.position] if many else expr.array
        if isinstance(expr, ast.Ref):
            target = self.lib.resolve(bound.scope, expr.name, expr.span)
            return (target, {}) if isinstance(target, ClassEntry) else None
        if isinstance(expr, ast.Call) and not expr.args:
            target = self.lib.resolve(bound.scope, expr.func, expr.span)
            if isinstance(target, ClassEntry):
                mods = tuple(ast.Modification((k,), v, span=v.span) for k, v in expr.kwargs)
                return target, self.mod_tree(mods, bound.instance, bound.scope)
        raise HessError(Diagnostic(expr.span, "a component is set to a class, like "
                                              "'Cells.NCA_M35A' or 'Cycles.WLTC3b(repeat = 5)'"))

    def _variable(self, decl, scope, owner, declared, mods: ModTree, binding) -> VarSlot:
        unit_text, base_type = "", None
        type_cls = declared
        chain_guard = 0
        type_mods: ModTree = {}
        while isinstance(type_cls, ClassEntry):
            if type_cls.kind != "type":
                raise HessError(Diagnostic(decl.span, f"'{type_cls.name}' is a {type_cls.kind}"))
            type_mods = merge(type_mods, self.mod_tree(type_cls.node.type_mods, owner, type_cls))
            type_cls = self.lib.resolve(type_cls.parent, type_cls.node.type_base,
                                        type_cls.node.span, type_cls.file)
            chain_guard += 1
            if chain_guard > 32:
                raise HessError(Diagnostic(decl.span, "type definitions form a cycle or nest "
                                                      "more than 32 deep"))
        base_type = type_cls.name
        mods = merge(mods, type_mods)
        attrs: dict[str, Bound] = {}
        notes: dict[str, str] = {}
        for name, node in mods.items():
            if name not in ATTRIBUTES:
                raise HessError(Diagnostic(node.span or decl.span,
                                           f"'{name}' is not an attribute of a {base_type}",
                                           (did_you_mean(name, ATTRIBUTES) or
                                            "attributes are " + ", ".join(ATTRIBUTES),)))
            node.used = True
            if node.value is not None:
                attrs[name] = node.value
                if node.description:
                    notes[name] = node.description
        unit_span = decl.span
        if "unit" in attrs:
            u = attrs.pop("unit").expr
            if not isinstance(u, ast.Str):
                raise HessError(Diagnostic(u.span, "unit must be a string like \"V\""))
            unit_text = u.value
            unit_span = u.span if u.span.line else decl.span
        dims: units.Dims | None
        if base_type in ("Real", "Integer"):
            dims = units.unit(unit_text, unit_span).dims if unit_text else units.DIMENSIONLESS
        else:
            dims = None
        return VarSlot(decl, owner, scope, base_type, unit_text, dims, binding, attrs,
                       notes=notes)
