"""Compile a storage topology into the numeric functions the power-split solver calls.

From the flat equations of the topology component (e.g. `hess`) and its contract (its
controls, its demand and its stores: hessdsl.compile.contract), SymPy derives:

- ``pre``: everything that depends on the states only (OCV, resistance, SoC…), once per step;
- ``forward``: everything else, given the motor power and the controls;
- per objective, its rate as a closed expression of the control (a charge-sustaining one
  with a constant co-state ``lam``, ``lam_1``… on the current of each sustained store), from
  which compile/objective_code derives that objective's functions (``rate``/``drate``/
  ``newton``, the closed-form ``stationary`` minimisers) when a run first minimises it;
- ``rest``: per store, the control at which it carries no power (a store that does not
  exist holds the control there);
- ``open_<j>`` (no control): the wiring with store j open, i.e. not there (no power, no
  current, its terminal voltage whatever the rest of the circuit sets): the outputs of
  ``forward`` and ``values`` for a design where that store does not exist;
- ``bound_<i>``: for every variable with `min`/`max`, the control at which it reaches a given
  bound (an inverse problem: the same equations, sorted with that variable known and the
  control unknown). Bounds on quantities of the states only (SoC) apply after the step.

With two controls the problem is nested (docs/solver.md): the second control is the *inner*
one, and everything above is derived for it with the first (*outer*) control a known input;
the limits and stores that do not depend on the inner control get their functions for the
outer one (``bounds_outer``, ``values_outer``, ``rest_outer``), and ``rest_pairs`` gives the
outer control at which two stores both carry no power.

The result is Python source (cacheable) plus metadata naming each function's arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp

from hessdsl.compile.causal import sort_equations
from hessdsl.compile.contract import Contract
from hessdsl.compile.implicit import ImplicitBase
from hessdsl.compile.names import BOUND, DT, lam_name
from hessdsl.compile.nominal import start_name, start_value
from hessdsl.compile.objective_code import Functions, abs_as_piecewise, objective_code, rate_text
from hessdsl.compile.objectives import Objective, co_state_stores
from hessdsl.compile.reached import reached_value, unsafe_names
from hessdsl.compile.solve import causalize, inline, learn, prune
from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.compile.system import System, der_name
from hessdsl.diagnostics import HessError
from hessdsl.lang import ast
from hessdsl.model.flat import FlatModel


@dataclass
class Constraint:
    variable: str
    after_step: bool  # depends on states only: enforced on the value after the step
    min_expr: object  # flat expression or None
    max_expr: object
    control: str  # this constraint's own copy of the control in the generated functions
    store: str | None  # the store it belongs to (it applies only where that store exists)
    checked: object = None  # what is checked: the variable, or a state's value after the step
    outer: bool = False  # with two controls: it does not depend on the inner control


@dataclass
class PowerSplitCode:
    """Generated source and the argument lists of its functions (all JSON-serialisable)."""

    source: str
    array_source: str
    args: dict[str, list[str]]
    outputs: dict[str, list[str]]
    constraints: list[dict] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    derivatives: dict[str, str] = field(default_factory=dict)  # state -> der name
    objectives: list[str] = field(default_factory=list)  # every objective's key
    rates: dict[str, str] = field(default_factory=dict)  # key -> the variable integrated
    # key -> the stores whose currents carry the co-states lam, lam_1… (in that order)
    co_states: dict[str, list[str]] = field(default_factory=dict)
    # no control: per store, None where ``open_<j>`` runs the wiring without it, else why not
    open: dict[str, str | None] = field(default_factory=dict)
    # which stores each rest function covers: {"rest": [j…]}, with two controls also
    # "rest_outer" (store indices) and "rest_pairs" ([j, k] pairs)
    rests: dict[str, list] = field(default_factory=dict)
    # key -> {"rate": the rate as text, "co_states": [lam…]}: each objective's own functions
    # are generated from it on its first run (compile/objective_code)
    objective_rates: dict[str, dict] = field(default_factory=dict)
    # the blocks ``forward`` solves by Newton (compile/implicit): their unknowns and the index
    # of their first equation in the flat model (cached by structure: not a file's line)
    implicit: list[dict] = field(default_factory=list)


def residuals(system: System) -> list:
    return [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]


def _depends(assignments, roots: set[str]) -> set[str]:
    """Names whose value depends (transitively) on any of ``roots``."""
    dep = set(roots)
    for name, expr in assignments:
        if {str(s) for s in expr.free_symbols} & dep:
            dep.add(name)
    return dep - roots


def compile_power_split(flat: FlatModel, system: System, contract: Contract,
                        objectives: list[Objective], nominal: dict) -> PowerSplitCode:
    """``objectives``: what the study can minimise (hessdsl.compile.objectives); one that
    holds a store adds ``lam`` times that store's current to its rate (a constant co-state,
    found by shooting). A rate that is not a variable of the model is computed by
    ``forward`` as a variable of its own (the kernel integrates it). A topology without a
    control (passive wiring) gets ``pre``, ``forward`` and ``values`` only: it is simulated,
    and its limits are checked, not imposed."""
    controls, demand = contract.controls, contract.demand
    control = controls[-1] if controls else None  # the inner control with two
    res = residuals(system)
    spans = [e.span for e in system.equations]
    env = nominal.copy()
    start = {}  # each unknown's start value, a known of its own: choices made on it are judged
    for name in system.unknowns:
        if name in flat.variables:
            env[start_name(name)] = start_value(flat, name, env)
            start[name] = symbol(start_name(name))
    limits, starts = declared_limits(flat, system), declared_starts(flat, system)
    several: set[str] = set()  # unknowns of blocks with more than one solution
    assignments = causalize(res, spans, list(system.unknowns), env, start, system.name, limits,
                            starts, several)
    forward_nominal = env.copy()
    inputs = {demand} | set(controls)
    control_dependent = _depends(assignments, inputs)
    pre = [(n, e) for n, e in assignments if n not in control_dependent]
    post = [(n, e) for n, e in assignments if n in control_dependent]
    post += [(o.variable, to_sympy(o.rate)) for o in objectives
             if not isinstance(o.rate, ast.Ref) and o.variable not in {n for n, _ in post}]
    pre_names = [n for n, _ in pre]

    functions = Functions()
    emit = functions.emit
    emit("pre", pre, pre_names)
    emit("forward", post, [n for n, _ in post])

    keep = set(pre_names)
    co_states = {o.key: co_state_stores(o, contract, nominal) for o in objectives}
    rates = _rates(contract, objectives, co_states, post, keep) if control else {}
    declared = (limits, starts)
    rests = _rests(contract, system, res, spans, forward_nominal, emit,
                   _depends(assignments, {control}), declared) if control else {}
    constraints = _constraints(flat, system, contract, res, spans, pre, post, pre_names,
                               control_dependent, forward_nominal, emit, declared,
                               unsafe_names(assignments, several))
    opened = {} if control else _open_stores(contract, system, flat.equations, res, spans,
                                             pre + post, constraints, nominal, limits, starts,
                                             emit)
    return PowerSplitCode(
        source="\n".join(functions.sources), array_source="\n".join(functions.array_sources),
        args=functions.args, outputs=functions.outputs,
        constraints=[{"variable": k.variable, "after_step": k.after_step,
                      "control": k.control, "bound": f"{BOUND}_{i}", "store": k.store,
                      "outer": k.outer}
                     for i, k in enumerate(constraints)],
        states=list(system.states), objectives=[o.key for o in objectives],
        rates={o.key: o.variable for o in objectives},
        co_states={k: [s.name for s in held] for k, held in co_states.items()},
        derivatives={s: der_name(s) for s in system.states}, open=opened, rests=rests,
        objective_rates=rates, implicit=_implicit_blocks(post, flat.equations))


def _implicit_blocks(assignments, flat_equations) -> list[dict]:
    """The Newton blocks among ``assignments``, for the reasons of a design they fail."""
    blocks = {f.block.name: f.block for _, e in assignments for f in e.atoms(ImplicitBase)}
    return [{"unknowns": [str(t) for t in b.tears], "equation": next(
        (k for k, e in enumerate(flat_equations) if b.spans and e.span == b.spans[0]), None)}
        for _, b in sorted(blocks.items())]


def declared_limits(flat: FlatModel, system: System) -> dict:
    """min and max of every limited unknown as expressions of the knowns (None: not
    declared): the compiler picks a block's solution within them at the nominal values."""
    out = {}
    for name in system.unknowns:
        var = flat.variables.get(name)
        if var is not None and (var.min is not None or var.max is not None):
            out[name] = tuple(None if e is None else to_sympy(e) for e in (var.min, var.max))
    return out


def declared_starts(flat: FlatModel, system: System) -> dict:
    """The start value of every unknown that declares one, an expression of the knowns:
    where the Newton iteration of a loop without a closed form starts (compile/implicit)."""
    return {name: to_sympy(flat.variables[name].start) for name in system.unknowns
            if name in flat.variables and flat.variables[name].start is not None}


def _rates(contract: Contract, objectives: list[Objective], co_states: dict, post,
           keep: set) -> dict[str, dict]:
    """Per objective, its rate in the control (with a constant co-state times the current of
    each held store) as text, and its co-states: what compile/objective_code derives the
    objective's functions from, when a run first minimises it (a rate through a Newton
    block: its functions themselves, ``code``)."""
    out = {}
    for o in objectives:
        rate = abs_as_piecewise(inline(symbol(o.variable), post, keep))
        extra = [lam_name(j) for j in range(len(co_states[o.key]))]
        if extra:
            rate = rate + sum(symbol(lam) * inline(symbol(s.var("I")), post, keep)
                              for lam, s in zip(extra, co_states[o.key], strict=True))
        if rate.atoms(ImplicitBase):  # a Newton block has no text form: derived now
            out[o.key] = {"code": objective_code(o.key, contract.controls[-1], rate, extra)}
        else:
            out[o.key] = {"rate": rate_text(rate), "co_states": extra}
    return out


def _rests(contract: Contract, system: System, res, spans, forward_nominal: dict, emit,
           inner_dependent: set[str], declared: tuple) -> dict[str, list]:
    """The control at which each store carries no power: where a store that does not exist
    (strings = 0) holds the control. With two controls, a store whose power depends on the
    inner control holds the inner one (``rest``), any other the outer one (``rest_outer``);
    two stores that do not exist fix the outer control together (``rest_pairs``)."""
    controls, stores = contract.controls, contract.stores
    if len(controls) == 1:
        every = list(range(len(stores)))
        _emit_rests(system, res, spans, forward_nominal, emit, "rest", controls,
                    [[j] for j in every], stores, declared)
        return {"rest": every}
    outer, inner = controls
    own = [j for j, s in enumerate(stores) if s.var("P") in inner_dependent]
    rest = [j for j in range(len(stores)) if j not in own]
    pairs = [[j, k] for j in range(len(stores)) for k in range(j + 1, len(stores))]
    for fname, free, sets in (("rest", [inner], [[j] for j in own]),
                              ("rest_outer", [outer], [[j] for j in rest]),
                              ("rest_pairs", [outer, inner], pairs)):
        _emit_rests(system, res, spans, forward_nominal, emit, fname, free, sets, stores,
                    declared)
    return {"rest": own, "rest_outer": rest, "rest_pairs": pairs}


def _emit_rests(system: System, res, spans, forward_nominal: dict, emit, fname: str,
                free: list[str], sets: list[list[int]], stores, declared: tuple) -> None:
    """``fname``: for each set of stores, the control ``free[0]`` at which all of them carry
    no power, the controls ``free`` unknown (outputs ``<control>#rest<j>[_<k>]``)."""
    control = free[0]
    assigns = []
    for group in sets:
        tag = "_".join(str(j) for j in group)
        powers = [stores[j].var("P") for j in group]
        r = [x.xreplace({symbol(p): sp.Integer(0) for p in powers}) for x in res]
        unknowns = [x for x in system.unknowns if x not in powers] + free
        inv_env = forward_nominal.copy()
        for c in free:
            inv_env.pop(c, None)
        names = " and ".join(stores[j].name for j in group)
        inv = causalize_for(r, spans, unknowns, inv_env, {c: 0.0 for c in free},
                            f"{system.name} (store {names} at rest)", control, declared)
        rename = {symbol(n): symbol(f"{n}#rest{tag}") for n, _ in inv}
        assigns += [(f"{n}#rest{tag}", e.xreplace(rename)) for n, e in inv]
    emit(fname, assigns, [f"{control}#rest{'_'.join(str(j) for j in g)}" for g in sets])


def _constraints(flat: FlatModel, system: System, contract: Contract, res, spans, pre, post,
                 pre_names, control_dependent, forward_nominal: dict, emit,
                 declared: tuple, unsafe: set[str]) -> list:
    """Every limited variable of the topology: its value (``values``) and, with a control,
    the control at which it reaches a given bound (``bounds``) and, where composing the two
    saves the forward solution's roots, its value there (``reached``: compile/reached;
    ``unsafe``: the variables that depend on a block with several solutions). With two
    controls a limit that does not depend on the inner control is inverted for the outer
    one (``bounds_outer``, ``values_outer``, ``reached_outer``). With one control, also
    ``limits``: every limited variable at one value of the control, their common
    subexpressions computed once (a pack's root serves its current, voltage and SoC), for
    the kernel's interior minimiser (compile/kernel_parts.interior_minimiser)."""
    controls = contract.controls
    keep = set(pre_names)
    constraints = []
    at_control = []
    inverse_assigns: dict[bool, list] = {False: [], True: []}
    value_assigns: dict[bool, list] = {False: [], True: []}
    reached_assigns: dict[bool, list] = {False: [], True: []}
    state_set = set(system.states)
    names = sorted(v.name for v in flat.variables.values()
                   if (v.min is not None or v.max is not None) and not v.is_parameter
                   and v.owner[: len(system.root)] == system.root)
    for name in names:
        var = flat.variables[name]
        i = len(constraints)
        bound = symbol(f"{BOUND}_{i}")
        owner = contract.store_of(name)
        if name in control_dependent:
            # inverse problem: `name` known (= bound), control unknown
            r = [x.xreplace({symbol(name): bound}) for x in res]
            unknowns = [x for x in system.unknowns if x != name and x not in keep]
            after = False
            checked = symbol(name)
            value = inline(checked, post, keep)
        else:
            expr = inline(symbol(name), pre, set()) if name in pre_names else symbol(name)
            if not ({str(s) for s in expr.free_symbols} & state_set):
                continue  # a limit on parameters only: a design constraint, checked elsewhere
            shifted = expr.xreplace({symbol(s): symbol(s) + symbol(DT) * symbol(der_name(s))
                                     for s in system.states})
            r = res + [shifted - bound]
            unknowns = [x for x in system.unknowns if x not in keep]
            after = True
            checked = shifted
            ders = {symbol(der_name(s)): inline(symbol(der_name(s)), post, keep)
                    for s in system.states}
            value = inline(shifted.xreplace(ders), post, keep)
        if not controls:  # nothing to invert: the value is checked against its bounds
            value_assigns[False].append((f"value#{i}", value))
            constraints.append(Constraint(name, after, var.min, var.max, None,
                                          owner.name if owner else None, checked))
            continue
        # the inner (or only) control, unless the limit does not depend on it
        outer = len(controls) == 2 and symbol(controls[1]) not in value.free_symbols
        control = controls[0] if outer else controls[-1]
        unknowns.append(control)
        # what ``pre`` computes (the states' OCV, resistance…) is known here: its equations
        # drop out, so an inverse costs a few operations instead of the cells' laws again
        r_spans = spans + [var.span] * (len(r) - len(spans))
        solving = set(unknowns)
        kept = [i for i, x in enumerate(r) if {str(s) for s in x.free_symbols} & solving]
        r, r_spans = [r[i] for i in kept], [r_spans[i] for i in kept]
        inv_env = forward_nominal.copy()
        learn(inv_env, str(bound), symbol(name))
        learn(inv_env, DT, sp.Integer(1))
        inv_env.pop(control, None)
        inv = causalize_for(r, r_spans, unknowns, inv_env,
                            {control: 0.0}, f"{system.name} (limit on {name})", control,
                            declared)
        # rename this inverse's intermediate names so all inverses share one function
        rename = {symbol(n): symbol(f"{n}#{i}") for n, _ in inv}
        inverse_assigns[outer] += [(f"{n}#{i}", e.xreplace(rename)) for n, e in inv]
        # the variable as a function of the control, to validate the inverse (a bound may lie
        # beyond the solution branch, e.g. a current past the maximum-power point)
        value_assigns[outer].append((f"value#{i}", value.xreplace(
            {symbol(control): symbol(f"{control}#{i}")})))
        at_control.append((f"value#{i}", value))
        reached = reached_value(checked, post, keep, inv, unsafe, value)
        if reached is not None:
            reached_assigns[outer].append((f"reached#{i}", reached))
        constraints.append(Constraint(name, after, var.min, var.max, f"{control}#{i}",
                                      owner.name if owner else None, checked, outer))
    for outer, suffix in ((False, ""), (True, "_outer")):
        if outer and len(controls) < 2:
            continue
        own = [k for k in constraints if k.outer == outer]
        if controls:
            emit("bounds" + suffix, inverse_assigns[outer], [k.control for k in own])
        emit("values" + suffix, value_assigns[outer],
             [f"value#{i}" for i, k in enumerate(constraints) if k.outer == outer])
        if reached_assigns[outer]:
            emit("reached" + suffix, reached_assigns[outer],
                 [n for n, _ in reached_assigns[outer]])
    if len(controls) == 1 and at_control:
        shared, reduced = sp.cse([v for _, v in at_control], order="none",
                                 symbols=sp.numbered_symbols("shared#", real=True))
        emit("limits", [(str(x), e) for x, e in shared] +
             [(n, r) for (n, _), r in zip(at_control, reduced, strict=True)],
             [n for n, _ in at_control])
    return constraints


def _open_stores(contract: Contract, system: System, flat_equations: list, res, spans,
                 assignments, constraints, nominal: dict, limits: dict, starts: dict,
                 emit) -> dict[str, dict | None]:
    """A wiring without a control, with one store that does not exist: the store is an open
    circuit. Outside the store its power and current are 0 and its terminal voltage is a new
    unknown (whatever the rest of the circuit sets, e.g. the bus voltage of a parallel
    wiring); its own equations still run, at no power. ``open_<j>`` computes the outputs of
    ``pre``, ``forward`` and ``values`` of that circuit; where it has no solution (the wiring
    cannot do without that store) the reason is kept instead, and such a design is infeasible:
    its message and the index of its equation in the flat model, not the equation's place in
    the file, since the code is cached by structure and serves other files and lines too."""
    computed = [n for n, _ in assignments]
    opened: dict[str, str | None] = {}
    for j, store in enumerate(contract.stores):
        inside = tuple(store.path.split("."))
        p, i, v = (symbol(store.var(m)) for m in ("P", "I", "V"))
        terminal = symbol(f"{store.var('V')}#open")
        cut = [r.xreplace({p: sp.Integer(0)}) if e.owner[: len(inside)] == inside
               else r.xreplace({p: sp.Integer(0), i: sp.Integer(0), v: terminal})
               for e, r in zip(system.equations, res, strict=True)]
        unknowns = [u for u in system.unknowns if u != str(p)]
        if any(terminal in r.free_symbols for r in cut):
            unknowns.append(str(terminal))
        try:
            assigns = causalize(cut, spans, unknowns, nominal.copy(), {},
                                f"{system.name} without store {store.name}", limits, starts)
        except HessError as err:
            first = err.diagnostics[0]
            opened[store.name] = {"message": first.message, "equation": next(
                (k for k, e in enumerate(flat_equations) if e.span == first.span), None)}
            continue
        assigns = [(str(p), sp.Integer(0))] + assigns
        values = [(f"value#{k}", c.checked) for k, c in enumerate(constraints)]
        emit(f"open_{j}", assigns + values, computed + [n for n, _ in values])
        opened[store.name] = None
    return opened


def causalize_for(res, spans, unknowns, env, start, model, target, declared):
    """Like causalize, but only the blocks that ``target`` needs are solved. ``declared``:
    the unknowns' (limits, start values), as the forward code has them, so that a Newton
    block in an inverse starts and stays where the model says, like the same block forward
    (and its cached code is judged by the same declarations)."""
    unknown_set = set(unknowns)
    incidence = [{str(s) for s in r.free_symbols} & unknown_set for r in res]
    blocks = sort_equations(incidence, unknowns, spans, model)
    needed = {target}
    keep_eqs: list[int] = []
    for block in reversed(blocks):
        if needed & set(block.unknowns):
            keep_eqs.extend(block.equations)
            for i in block.equations:
                needed |= incidence[i]
    keep_eqs.sort()
    sub_res = [res[i] for i in keep_eqs]
    sub_unknowns = [u for u in unknowns if u in needed]
    assigns = causalize(sub_res, [spans[i] for i in keep_eqs], sub_unknowns, env, start, model,
                        *declared)
    return prune(assigns, [target])
