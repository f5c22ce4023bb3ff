"""Compile a storage topology into the numeric functions the power-split solver calls.

From the flat equations of the topology component (e.g. `hess`) and its contract (its one
control, its demand and its stores: hessdsl.compile.contract), SymPy derives:

- ``pre``: everything that depends on the states only (OCV, resistance, SoC…), once per step;
- ``forward``: everything else, given the motor power and the control;
- ``rate``/``drate``/``newton`` (slope and curvature) per objective, closed expressions of the
  control;
- ``stationary_<objective>_pos``/``_neg``: the minimisers of an objective's rate (a
  charge-sustaining one with a constant co-state ``lam`` on the sustained store's current) on
  each side of the kink at control = 0, where SymPy solves the stationarity condition in
  closed form (objectives without one are minimised numerically by the kernel);
- ``rest``: per store, the control at which it carries no power (a store that does not
  exist holds the control there);
- ``bound_<i>``: for every variable with `min`/`max`, the control at which it reaches a given
  bound (an inverse problem: the same equations, sorted with that variable known and the
  control unknown). Bounds on quantities of the states only (SoC) apply after the step.

The result is Python source (cacheable) plus metadata naming each function's arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp

from hessdsl.compile.codegen import generate_function
from hessdsl.compile.contract import SUSTAINING, Contract
from hessdsl.compile.names import BOUND, DT, LAM
from hessdsl.compile.nominal import start_name, start_value
from hessdsl.compile.solve import Nominal, causalize, inline, learn, prune
from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.compile.system import System, der_name
from hessdsl.model.flat import FlatModel


@dataclass
class Constraint:
    variable: str
    after_step: bool  # depends on states only: enforced on the value after the step
    min_expr: object  # flat expression or None
    max_expr: object
    control: str  # this constraint's own copy of the control in the generated functions
    store: str | None  # the store it belongs to (it applies only where that store exists)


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
    closed_form: list[str] = field(default_factory=list)  # objectives with closed minimisers
    objectives: list[str] = field(default_factory=list)  # every objective with a rate


def _abstract(expr, var):
    """Replace every maximal sub-expression free of ``var`` by a symbol (and the table to undo
    it): the solver then sees a small equation in ``var``, e.g. k1/sqrt(k2 - k3*u) = k4."""
    table: dict = {}
    memo: dict = {}

    def walk(e):
        if e.is_Atom:
            return e
        if var not in e.free_symbols:
            if e not in memo:
                k = sp.Symbol(f"k_{len(memo)}", real=True)
                memo[e] = k
                table[k] = e
            return memo[e]
        if e.is_Add or e.is_Mul:
            free = [a for a in e.args if var not in a.free_symbols]
            dep = [walk(a) for a in e.args if var in a.free_symbols]
            head = [walk(e.func(*free))] if free else []
            return e.func(*head, *dep)
        return e.func(*[walk(a) for a in e.args])

    return walk(expr), table


def residuals(system: System) -> list:
    return [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]


def _free(expr) -> list[str]:
    return sorted(str(s) for s in expr.free_symbols)


def _depends(assignments, roots: set[str]) -> set[str]:
    """Names whose value depends (transitively) on any of ``roots``."""
    dep = set(roots)
    for name, expr in assignments:
        if {str(s) for s in expr.free_symbols} & dep:
            dep.add(name)
    return dep - roots


def _strip_dirac(expr):
    return expr.replace(sp.DiracDelta, lambda *a: sp.Integer(0))


def _abs_as_piecewise(expr):
    """|z| as a Piecewise, so derivatives stay real for expressions SymPy cannot prove real."""
    return expr.replace(sp.Abs, lambda z: sp.Piecewise((z, z >= 0), (-z, True)))


def _algebraic_in(expr, var) -> bool:
    """No function of ``var`` (exp, log, abs, a further kink: Piecewise) and no power with
    ``var`` in its exponent: sp.solve may find closed roots; otherwise the kernel minimises
    numerically."""
    for f in expr.atoms(sp.Function, sp.Pow, sp.Piecewise):
        if isinstance(f, sp.Pow):
            if var in f.exp.free_symbols:
                return False
        elif var in f.free_symbols:
            return False
    return True


def compile_power_split(flat: FlatModel, system: System, contract: Contract,
                        objectives: list[str], nominal: dict) -> PowerSplitCode:
    """``objectives``: the objective names the topology defines (its variables of those
    names are the rates); one whose name ends in ``_cs`` adds ``lam`` times the current of
    the sustained store (a constant co-state, found by shooting). A topology without a
    control (passive wiring) gets ``pre``, ``forward`` and ``values`` only: it is simulated,
    and its limits are checked, not imposed."""
    control, demand = (contract.controls or [None])[0], contract.demand
    res = residuals(system)
    spans = [e.span for e in system.equations]
    env = nominal.copy()
    start = {}  # each unknown's start value, a known of its own: choices made on it are judged
    for name in system.unknowns:
        if name in flat.variables:
            env[start_name(name)] = start_value(flat, name, env)
            start[name] = symbol(start_name(name))
    assignments = causalize(res, spans, list(system.unknowns), env, start, system.name)
    forward_nominal = env.copy()
    inputs = {demand} | ({control} if control else set())
    control_dependent = _depends(assignments, inputs)
    pre = [(n, e) for n, e in assignments if n not in control_dependent]
    post = [(n, e) for n, e in assignments if n in control_dependent]
    pre_names = [n for n, _ in pre]

    sources: list[str] = []  # scalar code for the compiled kernel
    array_sources: list[str] = []  # the same functions over numpy arrays (DP, tests, tools)
    args: dict[str, list[str]] = {}
    outputs: dict[str, list[str]] = {}

    def emit(fname: str, assigns, outs: list[str], extra_args: list[str] = ()):
        computed = {n for n, _ in assigns}
        needed = set()
        for _, e in assigns:
            needed |= {str(s) for s in e.free_symbols}
        fargs = sorted((needed - computed) | set(extra_args))
        sources.append(generate_function(fname, fargs, assigns, outs, scalar=True))
        array_sources.append(generate_function(fname, fargs, assigns, outs))
        args[fname] = fargs
        outputs[fname] = outs

    emit("pre", pre, pre_names)
    emit("forward", post, [n for n, _ in post])

    keep = set(pre_names)
    closed = _objectives(contract, objectives, post, keep, nominal, emit) if control else []
    if control:
        _rests(contract, system, res, spans, forward_nominal, emit)
    constraints = _constraints(flat, system, contract, res, spans, pre, post, pre_names,
                               control_dependent, forward_nominal, emit)
    return PowerSplitCode(
        source="\n".join(sources), array_source="\n".join(array_sources), args=args,
        outputs=outputs,
        constraints=[{"variable": k.variable, "after_step": k.after_step,
                      "control": k.control, "bound": f"{BOUND}_{i}", "store": k.store}
                     for i, k in enumerate(constraints)],
        states=list(system.states), closed_form=closed, objectives=list(objectives),
        derivatives={s: der_name(s) for s in system.states})


def _objectives(contract: Contract, objectives: list[str], post, keep: set, nominal: dict,
                emit) -> list[str]:
    """rate/drate/newton of every objective, and its closed-form minimisers on each side of
    0 where SymPy finds them; returns the objectives that have them."""
    control = contract.controls[0]
    c, u = symbol(control), sp.Symbol("u_side", positive=True)
    lam = symbol(LAM)
    sustained = contract.sustained(nominal)
    if isinstance(nominal, Nominal):
        nominal.judgements.sustained([s.name for s in sustained])
    closed: list[str] = []
    for objective in objectives:
        rate = _abs_as_piecewise(inline(symbol(f"{contract.topology}.{objective}"), post, keep))
        extra = []
        if objective.endswith(SUSTAINING) and sustained:
            rate = rate + lam * inline(symbol(sustained[0].var("I")), post, keep)
            extra = [LAM]
        d1 = _strip_dirac(sp.diff(rate, c))
        d2 = _strip_dirac(sp.diff(d1, c))
        emit(f"rate_{objective}", [("value", rate)], ["value"], extra)
        emit(f"drate_{objective}", [("value", d1)], ["value"], extra)
        # slope and curvature together (shared subexpressions) for Newton's method
        emit(f"newton_{objective}", [("slope", d1), ("curvature", d2)], ["slope", "curvature"],
             extra)
        sides = []
        for side, sign in (("pos", 1), ("neg", -1)):
            d_side = sp.diff(rate.subs(c, sign * u), u)
            roots = []
            if _algebraic_in(d_side, u):
                d_side, coefficients = _abstract(d_side, u)
                try:
                    # no checking: a spurious root of the squared equation is only one more
                    # admissible candidate; the solver keeps the candidate with the least rate
                    roots = sp.solve(d_side, u, check=False, simplify=False, rational=False)
                except NotImplementedError:
                    roots = []
            sides.append((side, [sign * r.xreplace(coefficients) for r in roots]))
        if all(roots for _, roots in sides):
            closed.append(objective)
            for side, roots in sides:
                cands = [(f"value_{i}", r) for i, r in enumerate(roots)]
                emit(f"stationary_{objective}_{side}", cands, [n for n, _ in cands], extra)
    return closed


def _rests(contract: Contract, system: System, res, spans, forward_nominal: dict, emit):
    """The control at which each store carries no power: where a store that does not exist
    (strings = 0) holds the control."""
    control = contract.controls[0]
    rest_assigns = []
    for j, store in enumerate(contract.stores):
        p_store = store.var("P")
        r = [x.xreplace({symbol(p_store): sp.Integer(0)}) for x in res]
        unknowns = [x for x in system.unknowns if x != p_store] + [control]
        inv_env = forward_nominal.copy()
        inv_env.pop(control, None)
        inv = causalize_for(r, spans, unknowns, inv_env, {control: 0.0},
                            f"{system.name} (store {store.name} at rest)", control)
        rename = {symbol(n): symbol(f"{n}#rest{j}") for n, _ in inv}
        rest_assigns += [(f"{n}#rest{j}", e.xreplace(rename)) for n, e in inv]
    emit("rest", rest_assigns, [f"{control}#rest{j}" for j in range(len(contract.stores))])


def _constraints(flat: FlatModel, system: System, contract: Contract, res, spans, pre, post,
                 pre_names, control_dependent, forward_nominal: dict, emit) -> list:
    """Every limited variable of the topology: its value (``values``) and, with a control,
    the control at which it reaches a given bound (``bounds``)."""
    control = (contract.controls or [None])[0]
    c = symbol(control) if control else None
    keep = set(pre_names)
    constraints = []
    inverse_assigns, value_assigns = [], []
    state_set = set(system.states)
    names = sorted(v.name for v in flat.variables.values()
                   if (v.min is not None or v.max is not None) and not v.is_parameter
                   and v.owner[: len(system.root)] == system.root)
    for name in names:
        var = flat.variables[name]
        i = len(constraints)
        bound, own_control = symbol(f"{BOUND}_{i}"), symbol(f"{control}#{i}")
        owner = contract.store_of(name)
        if name in control_dependent:
            # inverse problem: `name` known (= bound), control unknown
            r = [x.xreplace({symbol(name): bound}) for x in res]
            unknowns = [x for x in system.unknowns if x != name] + [control]
            after = False
            value = inline(symbol(name), post, keep)
        else:
            expr = inline(symbol(name), pre, set()) if name in pre_names else symbol(name)
            if not ({str(s) for s in expr.free_symbols} & state_set):
                continue  # a limit on parameters only: a design constraint, checked elsewhere
            shifted = expr.xreplace({symbol(s): symbol(s) + symbol(DT) * symbol(der_name(s))
                                     for s in system.states})
            r = res + [shifted - bound]
            unknowns = list(system.unknowns) + [control]
            after = True
            ders = {symbol(der_name(s)): inline(symbol(der_name(s)), post, keep)
                    for s in system.states}
            value = inline(shifted.xreplace(ders), post, keep)
        if control is None:  # nothing to invert: the value is checked against its bounds
            value_assigns.append((f"value#{i}", value))
            constraints.append(Constraint(name, after, var.min, var.max, None,
                                          owner.name if owner else None))
            continue
        inv_env = forward_nominal.copy()
        learn(inv_env, str(bound), symbol(name))
        learn(inv_env, DT, sp.Integer(1))
        inv_env.pop(control, None)
        inv = causalize_for(r, spans + [var.span] * (len(r) - len(spans)), unknowns, inv_env,
                            {control: 0.0}, f"{system.name} (limit on {name})", control)
        # rename this inverse's intermediate names so all inverses share one function
        rename = {symbol(n): symbol(f"{n}#{i}") for n, _ in inv}
        inverse_assigns += [(f"{n}#{i}", e.xreplace(rename)) for n, e in inv]
        # the variable as a function of the control, to validate the inverse (a bound may lie
        # beyond the solution branch, e.g. a current past the maximum-power point)
        value_assigns.append((f"value#{i}", value.xreplace({c: own_control})))
        constraints.append(Constraint(name, after, var.min, var.max, f"{control}#{i}",
                                      owner.name if owner else None))
    if control is not None:
        emit("bounds", inverse_assigns, [k.control for k in constraints])
    emit("values", value_assigns, [f"value#{i}" for i in range(len(constraints))])
    return constraints


def causalize_for(res, spans, unknowns, env, start, model, target):
    """Like causalize, but only the blocks that ``target`` needs are solved."""
    from hessdsl.compile.causal import sort_equations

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
    assigns = causalize(sub_res, [spans[i] for i in keep_eqs], sub_unknowns, env, start, model)
    return prune(assigns, [target])
