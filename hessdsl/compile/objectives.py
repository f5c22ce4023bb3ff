"""The objective registry: every objective a study can minimise, as values built from the model.

The topology's declared objectives (`objective energy(rate = energy) "…";` in
`HESS.Topologies.Topology`, hessdsl.model.objectives) are registered by name; what the study
writes (`objective hess.energy + 1 [kW*h/USD]*hess.tco;`, `sustain hess.hp;`) is one more,
keyed ``study``. The solvers, the results and the views take these values, never a name to
branch on: the kernel minimises and integrates ``rate``, the co-state is shot on the ``held``
stores, the total is ``fixed + distance / d_cycle * integral``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hessdsl.compile.contract import Contract, Store
from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast, printer
from hessdsl.model import units
from hessdsl.model.evaluate import evaluate, references
from hessdsl.model.flat import FlatModel, FlatObjective

WRITTEN = "study"  # the key of the objective a study writes (its rate is an expression)


@dataclass(frozen=True, eq=False)
class Objective:
    """One objective: J = fixed + distance / d_cycle * ∫ rate dt (without distance, fixed +
    the integral), minimised with the ``held`` stores back at their start SoC."""

    name: str  # the declared name ("energy"), or the study's text
    key: str  # an identifier: the generated rate_<key>, the total J_<key>
    rate: ast.Expr  # flat expression
    variable: str  # the flat variable the kernel integrates (the rate itself, or a new one)
    dims: units.Dims  # of the integral
    span: Span
    fixed: ast.Expr | None = None
    distance: ast.Expr | None = None
    sustained: bool = False  # also holds every store of sustained = true
    held: tuple[str, ...] = ()  # stores (component names) held by name (`sustain`)
    description: str | None = None
    written: bool = False  # written in the study (not declared by the topology)
    declared_as: str | None = None  # the declared objective it is (or adds `sustain` to)

    def __str__(self) -> str:
        return self.name

    @property
    def unit(self) -> str:
        """The integral's unit, as messages write it."""
        return units.describe(self.dims)

    def stores(self, contract: Contract, params: dict) -> list[Store]:
        """The stores that end the cycle at their start SoC (a terminal constraint each)."""
        flagged = contract.sustained(params) if self.sustained else []
        return [s for s in contract.stores if s.name in self.held or s in flagged]

    def total(self, integral: float, param, cycle_distance: float) -> float:
        """J from the cycle's integral of the rate; ``param(expr)`` evaluates a parameter
        expression at the design. Scaled to a distance, it is undefined for a standstill."""
        fixed = param(self.fixed) if self.fixed is not None else 0.0
        if self.distance is None:
            return fixed + integral
        if cycle_distance <= 0:
            return float("nan")
        return fixed + param(self.distance) / cycle_distance * integral

    def identity(self) -> str:
        """What the generated code of this objective depends on (part of the cache key)."""
        return f"{self.key}={printer.expr(self.rate)};{self.sustained};{','.join(self.held)}"


def declared(flat: FlatModel, contract: Contract) -> dict[str, Objective]:
    """The topology's declared objectives, by name."""
    out = {}
    for o in flat.objectives:
        if o.owner != (contract.topology,):
            continue
        out[o.name] = Objective(o.name, o.name, o.rate, _variable(o, contract, o.name),
                                _integral(o), o.span, o.fixed, o.distance, o.sustained, (),
                                o.description, declared_as=o.name)
    return out


def _variable(o: FlatObjective, contract: Contract, key: str) -> str:
    """The variable the kernel integrates: the rate itself where it is one, else a new one
    the compiler defines as the rate."""
    return o.rate.name[0] if isinstance(o.rate, ast.Ref) else \
        f"{contract.topology}.objective#{key}"


def _integral(o: FlatObjective) -> units.Dims:
    """The unit of the integral of the rate over time (a rate of bare 0: seconds)."""
    seconds = units.unit("s", o.span).dims
    return units.mul(o.dims, seconds) if isinstance(o.dims, tuple) else seconds


def check_declared_where(flat: FlatModel, contract: Contract) -> None:
    """An objective declared outside the topology would never be minimised: refused."""
    stray = [o for o in flat.objectives if o.owner != (contract.topology,)]
    if stray:
        o = stray[0]
        raise HessError(Diagnostic(o.span, f"objective '{o.name}' is declared in "
                                           f"'{'.'.join(o.owner) or flat.name}', not in the "
                                           f"topology '{contract.topology}'",
                                   ("a study minimises the objectives of its topology, or "
                                    "writes its own: objective EXPR;",)))


def study_objective(flat: FlatModel, contract: Contract, study, name: str | None) -> Objective:
    """What the study minimises: ``name`` (a declared objective, e.g. from --objective), else
    the study's `objective …;`, with the study's `sustain` stores held. A study without one
    is an error: there is no silent default."""
    check_declared_where(flat, contract)
    known = declared(flat, contract)
    written = flat.study_objective
    where = study.entry.node.span
    if name is None and written is None:
        names = list(known)
        raise HessError(Diagnostic(
            where, f"study '{study.entry.qname[-1]}' names no objective",
            (f"add e.g. 'objective {names[0]};' before its end" if names else "",
             "objectives: " + (", ".join(names) or f"none in {contract.cls}"),
             "or give one on the command line: --objective NAME")))
    if name is None and written.refers_to is None:
        objective = _written(flat, contract, written)
    else:
        asked, name = name is not None, name or written.refers_to
        if name not in known:
            raise unknown_objective(study, name, list(known), contract.cls, asked)
        objective = known[name]
    return _with_sustain(objective, flat, contract)


def unknown_objective(study, name: str, known: list[str], topology: str = "",
                      asked: bool = False) -> HessError:
    """An objective name the registry ``known`` lacks: at the study's `objective` line, or,
    ``asked`` for instead of the study's (--objective, Study.run), at the study's file (no
    line of it holds the mistake); with the did-you-mean and the registry."""
    where = study.entry.node.span
    return HessError(Diagnostic(
        Span(where.path) if asked else study.objective_span or where,
        f"unknown objective '{name}'" + (", asked for instead of the study's" if asked else ""),
        (did_you_mean(name, known),
         "objectives: " + (", ".join(known) or f"none in {topology or 'the topology'}"))))


def _written(flat: FlatModel, contract: Contract, o: FlatObjective) -> Objective:
    topology = contract.topology + "."
    for name in sorted(references(o.rate)):
        var = flat.variables.get(name)
        if var is not None and not var.is_parameter and not name.startswith(topology):
            where = next((r.span for r in _refs(o.rate) if r.name == (name,)), o.span)
            raise HessError(Diagnostic(where, f"the objective uses '{name}', a variable "
                                               f"outside the topology '{contract.topology}'",
                                       (f"an objective's rate is made of the variables of "
                                        f"'{contract.topology}' and parameters",)))
    return Objective(o.text, WRITTEN, o.rate, _variable(o, contract, WRITTEN), _integral(o),
                     o.span, description=o.description, written=True)


def _refs(e):
    """Every name of a flat expression (with the span the user wrote it at)."""
    if isinstance(e, ast.Ref):
        yield e
    elif isinstance(e, (tuple, list)):
        for x in e:
            yield from _refs(x)
    elif isinstance(e, ast.Expr):
        for f in e.__dataclass_fields__:
            if f != "span":
                yield from _refs(getattr(e, f))


def _with_sustain(objective: Objective, flat: FlatModel, contract: Contract) -> Objective:
    """The study's `sustain` stores added to ``objective`` (a new key: another rate)."""
    if not flat.sustain:
        return objective
    names = {s.path: s.name for s in contract.stores}
    held = []
    for path, span in flat.sustain:
        if path not in names:
            raise HessError(Diagnostic(span, f"'{path}' is not a store of the topology "
                                             f"'{contract.topology}'",
                                       (did_you_mean(path, list(names)),
                                        "stores: " + ", ".join(names))))
        if names[path] in held:
            raise HessError(Diagnostic(span, f"'{path}' is sustained twice",
                                       ("name each store once",)))
        held.append(names[path])
    text = f"{objective.name}; sustain " + ", ".join(p for p, _ in flat.sustain)
    return replace(objective, name=text, key=WRITTEN, held=tuple(held), written=True)


def refuse_more_held_than_controls(contract: Contract, held: list[Store], span: Span,
                                   holding: str, hint: str) -> None:
    """A constant co-state is shot per held store, and each needs a control of its own to
    move its store's end SoC: more held stores than controls cannot all be met (the demand's
    net energy must come from somewhere), so they are refused rather than missed. Without a
    control the wiring alone decides (simulated). ``holding`` leads the list of stores;
    ``hint`` may name the limit as {most}."""
    most = len(contract.controls)
    if most and len(held) > most:
        stores = f"{most} store{'s' if most != 1 else ''}"
        raise HessError(Diagnostic(span, f"charge-sustaining holds at most {stores} in "
                                         f"{contract.cls} (one per control); {holding} "
                                         + ", ".join(f"'{s.name}'" for s in held),
                                   (hint.format(most=stores),)))


def run_objective(flat: FlatModel, contract: Contract, study, params: dict,
                  name: str | None) -> Objective:
    """:func:`study_objective`, checked against the designs: an objective holding more
    stores than the topology has controls (e.g. `sustain hess.he;` on energy_cs, which holds
    hp, with one control) would leave one free, and is refused."""
    objective = study_objective(flat, contract, study, name)
    span = flat.sustain[0][1] if flat.sustain else study.objective_span or study.entry.node.span
    refuse_more_held_than_controls(contract, objective.stores(contract, params), span,
                                   f"'{objective}' holds", "hold {most} at most: sustain fewer, "
                                   "or use an objective without sustained = true")
    return objective


def compiled(flat: FlatModel, contract: Contract, run: Objective) -> list[Objective]:
    """The objectives compiled for a topology: every declared one (each point reports their
    totals) and the study's own when it is not one of them."""
    out = list(declared(flat, contract).values())
    if run.key not in {o.key for o in out}:
        out.append(run)
    return out


def co_state_stores(objective: Objective, contract: Contract, params: dict) -> list[Store]:
    """The stores whose currents carry the co-states in the compiled rate (``lam``, ``lam_1``…
    in this order): the held ones; a written objective always carries one (on the store the
    DP grids: the sustained, else the first), so that the DP can solve it free-ended too."""
    held = objective.stores(contract, params)
    if held:
        return held
    if objective.written:
        flagged = contract.sustained(params)
        return [(flagged or contract.stores)[0]]
    return []


def parameter_value(params: dict, j: int | None = None):
    """``param(expr)`` for Objective.total: a parameter expression at design ``j``."""
    def value(expr):
        v = np.asarray(evaluate(expr, params), dtype=float)
        return float(v if v.ndim == 0 else v[j])
    return value
