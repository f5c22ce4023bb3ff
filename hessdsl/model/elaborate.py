"""Elaboration: classes + modifiers → a flat model with resolved names and checked units.

Steps: instantiate the class tree (extends flattened, modifiers merged outer-first,
replaceable components redeclared), then resolve every expression in the scope where it was
written and check its dimensions. Independent errors are collected and raised together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hessdsl.diagnostics import Diagnostic, HessError, Note, Span, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import connections, objectives, units
from hessdsl.model.evaluate import out_of_bounds, references
from hessdsl.model.expressions import constant_value
from hessdsl.model.flat import FlatEquation, FlatModel, FlatVar, Sweep
from hessdsl.model.instances import ArraySlot, Instance, ModNode, ModTree, VarSlot, merge
from hessdsl.model.instantiate import InstantiateMixin
from hessdsl.model.library import ClassEntry, Library
from hessdsl.model.resolve import Resolver
from hessdsl.model.structural import StructuralMixin


class Elaborator(InstantiateMixin, StructuralMixin):
    """Builds FlatModels from a Library; collects diagnostics instead of stopping at the first."""

    def __init__(self, library: Library):
        self.lib = library
        self.errors: list[Diagnostic] = []
        self._open: list[tuple[str, ...]] = []  # classes being instantiated, outermost first
        self._instances = 0  # instances made by the current flatten (a budget, see below)
        self._fewest: dict[tuple[str, ...], dict[str, int]] = {}  # _fewest_elements
        self._root_span: Span | None = None  # of the outermost class being instantiated
        self._root_partial = False
        # replaceable components left at a partial class (reported once per component)
        self._unreplaced: list[tuple[tuple[str, ...], ClassEntry, ClassEntry,
                                     ast.Declaration]] = []
        self._top_spans: dict[str, Span] = {}  # where the root's own components are declared
        self.structural: set[int] = set()  # ids of VarSlots that set a size or an index

    # -- error collection
    def report(self, err: HessError) -> None:
        for d in err.diagnostics:
            if d not in self.errors:
                self.errors.append(d)

    def fail_if_errors(self) -> None:
        if self.errors:
            errors, self.errors = self.errors, []
            raise HessError(errors)


    # -- flattening
    def flatten(self, entry: ClassEntry, mods: ModTree | None = None,
                check_values: bool = True) -> FlatModel:
        self._instances = 0
        self._root_partial = bool(entry.node and entry.node.partial)
        self._unreplaced, self._top_spans = [], {}
        self.structural = set()
        self._connectors: list[Instance] = []
        root = self.instantiate(entry, (), mods or {})
        flat = FlatModel(entry.name, entry.kind, partial=bool(entry.node and entry.node.partial),
                         span=entry.node.span if entry.node else None)
        slots: list[VarSlot] = []
        self._gather(root, flat, slots)
        resolver = Resolver(self, flat)
        for slot in slots:
            resolver.finish_variable(slot)
            v = slot.flat
            if not v.is_parameter and v.value is not None and v.dims is not None:
                # `Real x = 2*y;`, `m(tau = tau)`: a declaration equation, as in Modelica
                flat.equations.append(FlatEquation(ast.Ref((v.name,), span=v.value.span),
                                                   v.value, slot.binding.expr.span, v.owner,
                                                   "declaration equation"))
                v.value = None
        self._collect_equations(root, flat, resolver)
        objectives.collect(root, flat, resolver, self.report)
        links, flat.boundary_flows = connections.equations(self._connectors, resolver.connections)
        flat.equations.extend(links)
        self._apply_initial_equations(flat)
        flat.structural = {s.flat.name for s in slots if id(s) in self.structural}
        flat.structural |= resolver.fixed
        if check_values and not flat.partial:
            partial = [path for path, *_ in self._unreplaced]
            for unreplaced in self._unreplaced:
                self.report(HessError(self._unreplaced_diagnostic(*unreplaced)))
            for v in flat.variables.values():
                if any(v.owner[:len(p)] == p for p in partial):
                    continue  # follows from the partial class, reported once above
                if v.is_parameter and v.value is None and v.name not in resolver.failed:
                    hint = "give it a default in its declaration or set it with a modifier"
                    if v.owner:  # name the modifier to write where the component is declared
                        rest = ".".join(v.name.split(".")[1:])
                        hint = f"set it with a modifier, e.g. {v.owner[0]}({rest} = …)"
                    self.report(HessError(Diagnostic(
                        v.span, f"parameter '{v.name}' has no value", (hint,))))
        self.fail_if_errors()
        return flat


    def _apply_initial_equations(self, flat: FlatModel) -> None:
        """`initial equation x = e;` with x a state and e of parameters is x's start value
        (the solvers start every state from its start value); any other initial equation is
        refused at its line rather than ignored."""
        first: dict[str, Span] = {}
        for eq in flat.initial_equations:
            state, value = None, None
            for a, b in ((eq.lhs, eq.rhs), (eq.rhs, eq.lhs)):
                if isinstance(a, ast.Ref) and flat.variables[a.name[0]].is_state:
                    state, value = flat.variables[a.name[0]], b
                    break
            if state is None:
                owner = ".".join(eq.owner)
                states = [v.name for v in flat.states() if v.owner == eq.owner]
                self.report(HessError(Diagnostic(
                    eq.span, "an initial equation gives a state its value: 'x = …' with x a "
                             "variable under der()",
                    (f"the states of '{owner or flat.name}': {', '.join(states)}" if states
                     else f"'{owner or flat.name}' has no states",))))
                continue
            others = sorted(r for r in references(value) if not flat.variables[r].is_parameter)
            if others:
                self.report(HessError(Diagnostic(
                    eq.span, f"the initial value of '{state.name}' may use parameters only, "
                             f"not '{others[0]}'")))
                continue
            if state.name in first:
                self.report(HessError(Diagnostic(
                    eq.span, f"'{state.name}' has two initial equations",
                    (f"the first is at {first[state.name]}",))))
                continue
            first[state.name] = eq.span
            state.start = value

    def _unreplaced_diagnostic(self, path: tuple[str, ...], cls: ClassEntry,
                               constraint: ClassEntry, decl: ast.Declaration) -> Diagnostic:
        """A replaceable component still at its partial class: the user's declaration of the
        outermost component is where a modifier must replace it; the library line is a note."""
        full, rest = ".".join(path), ".".join(path[1:])
        fits = self._concrete_subclasses(cls, constraint)
        example = f"{path[0]}({rest} = {fits[0]})" if rest and fits else \
            f"{full} = {fits[0]}" if fits else f"a class that extends {cls.name}"
        hints = [f"replace it, e.g. {example}"]
        if len(fits) > 1:
            hints.append("classes that fit: " + ", ".join(fits))
        return Diagnostic(
            self._top_spans.get(path[0], decl.span),
            f"'{full}' is still the partial class '{cls.name}': replace it with a concrete "
            "class", tuple(hints),
            notes=(Note(decl.span, f"'{decl.name}' is declared 'replaceable "
                                   f"{'.'.join(decl.type_name)}' here"),))

    def _concrete_subclasses(self, cls: ClassEntry, constraint: ClassEntry) -> list[str]:
        """Non-partial classes in the package of ``cls`` that extend its ``constraint``
        (for a hint)."""
        package = cls.parent
        if package is None:
            return []
        fits = []
        for name in sorted(set(self.lib.child_names(package))):
            try:
                other = self.lib.child(package, name)
            except HessError:
                continue
            if other is not None and other.node is not None and not other.node.partial and \
                    other.kind == cls.kind and self.lib.is_subclass(other, constraint):
                fits.append(other.name)
        return fits

    def _gather(self, inst: Instance, flat: FlatModel, slots: list[VarSlot]) -> None:
        flat.components[".".join(inst.path)] = inst.entry.name
        flat.component_bases[".".join(inst.path)] = tuple(b.name for b in inst.bases)
        if inst.entry.kind == "connector":
            self._connectors.append(inst)
        for el in inst.elements.values():
            for item in el.items if isinstance(el, ArraySlot) else (el,):
                if isinstance(item, Instance):
                    self._gather(item, flat, slots)
                    continue
                full = ".".join(inst.path + (item.label or item.decl.name,))
                d = item.decl
                item.flat = FlatVar(full, d.variability, item.base_type, item.dims,
                                    item.unit_text, inst.path, d.span, d.description)
                flat.variables[full] = item.flat
                slots.append(item)

    def _collect_equations(self, inst: Instance, flat: FlatModel, resolver: Resolver) -> None:
        for items, target in ((inst.equations, flat.equations),
                              (inst.initial, flat.initial_equations)):
            resolver.initial = target is flat.initial_equations
            for eq, scope in items:
                try:
                    target.extend(resolver.equation(eq, inst, scope))
                except HessError as err:
                    self.report(err)
        for el in inst.elements.values():
            for item in el.items if isinstance(el, ArraySlot) else (el,):
                if isinstance(item, Instance):
                    self._collect_equations(item, flat, resolver)


# ---- studies -----------------------------------------------------------------------------


@dataclass
class StudyDef:
    """A study: its class, sweeps (class sweeps expand into separate flat models), objective."""

    entry: ClassEntry
    sweeps: list[Sweep]
    objective: str | None
    objective_span: Span | None


def read_sweeps(elab: Elaborator, entry: ClassEntry) -> StudyDef:
    node = entry.node
    sweeps: list[Sweep] = []
    for s in node.sweeps:
        try:
            sweeps.append(_sweep(elab, entry, s))
        except HessError as err:
            elab.report(err)
    objective = node.objectives[-1] if node.objectives else None
    if len(node.objectives) > 1:
        elab.report(HessError(Diagnostic(node.objectives[1].span, "a study has one objective")))
    return StudyDef(entry, sweeps, printer.expr(objective.expr) if objective else None,
                    objective.span if objective else None)


def _sweep(elab: Elaborator, entry: ClassEntry, s: ast.Sweep) -> Sweep:
    path = ".".join(s.path)
    vals = s.values
    if isinstance(vals, ast.SetLit) and vals.items and all(
            isinstance(i, (ast.Ref, ast.Call)) for i in vals.items) and vals.unit is None:
        classes, labels = [], []
        for item in vals.items:
            name = item.name if isinstance(item, ast.Ref) else item.func
            target = elab.lib.resolve(entry, name, item.span)
            if not isinstance(target, ClassEntry):
                raise HessError(Diagnostic(item.span, f"'{'.'.join(name)}' is not a class"))
            classes.append((target, item))
            mods = ", ".join(f"{k}={printer.expr(v)}" for k, v in getattr(item, "kwargs", ()))
            label = f"{target.qname[-1]}({mods})" if mods else target.qname[-1]
            if label in labels:
                raise HessError(Diagnostic(item.span, f"'{label}' is in the sweep twice"))
            labels.append(label)
        return Sweep(path, "class", classes, labels, s.span)
    unit_text = vals.unit
    info = units.unit(unit_text, s.span) if unit_text else None

    def num(e: ast.Expr) -> float:
        v = constant_value(e)
        if isinstance(e, ast.Str):
            owner = path.rsplit(".", 1)[0] if "." in path else "the component"
            raise HessError(Diagnostic(
                e.span, f"'{path}' is swept over strings: sweep values are numbers or classes",
                (f"a String parameter such as a chemistry label belongs to its class: sweep "
                 f"the class of {owner} instead: sweep {owner} in {{ClassA, ClassB}};",)))
        if v is None:
            raise HessError(Diagnostic(e.span, "sweep values must be numbers"))
        if not math.isfinite(v):
            raise HessError(Diagnostic(e.span, f"sweep values must be finite numbers, found {v}"))
        if isinstance(e, ast.Num) and e.unit:
            raise HessError(Diagnostic(e.span, "write the unit once, after the set or range",
                                       ("e.g. {50, 60, 75} [kW*h]",)))
        return v

    if isinstance(vals, ast.Range):
        start, step, stop = num(vals.start), num(vals.step), num(vals.stop)
        if step <= 0 or stop < start:
            raise HessError(Diagnostic(vals.span, "a range start:step:stop needs step > 0 and "
                                                  "stop >= start"))
        if not (stop - start) / step <= 1_000_000:  # also inf, for a step below 1e-308
            raise HessError(Diagnostic(vals.span, "the range has more than 1 000 000 points; "
                                                  "the limit is 1 000 000"))
        count = int(round((stop - start) / step)) + 1
        if start + (count - 1) * step > stop + 1e-9 * max(1.0, abs(stop)):
            count -= 1
        if count > 1_000_000:
            raise HessError(Diagnostic(vals.span, f"the range has {count} points; the limit is "
                                                  "1 000 000"))
        raw = [start + i * step for i in range(count)]
        raw = [round(x, 12) for x in raw]
    else:
        raw = [num(i) for i in vals.items]
        if not raw:
            raise HessError(Diagnostic(vals.span, "an empty sweep"))
    labels = [f"{x:g}" for x in raw]
    values = [x * info.factor + info.offset for x in raw] if info else raw
    sweep = Sweep(path, "value", values, labels, s.span)
    sweep.dims = info.dims if info else units.DIMENSIONLESS
    sweep.unit = unit_text
    return sweep


def class_sweep_mods(study: StudyDef, choice: dict[str, tuple[ClassEntry, ast.Expr]],
                     elab: Elaborator, root: Instance | None = None) -> ModTree:
    """Modifiers that redeclare swept components: {'hess.hp.cell': (NMC_VTC4, expr)} → tree."""
    tree: ModTree = {}
    for path, (cls, item) in choice.items():
        mods = {}
        if isinstance(item, ast.Call):
            tmp = Instance((), study.entry)
            mods = elab.mod_tree(tuple(ast.Modification((k,), v, span=v.span)
                                       for k, v in item.kwargs), tmp, study.entry)
        node = ModNode(redeclare=(cls, mods), span=item.span)
        parts = path.split(".")
        for name in reversed(parts[1:]):
            node = ModNode(sub={name: node}, span=item.span)
        tree = merge({parts[0]: node}, tree)
    return tree


def check_value_sweeps(study: StudyDef, flat: FlatModel) -> list[Diagnostic]:
    """Numeric sweeps must target a parameter with the same unit."""
    problems = []
    for s in study.sweeps:
        if s.kind != "value":
            continue
        var = flat.variables.get(s.path)
        if var is None:
            prefix = s.path.rsplit(".", 1)[0] if "." in s.path else ""
            names = [n.rsplit(".", 1)[-1] for n in flat.variables
                     if n.rsplit(".", 1)[0] == prefix]
            problems.append(Diagnostic(s.span, f"sweep: no parameter '{s.path}'",
                                       (did_you_mean(s.path.rsplit(".", 1)[-1], names),)))
        elif not var.is_parameter:
            problems.append(Diagnostic(s.span, f"sweep: '{s.path}' is a {var.variability}, "
                                               "only parameters can be swept"))
        elif s.path in flat.structural:
            problems.append(Diagnostic(s.span, f"sweep: '{s.path}' is fixed when the model is "
                                               "built: it sets an array size, an index or a "
                                               "table point",
                                       ("sweep a parameter the model's structure does not "
                                        "depend on",)))
        elif var.dims is not None and s.dims != var.dims:
            problems.append(Diagnostic(
                s.span, f"sweep values have unit {units.describe(s.dims)} but '{s.path}' is "
                        f"in {var.unit or '1'} ({units.describe(var.dims)})",
                (f"write the unit after the values, e.g. {{…}} [{var.unit}]",)
                if var.unit else ()))
        else:
            problems += out_of_bounds(var, s.values, s.labels, s.span, f"the sweep of '{s.path}'")
    return problems
