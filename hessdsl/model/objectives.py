"""Objectives in the elaborated model: what the models declare, what the study minimises.

A model declares a named objective with modifiers, as a Modelica component would be:
`objective tco(rate = tco, fixed = tco_fixed, distance = d_l) "…";`

- ``rate`` (required): the quantity integrated over the cycle;
- ``fixed``: a constant added to the total (in the integral's unit);
- ``distance``: the cycle's integral is scaled to that distance (J = fixed + distance /
  cycle distance * integral);
- ``sustained = true``: every store whose own ``sustained`` parameter is true ends the cycle
  at its start state of charge (a terminal constraint).

A study writes `objective NAME;` (an objective its topology declares) or `objective EXPR;`
(the integral of a rate written in the study's scope, e.g. a weighted sum of terms of one
unit), and `sustain STORE, …;` for terminal constraints. Names resolve as in equations (in
the scope of the class that writes them); units are checked term by term, so a mismatch is
reported at the user's term.
"""

from __future__ import annotations

from hessdsl.diagnostics import Diagnostic, HessError, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import units
from hessdsl.model.evaluate import references
from hessdsl.model.flat import FlatModel, FlatObjective

MODIFIERS = ("rate", "fixed", "distance", "sustained")
ANY_UNIT = "any"  # the dims the resolver gives a bare literal 0: it fits every unit


def collect(root, flat: FlatModel, resolver, report) -> None:
    """Fill ``flat.objectives`` (every model's declarations, by instance), and for a study
    ``flat.study_objective`` and ``flat.sustain``; errors go to ``report``."""
    study = root.entry.kind == "study"

    def walk(inst):
        for obj, scope in inst.objectives:
            if study and inst is root:
                continue
            try:
                flat.objectives.append(_declared(obj, inst, scope, resolver, flat))
            except HessError as err:
                report(err)
        for el in inst.elements.values():
            for item in getattr(el, "items", (el,)):
                if hasattr(item, "objectives"):
                    walk(item)

    walk(root)
    node = root.entry.node
    if node is None:
        return
    if not study:
        for x in node.sustains:
            report(HessError(Diagnostic(x.span, "'sustain' is a statement of a study",
                                        ("a model declares a terminal constraint with "
                                         "objective NAME(rate = …, sustained = true)",))))
        return
    if node.objectives:
        try:
            flat.study_objective = _written(node.objectives[-1], root, resolver, flat)
        except HessError as err:
            report(err)
    flat.sustain = [(".".join(p), x.span) for x in node.sustains for p in x.paths]


def _declared(obj: ast.Objective, inst, scope, resolver, flat: FlatModel) -> FlatObjective:
    e = obj.expr
    if not (isinstance(e, ast.Call) and len(e.func) == 1 and not e.args and e.kwargs):
        raise HessError(Diagnostic(obj.span, "a model declares an objective by name, with its "
                                             "rate: objective NAME(rate = …);",
                                   ("modifiers: " + ", ".join(MODIFIERS),
                                    "a study writes the expression it minimises: "
                                    "objective EXPR;")))
    name, mods = e.func[0], dict(e.kwargs)
    for key, value in e.kwargs:
        if key not in MODIFIERS:
            raise HessError(Diagnostic(value.span, f"objective '{name}' has no modifier '{key}'",
                                       ("modifiers: " + ", ".join(MODIFIERS),)))
    if "rate" not in mods:
        raise HessError(Diagnostic(e.span, f"objective '{name}' needs a rate",
                                   (f"e.g. objective {name}(rate = P_loss);",)))
    if any(o.name == name and o.owner == inst.path for o in flat.objectives):
        raise HessError(Diagnostic(obj.span, f"objective '{name}' is declared twice"))
    rate, dims = rate_of(mods["rate"], inst, scope, resolver)
    integral = units.mul(dims, units.unit("s", e.span).dims) if dims != ANY_UNIT else dims
    fixed = distance = None
    if "fixed" in mods:
        fixed = _parameter(mods["fixed"], integral, inst, scope, resolver, flat,
                           f"the fixed part of '{name}'")
    if "distance" in mods:
        distance = _parameter(mods["distance"], units.unit("m", e.span).dims, inst, scope,
                              resolver, flat, f"the distance of '{name}'")
    held = mods.get("sustained", ast.Bool(False))
    if not isinstance(held, ast.Bool):
        raise HessError(Diagnostic(held.span, "sustained is true or false"))
    return FlatObjective(name, inst.path, rate, dims, obj.span, fixed, distance, held.value,
                         printer.expr(mods["rate"]), obj.description)


def _written(obj: ast.Objective, root, resolver, flat: FlatModel) -> FlatObjective:
    """The study's `objective NAME;` (a declared objective) or `objective EXPR;`."""
    e = obj.expr
    text = printer.expr(e)
    names = list(dict.fromkeys(o.name for o in flat.objectives))
    bare = isinstance(e, ast.Ref) and len(e.name) == 1 and not e.subscripts
    if bare and e.name[0] in names:
        return FlatObjective(None, (), None, None, obj.span, text=text,
                             description=obj.description, refers_to=e.name[0])
    try:
        rate, dims = rate_of(e, root, root.entry, resolver)
    except HessError:
        if not bare:
            raise
        raise HessError(Diagnostic(obj.span, f"unknown objective '{e.name[0]}'",
                                   (did_you_mean(e.name[0], names),
                                    "objectives: " + (", ".join(names) or "none declared"),
                                    "or write the rate to integrate, e.g. objective "
                                    "hess.energy;"))) from None
    return FlatObjective(None, (), rate, dims, obj.span, text=text, description=obj.description)


def _terms(e: ast.Expr) -> list[ast.Expr]:
    """The terms of a sum: `a + w*b - c` → a, w*b, c."""
    if isinstance(e, ast.Binary) and e.op in "+-":
        return _terms(e.left) + _terms(e.right)
    return [e]


def rate_of(e: ast.Expr, inst, scope, resolver):
    """(flat expression, dims) of a rate: a number, each term of a sum in one unit."""
    first = None
    for term in _terms(e):
        value, dims = resolver.expr(term, inst, scope)
        if hasattr(value, "shape") or not (isinstance(dims, tuple) or dims == ANY_UNIT):
            raise HessError(Diagnostic(term.span, f"an objective is a number; "
                                                  f"'{printer.expr(term)}' is not"))
        if dims == ANY_UNIT:
            continue
        if first is None:
            first = (term, dims)
        elif dims != first[1]:
            weight = f"{_short(first[1])}/({_short(dims)})"
            raise HessError(Diagnostic(
                term.span, f"the terms of an objective need one unit: "
                           f"'{printer.expr(term)}' is in {units.describe(dims)}, "
                           f"'{printer.expr(first[0])}' in {units.describe(first[1])}",
                (f"weigh it by a factor in {weight}, e.g. 0.1 [{weight}] * "
                 f"{printer.expr(term)}",)))
    value, _ = resolver.expr(e, inst, scope)
    return value, first[1] if first else ANY_UNIT


def _short(d) -> str:
    """A unit's common name where it has one ('W'), else its SI base units."""
    return units.describe(d).split(" = ")[0]


def _parameter(e: ast.Expr, dims, inst, scope, resolver, flat: FlatModel, what: str):
    """A part of an objective that is constant over the cycle: parameters and numbers only."""
    value, got = resolver.expr(e, inst, scope)
    if got != ANY_UNIT and got != dims:
        raise HessError(Diagnostic(e.span, f"{what} has unit {units.describe(got)}, "
                                           f"expected {units.describe(dims)}"))
    moving = [r for r in references(value) if r in flat.variables
              and not flat.variables[r].is_parameter]
    if moving:
        raise HessError(Diagnostic(e.span, f"{what} uses '{moving[0]}', which changes over "
                                           "the cycle: only parameters are constant"))
    return value

