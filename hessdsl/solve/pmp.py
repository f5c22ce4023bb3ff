"""The inner layer: Pontryagin power split over a drive cycle, for all designs at once.

With constant co-states (the paper's λ = 0, or a constant λ on the hp current for the
charge-sustaining variant) PMP reduces to minimising the objective's rate at each step over
the admissible control interval, with the states frozen at the step's start (explicit Euler).
This module prepares the arrays (one entry per design point: γ × cells of all pairs) and
turns the compiled kernel's output (hessdsl.solve.kernel) into totals, traces and reasons.
All physics comes from the functions compiled from the .hess models.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hessdsl.compile.objective_cache import with_objective
from hessdsl.diagnostics import Located
from hessdsl.model import units
from hessdsl.model.evaluate import breaks, broken_assertions, evaluate
from hessdsl.solve.kernel import (
    FAIL,
    costates,
    kernel_source,
    leaf,
    load_kernel,
    run_kernel,
)


@dataclass
class Drive:
    """The cycle seen by every design: per-interval arrays (N,) and motor power (N, D)."""

    dt: np.ndarray
    t0: np.ndarray
    v_mean: np.ndarray
    P_em: np.ndarray
    P_shaft: np.ndarray
    P_loss_em: np.ndarray
    distance_m: float


@dataclass
class Simulation:
    totals: dict[str, np.ndarray]
    feasible: np.ndarray
    reasons: list[str | None]
    final: dict[str, np.ndarray]
    traces: dict[str, np.ndarray] = field(default_factory=dict)
    design_failures: np.ndarray | None = None  # True where a parameter min/max is violated


def drive_for(group, intervals, distance_m: float) -> Drive:
    """Motor power of every interval for every design (vehicle mass depends on the design)."""
    car, contract = group.roles["vehicle"], group.contract
    env = dict(group.params)
    env[f"{car}.v"] = intervals.v_mean[:, None]
    env[f"{car}.a"] = intervals.accel[:, None]
    env[f"{car}.grade"] = intervals.grade[:, None]
    if contract.mass is not None:  # the topology's mass, fed back to the vehicle
        topology_mass, vehicle_mass = contract.mass
        env[vehicle_mass] = np.asarray(group.params[topology_mass])[None, :]
    env["time"] = (intervals.t0 + intervals.dt / 2)[:, None]  # the built-in, mid-interval
    with np.errstate(all="ignore"):
        outs = group.functions["vehicle"](*[env[a] for a in group.vehicle["args"]])
    shape = (intervals.n, group.n)
    P_em, P_shaft, P_loss = (np.broadcast_to(np.asarray(o, dtype=float), shape) for o in outs)
    return Drive(intervals.dt, intervals.t0, intervals.v_mean, P_em, P_shaft, P_loss,
                 distance_m)


def design_constraint_failures(group) -> list[str | None]:
    """min/max on parameters are design constraints: a reason per violating design."""
    reasons: list[str | None] = [None] * group.n
    env = group.params
    for var in group.flat.variables.values():
        if not var.is_parameter or (var.min is None and var.max is None):
            continue
        value = np.asarray(env[var.name], dtype=float)
        for which, expr in (("min", var.min), ("max", var.max)):
            if expr is None:
                continue
            limit = np.broadcast_to(np.asarray(evaluate(expr, env), dtype=float), (group.n,))
            violated = breaks(value, which, limit)
            for d in np.flatnonzero(np.broadcast_to(violated, (group.n,))):
                if reasons[d] is None:
                    reasons[d] = Located(f"design constraint: {var.name} = "
                                         f"{_fmt(value, d, var)} "
                                         f"{'<' if which == 'min' else '>'} {which} "
                                         f"{_fmt(limit, d, var)}", var.span)
    for rule, broken in broken_assertions(group.flat, env, group.n):
        for d in np.flatnonzero(broken):
            if reasons[d] is None:
                reasons[d] = Located(f"design constraint: {rule.message}", rule.span)
    return reasons


def vehicle_limit_failures(group, drive: Drive, reasons: list[str | None]) -> None:
    """min/max on what the vehicle computes per step (P_em(max = motor.P_max "motor power
    limit")): the first step beyond it makes the design infeasible, as FASTSim reports a
    missed trace; the reason is the limit's description."""
    for name, values in zip(group.vehicle["outputs"], (drive.P_em, drive.P_shaft,
                                                         drive.P_loss_em), strict=True):
        var = group.flat.variables[name]
        for which, expr in (("min", var.min), ("max", var.max)):
            if expr is None:
                continue
            limit = np.broadcast_to(np.asarray(evaluate(expr, group.params), dtype=float),
                                    (group.n,))
            bad = breaks(values, which, limit)
            for d in np.flatnonzero(bad.any(axis=0)):
                if reasons[d] is None:
                    k = int(np.argmax(bad[:, d]))
                    what = var.limit_notes.get(which, f"{which} of {var.name}")
                    reasons[d] = Located(f"{what}: {var.name} = {_fmt(values[k], d, var)} "
                                         f"{'<' if which == 'min' else '>'} {which} "
                                         f"{_fmt(limit, d, var)} at step {k} "
                                         f"(t = {float(drive.t0[k]):.6g} s)", var.span)


def _fmt(arr, d, var) -> str:
    """A design value in the parameter's own unit (powers in kW)."""
    flat = np.asarray(arr, dtype=float).ravel()
    x = float(flat[d] if flat.size > 1 else flat[0])
    if var.dims == units.unit("W", var.span).dims:
        return f"{x / 1e3:.4g} kW"
    if var.unit:
        info = units.unit(var.unit, var.span)
        return f"{(x - info.offset) / info.factor:.6g} {var.unit}"
    return f"{x:.6g}"


def compiled_objective(group, objective):
    """The group's compiled objective: an Objective, or the key of one (a declared name)."""
    return group.objectives[objective] if isinstance(objective, str) else objective


def simulate(group, drive: Drive, objective, lam: np.ndarray | None = None,
             keep_traces: bool = False, minimiser: str = "auto") -> Simulation:
    """Run the power split over the whole drive for every design of ``group``, minimising
    ``objective`` (an Objective, or a key of ``group.objectives``) with co-states ``lam``."""
    contract = group.contract
    objective = compiled_objective(group, objective)
    group = with_objective(group, objective)
    module = load_kernel(kernel_source(group.split, contract, objective,
                                       numeric=minimiser == "numeric"))
    n, steps = group.n, len(drive.dt)
    env = group.kernel_params
    with np.errstate(all="ignore"):
        par = np.ascontiguousarray(np.column_stack(
            [np.broadcast_to(np.asarray(env[p], dtype=float), (n,)) for p in module.PARAMETERS]
        )) if module.PARAMETERS else np.zeros((n, 0))
        s0 = np.ascontiguousarray(np.column_stack([
            np.broadcast_to(np.asarray(evaluate(group.flat.variables[s].start, env),
                                       dtype=float), (n,)) for s in module.STATES]))
    exists = store_exists(group)
    limits = limit_arrays(group, env, group.split["constraints"], n)
    tot = np.zeros((n, len(module.TOTALS)))
    tr = np.zeros((len(module.TRACES), steps, n) if keep_traces else (len(module.TRACES), 1, 1))
    constraints = group.split["constraints"]
    fail = np.zeros((n, len(FAIL) + len(constraints)))  # + each limit's value (no control)
    fail[:, 0] = fail[:, 5] = -1
    # a column per co-state (one per sustained store)
    lam = np.zeros((n, len(costates(group.split)))) if lam is None else \
        np.ascontiguousarray(np.asarray(lam, dtype=float).reshape(n, -1))
    run_kernel(module, {"PAR": par, "S0": s0, "EX": exists, "LIM": limits, "PEM": drive.P_em,
                        "DT": np.ascontiguousarray(drive.dt, dtype=float), "LAM": lam,
                        "KEEP": keep_traces, "TOT": tot,
                        "TR": tr, "FAIL": fail}, n)
    totals = complete_totals(group, {k: tot[:, i] for i, k in enumerate(module.TOTALS)},
                             drive)
    reasons = design_constraint_failures(group)
    design_failures = np.array([r is not None for r in reasons])
    vehicle_limit_failures(group, drive, reasons)  # a step of the cycle, not the sizing
    absent = ~store_exists(group)
    for d in range(n):
        if reasons[d] is None and not contract.controls and absent[d].any():
            reasons[d] = open_circuit_failure(group, absent[d])
        if reasons[d] is None and fail[d, 0] >= 0:
            reasons[d] = (step_reason(int(fail[d, 0]), d, drive, fail[d, 1], fail[d, 2],
                                      constraints, int(fail[d, 3]), int(fail[d, 4]),
                                      leaf(contract.controls[int(fail[d, 7])]),
                                      leaf(contract.demand))
                          if contract.controls else
                          limits_reason(int(fail[d, 0]), d, drive, fail[d], group,
                                        leaf(contract.demand)))
    mark_numerical_failures(reasons, totals, drive, [
        (int(fail[d, 5]), module.STATES[int(fail[d, 6])]) if fail[d, 5] >= 0 else None
        for d in range(n)])
    feasible = np.array([r is None for r in reasons])
    final = {s: s0[:, j] for j, s in enumerate(module.STATES)}
    traces = {}
    if keep_traces:
        traces = {k: tr[i] for i, k in enumerate(module.TRACES)}
        traces["v"] = np.broadcast_to(drive.v_mean[:, None], (steps, n))
        traces[leaf(contract.demand)] = drive.P_em
    return Simulation(totals, feasible, reasons, final, traces, design_failures)


def open_circuit_failure(group, absent: np.ndarray) -> str | None:
    """Why a topology without a control cannot run with the stores ``absent`` (one design's
    row) left out, or None: it runs the circuit without one store, where the compiler found
    that circuit's solution (``open_<j>``)."""
    missing = [s.name for s, gone in zip(group.contract.stores, absent, strict=True) if gone]
    if len(missing) > 1:
        return (f"stores {', '.join(repr(m) for m in missing)} do not exist (strings = 0): a "
                "topology without a control runs with one store left out at most")
    why = group.split["open"].get(missing[0])
    if why is None:
        return None
    where = "" if why["equation"] is None else f" ({group.flat.equations[why['equation']].span})"
    return (f"store '{missing[0]}' does not exist (strings = 0) and the wiring has no solution "
            f"without it: {why['message']}{where}")


def store_exists(group) -> np.ndarray:
    """(designs, stores): which stores exist (strings > 0) in each design."""
    return np.column_stack([np.broadcast_to(np.asarray(group.params[s.var("strings")]) > 0,
                                            (group.n,)) for s in group.contract.stores])


def complete_totals(group, tot: dict, drive: Drive) -> dict:
    """The kernel's totals plus what depends on the drive only (motor energies) and each
    store's SoC swing; shared by every method that fills the kernel's totals."""
    totals = dict(tot)
    dt = np.asarray(drive.dt, dtype=float)[:, None]
    with np.errstate(all="ignore"):  # non-finite totals make the design a numerical failure
        totals["E_em"] = (drive.P_em * dt).sum(axis=0)
        totals["E_shaft"] = (drive.P_shaft * dt).sum(axis=0)
        totals["E_loss_em"] = (drive.P_loss_em * dt).sum(axis=0)
        for st in group.contract.stores:
            totals[f"dSoC_{st.name}"] = totals[f"SoC_{st.name}"] - totals[f"SoC0_{st.name}"]
    return totals


def mark_numerical_failures(reasons: list, totals: dict, drive: Drive, first_bad: list) -> None:
    """A design whose totals are not finite fails as a numerical failure, named at the first
    step where a state of it stopped being finite (``first_bad``: (step, state) or None)."""
    bad = ~np.all(np.isfinite(np.stack(list(totals.values()))), axis=0)
    for d in np.flatnonzero(bad):
        if reasons[d] is not None:
            continue
        if first_bad[d] is None:
            reasons[d] = "numerical failure: a quantity became NaN or infinite during the cycle"
        else:
            k, state = first_bad[d]
            reasons[d] = (f"numerical failure at step {k} (t = {float(drive.t0[k]):.6g} s): "
                          f"{state} is not finite after the step")


def limit_arrays(group, env, constraints, n) -> np.ndarray:
    """min and max of every limited variable per design: shape (constraints, 2, designs)."""
    out = np.empty((len(constraints), 2, n))
    for i, c in enumerate(constraints):
        var = group.flat.variables[c["variable"]]
        for j, (expr, default) in enumerate(((var.min, -np.inf), (var.max, np.inf))):
            out[i, j] = default if expr is None else evaluate(expr, env)
    return out


def limits_reason(k, d, drive, row, group, demand: str) -> str:
    """A topology without a control broke limits: the first step, each limit broken there
    with its value and bounds, and how many steps break limits."""
    constraints = group.split["constraints"]
    broken = []
    for i, c in enumerate(constraints):
        y = row[len(FAIL) + i]
        if np.isnan(y):
            continue  # held at that step
        var = group.flat.variables[c["variable"]]
        lim = limit_arrays(group, group.kernel_params, [c], group.n)[0, :, d]
        value = "has no value (no real root)" if np.isinf(y) else f"= {y:.6g}"
        broken.append(f"{c['variable']} {value}, limits [{lim[0]:.6g}, {lim[1]:.6g}] "
                      f"({var.span})")
    what = "; ".join(broken)
    if any(np.isinf(row[len(FAIL):])):
        what += "".join(_unsolved(group, block) for block in group.split.get("implicit", ()))
    count = int(row[1])
    return (f"limits broken at step {k} (t = {drive.t0[k]:g} s, {demand} = "
            f"{drive.P_em[k, d] / 1e3:.4g} kW): {what}; {count} step"
            f"{'s' if count != 1 else ''} break limits (the topology has no control)")


def _unsolved(group, block: dict) -> str:
    """Where a value has none: the Newton iteration of a loop found no root within its
    limits (compile/implicit)."""
    where = "" if block["equation"] is None else \
        f" ({group.flat.equations[block['equation']].span})"
    return (f"; no solution of {', '.join(block['unknowns'])} within their limits: the "
            f"Newton iteration of the loop did not converge{where}")


def step_reason(k, d, drive, lo, hi, constraints, lo_by, hi_by, control: str,
                demand: str) -> str:
    def need(i, relation, value):
        if i < 0:  # a store that does not exist holds the control where it carries no power
            return f"a single pack fixes {control} = {value / 1e3:.4g} kW"
        return f"the limits of {constraints[i]['variable']} need {control} {relation} " \
               f"{value / 1e3:.4g} kW"

    return (f"no admissible {control} at step {k} (t = {drive.t0[k]:g} s, {demand} = "
            f"{drive.P_em[k, d] / 1e3:.4g} kW): {need(lo_by, '>=', lo)}, "
            f"{need(hi_by, '<=', hi)}")
