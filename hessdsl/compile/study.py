"""Compile a study file: elaborate every class-sweep combination, find the components by role,
and produce (or load from cache) the numeric functions of the vehicle and the storage topology.

Roles are found by base class, so a user's own models work as long as they extend the
standard interfaces:

- vehicle:  extends HESS.Vehicles.Vehicle     (inputs v, a, grade → P_shaft, P_loss_em …)
- cycle:    extends HESS.Cycles.Cycle         (parameters naming a CSV file)
- topology: extends HESS.Topologies.Topology  (stores, demand, controls, objectives: see
  hessdsl.compile.contract)
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np

from hessdsl.compile import cache, elaborated
from hessdsl.compile.contract import TOPOLOGY, Contract, declaration_span, read_contract
from hessdsl.compile.nominal import hold, nominal_env
from hessdsl.compile.objective_cache import ObjectiveCode
from hessdsl.compile.objectives import (
    Objective,
    co_state_stores,
    compiled,
    declared,
    refuse_more_held_than_controls,
    run_objective,
    unknown_objective,
)
from hessdsl.compile.structure import structure_key
from hessdsl.compile.system import build_system
from hessdsl.compile.wiring import wiring_problems
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.model import units
from hessdsl.model.elaborate import (
    Elaborator,
    StudyDef,
    check_value_sweeps,
    class_sweep_mods,
    read_sweeps,
)
from hessdsl.model.evaluate import (
    assertion_violations,
    bound_violations,
    evaluate_parameters,
    out_of_bounds,
    references,
)
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import ClassEntry, Library, library_roots

ROLE_BASES = {
    "vehicle": "HESS.Vehicles.Vehicle",
    "cycle": "HESS.Cycles.Cycle",
    "topology": TOPOLOGY,
}
MAX_CONTROLS = 2  # the kernel's minimiser: one control, or two nested (docs/solver.md)
# what the solver reports from the vehicle interface besides the demand
VEHICLE_OUTPUTS = ("P_shaft", "P_loss_em")


@dataclass
class Group:
    """One class-sweep combination (e.g. hp cell = NMC_VTC4) with all its value-sweep designs."""

    labels: dict[str, str]
    flat: FlatModel
    params: dict  # parameter arrays over the designs of this group
    value_points: list[dict[str, float]]  # the swept values of each design
    roles: dict[str, str]
    vehicle: dict  # {"source" (scalar: compile/vehicle_source loops it), "args", "outputs"}
    split: dict  # PowerSplitCode as a dict
    contract: Contract = None  # what the solver reads from the topology
    # the parameters the kernel runs on: a store that does not exist (strings = 0) as one
    # string, so that at rest (P = 0) every rate it contributes to is exactly 0, not 0/0
    kernel_params: dict = field(default_factory=dict)
    functions: dict = field(default_factory=dict)  # the topology's, over numpy arrays
    objectives: dict[str, Objective] = field(default_factory=dict)  # compiled, by key
    # each objective's functions, made on first use (split and functions: the run objective's)
    code: ObjectiveCode | None = None

    @property
    def n(self) -> int:
        return len(self.value_points)


@dataclass
class CompiledStudy:
    name: str
    path: str
    study: StudyDef
    groups: list[Group]
    objective: Objective  # what the study minimises (or --objective)
    library: Library
    timings: dict[str, float]
    cache_hits: int = 0

    def objectives(self) -> dict[str, Objective]:
        """The registry: every objective this study can minimise, by name (the topology's
        declared ones, and the study's own)."""
        out = {o.name: o for o in self.groups[0].objectives.values() if not o.written}
        out[self.objective.name] = self.objective
        return out

    def objective_named(self, objective: Objective | str | None) -> Objective:
        """An objective of the registry (None: the study's); an unknown name is an error."""
        if objective is None:
            return self.objective
        if isinstance(objective, Objective):
            return objective
        known = self.objectives()
        if objective not in known:
            raise unknown_objective(self.study, objective, list(known), asked=True)
        return known[objective]


def find_study(lib: Library, path: str, name: str | None = None) -> ClassEntry:
    f = lib.load_file(path)
    entries = lib.entries_of_file(f)
    studies = [e for e in entries if e.kind == "study"]
    if name:
        for e in entries:
            if e.qname[-1] == name:
                return e
        raise HessError(Diagnostic(Span(path), f"no class '{name}' in this file"))
    if not studies:
        raise HessError(Diagnostic(Span(path, 1, 1), "this file declares no study",
                                   ("a study starts with 'study Name' and lists the vehicle, "
                                    "the cycle, the storage system, sweeps and an objective",)))
    return studies[-1]


def find_roles(flat: FlatModel, span: Span) -> dict[str, str]:
    roles: dict[str, str] = {}
    problems = []
    for role, base in ROLE_BASES.items():
        hits = [p for p, bases in flat.component_bases.items()
                if p and "." not in p and base in bases]
        if len(hits) == 1:
            roles[role] = hits[0]
        elif not hits:
            problems.append(Diagnostic(span, f"the study has no {role}: declare a component "
                                             f"whose class extends {base}"))
        else:
            problems.append(Diagnostic(span, f"the study has several {role}s: {', '.join(hits)}"))
    if not problems:
        problems = time_outside_the_vehicle(flat, roles)
    if problems:
        raise HessError(problems)
    return roles


def time_outside_the_vehicle(flat: FlatModel, roles: dict[str, str]) -> list[Diagnostic]:
    """The built-in `time` is the cycle's clock, which only the vehicle's equations see (the
    storage is stepped per interval without one)."""
    if "time" not in flat.variables:
        return []
    return [Diagnostic(e.span, "'time' is known to the vehicle's equations only",
                       (f"the solver computes '{roles['vehicle']}' along the cycle's clock; "
                        "the storage is stepped without one",))
            for e in flat.equations if e.owner[:1] != (roles["vehicle"],)
            and "time" in references(e.lhs) | references(e.rhs)]


def unenforced_limits(flat: FlatModel, roles: dict[str, str],
                      contract: Contract) -> list[Diagnostic]:
    """min/max the solver would not enforce, refused: it enforces those on parameters (design
    constraints), on the topology's variables (the power split) and on the vehicle's outputs
    (the demand and the shaft power and loss, per step of the cycle)."""
    outputs = {contract.vehicle_demand} | {f"{roles['vehicle']}.{o}" for o in VEHICLE_OUTPUTS}
    topology = roles["topology"] + "."
    problems = []
    for v in flat.variables.values():
        if (v.min is None and v.max is None) or v.is_parameter or v.name in outputs \
                or v.name.startswith(topology):
            continue
        where = (v.min if v.min is not None else v.max).span
        problems.append(Diagnostic(
            where if where.line else v.span,
            f"the limit on '{v.name}' would not be enforced",
            (f"the solver enforces min/max on parameters, on the variables of "
             f"'{roles['topology']}' and on {', '.join(sorted(outputs))}",)))
    return problems


def _value_points(study: StudyDef, overrides: dict[str, list[float]]) -> list[dict[str, float]]:
    sweeps = [(s.path, overrides.get(s.path, s.values)) for s in study.sweeps if s.kind == "value"]
    for path, vals in overrides.items():
        if path not in [p for p, _ in sweeps]:
            sweeps.append((path, vals))
    if not sweeps:
        return [{}]
    names = [p for p, _ in sweeps]
    total = int(np.prod([len(v) for _, v in sweeps]))
    if total > 1_000_000:
        raise HessError(Diagnostic(study.entry.node.span, f"the sweep has {total} design points;"
                                                          " the limit is 1 000 000"))
    return [dict(zip(names, combo, strict=True))
            for combo in itertools.product(*[v for _, v in sweeps])]


def design_parameters(study: StudyDef, flat: FlatModel, overrides: dict[str, list[float]]):
    """The design points of a class combination and every parameter over them; a validity
    bound that every design breaks is an error at the user's value."""
    points = _value_points(study, overrides)
    params = evaluate_parameters(
        flat, {k: np.array([pt[k] for pt in points]) for k in (points[0] if points else {})},
        len(points))
    given = {s.path: s.span for s in study.sweeps if s.kind == "value"}
    given.update({p: Span(study.entry.node.span.path) for p in overrides})
    problems = bound_violations(flat, params, given) + \
        assertion_violations(flat, params, given, len(points))
    if problems:
        raise HessError(problems)
    return points, params


def elaborate_study(path: str, lib_paths=(), study_name: str | None = None,
                    lib: Library | None = None):
    """(library, study definition, [(labels, flat model)]) — no SymPy, used by `hess check`.
    Without a given library (one that may hold unsaved texts), from the cache folder when
    nothing it was built from changed (compile/elaborated)."""
    if lib is None:
        lib = Library(library_roots(path, list(lib_paths)))
        result = elaborated.load(path, study_name, lib)
        if result is None:
            result = _elaborate(path, study_name, lib)
        return result
    return _elaborate(path, study_name, lib, keep=False)


def _elaborate(path: str, study_name: str | None, lib: Library, keep: bool = True):
    elab = Elaborator(lib)
    entry = find_study(lib, path, study_name)
    study = read_sweeps(elab, entry)
    elab.fail_if_errors()
    class_sweeps = [s for s in study.sweeps if s.kind == "class"]
    combos = itertools.product(*[range(len(s.values)) for s in class_sweeps])
    flats = []
    for combo in combos:
        choice = {s.path: s.values[i] for s, i in zip(class_sweeps, combo, strict=True)}
        mods = class_sweep_mods(study, choice, elab)
        flat = elab.flatten(entry, mods)
        problems = check_value_sweeps(study, flat)
        if problems:
            raise HessError(problems)
        labels = {s.path: s.labels[i] for s, i in zip(class_sweeps, combo, strict=True)}
        flats.append((labels, flat))
    if keep:
        elaborated.store(path, study_name, (lib, study, flats), elab.columns_read())
    return lib, study, flats


def compile_study(path: str, lib_paths=(), objective: Objective | str | None = None,
                  gamma_override: list[float] | None = None, study_name: str | None = None,
                  value_overrides: dict[str, list[float]] | None = None) -> CompiledStudy:
    t0 = time.perf_counter()
    lib, study, flats = elaborate_study(path, lib_paths, study_name)
    if isinstance(objective, Objective):  # another compilation's: the same one by name here
        objective = objective.declared_as
    run: Objective | None = None
    t_parse = time.perf_counter() - t0
    groups: list[Group] = []
    hits = 0
    generated: dict[str, dict] = {}  # cache key -> payload, within this compilation
    codes: dict[int, ObjectiveCode] = {}  # per payload: its objectives' functions
    overrides = dict(value_overrides or {})
    for labels, flat in flats:
        roles = find_roles(flat, study.entry.node.span)
        contract = study_contract(study, flat, roles)
        if gamma_override is not None:
            overrides[f"{roles['topology']}.gamma"] = gamma_override
        for p in overrides:
            var = flat.variables.get(p)
            if var is None or not var.is_parameter:
                raise HessError(Diagnostic(Span(path), f"cannot sweep '{p}': no such parameter"))
            bad = [v for v in overrides[p] if not np.isfinite(v)]
            if bad:
                raise HessError(Diagnostic(Span(path), f"cannot sweep '{p}' over {bad[0]!r}: "
                                                       "sweep values must be finite numbers"))
            problems = out_of_bounds(var, overrides[p],
                                     [units.shown(v, var.unit, var.span) for v in overrides[p]],
                                     Span(path), f"the values given for '{p}'")
            if problems:
                raise HessError(problems)
        points, params = design_parameters(study, flat, overrides)
        check_sustained(study, contract, params)
        run = run_objective(flat, contract, study, params, objective)
        objectives = compiled(flat, contract, run)
        # the code is generated from the structure of the vehicle and the topology only:
        # combinations that differ elsewhere (the cycle) or in values only (cells that set
        # other parameters of one model) share it, where the nominal judgements agree; the
        # stores whose currents carry co-states are baked into the code
        k = cache.key(structure_key(flat, roles, contract, [
            f"{o.identity()}@{','.join(s.name for s in co_state_stores(o, contract, params))}"
            for o in objectives]))
        variants = generated.get(k) or _variants(cache.load(k))
        payload = _judged_variant(variants, flat, params)
        if payload is None:
            payload = _generate(flat, roles, contract, params, objectives)
            variants.append(payload)
            cache.store(k, {"variants": variants})
        else:
            hits += 1
        generated[k] = variants
        group = Group(labels, flat, params, points, roles, payload["vehicle"], payload["split"],
                      contract, absent_as_one_string(flat, contract, params, points))
        if id(payload) not in codes:
            codes[id(payload)] = ObjectiveCode(
                flat, contract.controls[-1] if contract.controls else None, payload["split"])
        group.code = codes[id(payload)]
        group.split, group.functions = group.code.view(run.key)
        group.objectives = {o.key: o for o in objectives}
        groups.append(group)
    t_total = time.perf_counter() - t0
    return CompiledStudy(study.entry.qname[-1], path, study, groups, run, lib,
                         {"parse": t_parse, "compile": t_total - t_parse}, hits)


def absent_as_one_string(flat: FlatModel, contract: Contract, params: dict,
                         points: list[dict[str, float]]) -> dict:
    """``params`` with every store of strings = 0 re-evaluated at one string (see
    Group.kernel_params); ``params`` itself where every store exists."""
    strings = {s.var("strings"): np.asarray(params[s.var("strings")], dtype=float)
               for s in contract.stores}
    if all(np.all(v > 0) for v in strings.values()):
        return params
    overrides = {k: np.array([pt[k] for pt in points]) for k in (points[0] if points else {})}
    overrides.update({k: np.where(v > 0, v, 1.0) for k, v in strings.items()})
    return evaluate_parameters(flat, overrides, len(points))


def _complete(payload: dict | None) -> bool:
    """A cached entry written by another version of the generator is a miss, not a crash."""
    try:
        return all(key in payload["split"] for key in ("source", "array_source", "args",
                                                        "outputs", "constraints", "states",
                                                        "objective_rates", "objectives",
                                                        "rates",
                                                        "co_states", "open")) \
            and all(key in payload["judged"] for key in ("source", "args", "outputs",
                                                          "checks")) \
            and all(key in payload["vehicle"] for key in ("source", "args", "outputs"))
    except (KeyError, TypeError):
        return False


def _variants(entry: dict | None) -> list[dict]:
    """The cached code generated for one structure, one variant per set of judgements."""
    variants = entry.get("variants") if isinstance(entry, dict) else None
    return [v for v in variants if _complete(v)] if isinstance(variants, list) else []


def _judged_variant(variants: list[dict], flat: FlatModel, params: dict) -> dict | None:
    """The variant whose nominal judgements hold for these values (None: compile anew)."""
    return next((v for v in variants if hold(v["judged"], flat, params)), None)


def study_contract(study: StudyDef, flat: FlatModel, roles: dict[str, str]) -> Contract:
    """The topology's contract, with problems located at its declaration in the study."""
    topo = roles["topology"]
    span = declaration_span(study.entry.node, topo, study.entry.node.span)
    contract = read_contract(flat, topo, roles["vehicle"], span)
    if len(contract.controls) > MAX_CONTROLS:
        found = ", ".join(c.rsplit(".", 1)[-1] for c in contract.controls)
        raise HessError(Diagnostic(span, f"topology '{topo}' ({contract.cls}) has "
                                         f"{len(contract.controls)} controls ({found}): the "
                                         f"solver handles topologies with up to {MAX_CONTROLS} "
                                         "controls (a nested minimiser per step)",
                                   ("a control is an input of the topology that no equation "
                                    "sets; the demand is bound to the vehicle",)))
    problems = unenforced_limits(flat, roles, contract)
    objectives = list(declared(flat, contract).values())
    # the wiring's check sorts every equation: done once per structure (its verdict is the
    # structure's; only a pass is kept, a refusal is found again with its lines)
    passed = cache.key("wiring", structure_key(flat, roles, contract,
                                               [o.identity() for o in objectives]))
    if problems or cache.load(passed, "wiring") is None:
        problems += wiring_problems(flat, contract, objectives)
        if not problems:
            cache.store(passed, {}, "wiring")
    if problems:
        raise HessError(problems)
    return contract


def check_sustained(study: StudyDef, contract: Contract, params: dict) -> None:
    """The stores flagged sustained = true, whatever the objective, at most one per control
    (compile/objectives.refuse_more_held_than_controls)."""
    refuse_more_held_than_controls(
        contract, contract.sustained(params),
        declaration_span(study.entry.node, contract.topology, study.entry.node.span),
        "sustained = true on", "set sustained = true on {most} at most")


def _generate(flat: FlatModel, roles: dict[str, str], contract: Contract, params: dict,
              objectives: list[Objective]) -> dict:
    """Cache miss: SymPy derives and codegen writes the functions."""
    # cold path: these load SymPy, which a run on cached code never needs
    from hessdsl.compile.codegen import generate_function
    from hessdsl.compile.power_split import compile_power_split, residuals
    from hessdsl.compile.solve import Judgements, Nominal, causalize, prune

    topo = roles["topology"]
    hess = build_system(flat, (topo,))
    for missing, span in [(s, flat.variables[s].span) for s in hess.states
                          if flat.variables[s].start is None]:
        raise HessError(Diagnostic(span, f"state '{missing}' needs a start value",
                                   ("write e.g. 'Real x(start = 0)'",)))
    judgements = Judgements()
    split = compile_power_split(flat, hess, contract, objectives,
                                Nominal(nominal_env(flat, hess, params), judgements))
    car = build_system(flat, (roles["vehicle"],))
    env = Nominal(nominal_env(flat, car, params), judgements)
    assigns = causalize(residuals(car), [e.span for e in car.equations], list(car.unknowns), env,
                        {}, car.name)
    outs = [contract.vehicle_demand] + [f"{roles['vehicle']}.{o}" for o in VEHICLE_OUTPUTS]
    for o in outs:
        if o not in dict(assigns):
            raise HessError(Diagnostic(flat.span or Span(flat.name),
                                       f"the vehicle model must compute '{o}'"))
    assigns = prune(assigns, outs)
    computed = {n for n, _ in assigns}
    needed = sorted({str(s) for _, e in assigns for s in e.free_symbols} - computed)
    vehicle_src = generate_function("vehicle", needed, assigns, outs, scalar=True)
    return {
        "vehicle": {"source": vehicle_src, "args": needed, "outputs": outs},
        "split": {"source": split.source, "array_source": split.array_source,
                  "args": split.args, "outputs": split.outputs,
                  "constraints": split.constraints, "states": split.states,
                  "derivatives": split.derivatives,
                  "objective_rates": split.objective_rates,
                  "objectives": split.objectives, "rates": split.rates,
                  "co_states": split.co_states, "open": split.open, "rests": split.rests,
                  "implicit": split.implicit},
        "judged": judgements.as_dict(),
    }
