"""The inner layer: Pontryagin power split over a drive cycle, for all designs at once.

Every array has one entry per design point (γ × cells of a group); the loop runs over time
steps only. With constant co-states (the paper's λ = 0, or a constant λ on the hp current for
the charge-sustaining variant) PMP reduces to minimising the objective's rate at each step
over the admissible control interval, with the states frozen at the step's start (explicit
Euler). All physics comes from the compiled functions of the group.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hessdsl.compile.power_split import DT, LAM
from hessdsl.model.evaluate import evaluate

# A step is infeasible when the admissible interval is empty by more than this (W), relative
# to the motor power; smaller overlaps are rounding of the inverse functions.
INTERVAL_TOLERANCE = 1e-9
NEWTON_ITERATIONS = 40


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


class Compiled:
    """Calls generated functions with their arguments taken from an environment dict."""

    def __init__(self, group):
        self.fns = group.functions
        self.args = group.split["args"]
        self.outputs = group.split["outputs"]
        self.vehicle_args = group.vehicle["args"]

    def call(self, name: str, env: dict):
        return self.fns[name](*[env[a] for a in self.args[name]])

    def update(self, name: str, env: dict) -> None:
        env.update(zip(self.outputs[name], self.call(name, env), strict=True))


def drive_for(group, intervals, distance_m: float) -> Drive:
    """Motor power of every interval for every design (vehicle mass depends on the design)."""
    car, topo = group.roles["vehicle"], group.roles["topology"]
    env = dict(group.params)
    env[f"{car}.v"] = intervals.v_mean[:, None]
    env[f"{car}.a"] = intervals.accel[:, None]
    env[f"{car}.grade"] = intervals.grade[:, None]
    env[f"{car}.m_cells"] = np.asarray(group.params[f"{topo}.m_cells"])[None, :]
    with np.errstate(all="ignore"):
        outs = group.functions["vehicle"](*[env[a] for a in group.vehicle["args"]])
    shape = (intervals.n, group.n)
    P_em, P_shaft, P_loss = (np.broadcast_to(np.asarray(o, dtype=float), shape) for o in outs)
    return Drive(intervals.dt, intervals.t0, intervals.v_mean, P_em, P_shaft, P_loss,
                 distance_m)


TRACE_NAMES = ("P_em", "P_dc", "P_hp", "P_he", "I_hp", "I_he", "V_hp", "V_he", "SoC_hp",
               "SoC_he", "T_hp", "T_he", "delta_hp", "delta_he", "v")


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
            slack = 1e-12 * np.abs(limit)  # rounding of the parameter arithmetic
            violated = value < limit - slack if which == "min" else value > limit + slack
            for d in np.flatnonzero(np.broadcast_to(violated, (group.n,))):
                if reasons[d] is None:
                    reasons[d] = (f"design constraint: {var.name} = {_fmt(value, d, var)} "
                                  f"{'<' if which == 'min' else '>'} {which} "
                                  f"{_fmt(limit, d, var)} ({var.span})")
    return reasons


def _fmt(arr, d, var) -> str:
    flat = np.asarray(arr, dtype=float).ravel()
    x = float(flat[d] if flat.size > 1 else flat[0])
    if var.unit in ("W", "kW") or (var.dims and dict(var.dims).get("[time]") == -3):
        return f"{x / 1e3:.4g} kW"
    return f"{x:.6g}"


def simulate(group, drive: Drive, objective: str = "energy", lam: np.ndarray | None = None,
             keep_traces: bool = False, on_step=None) -> Simulation:
    """Run the power split over the whole drive for every design of ``group``."""
    with np.errstate(all="ignore"):  # absent packs divide by Np = 0; they are masked out
        return _simulate(group, drive, objective, lam, keep_traces, on_step)


def _simulate(group, drive, objective, lam, keep_traces, on_step) -> Simulation:
    fx = Compiled(group)
    topo = group.roles["topology"]
    n, steps = group.n, len(drive.dt)
    env = dict(group.params)
    P = f"{topo}."
    exists = {b: np.asarray(group.params[f"{P}{b}.Np"]) > 0 for b in ("hp", "he")}
    states = group.split["states"]
    for s in states:
        start = group.flat.variables[s].start
        env[s] = np.broadcast_to(np.asarray(evaluate(start, env), dtype=float), (n,)).copy()
    env[LAM] = np.zeros(n) if lam is None else np.asarray(lam, dtype=float)

    constraints = group.split["constraints"]
    limits = _limit_arrays(group, env, constraints, n)  # (C, 2, n): min and max per constraint
    pack_on = np.stack([exists[_pack_of(c["variable"], P)] if _pack_of(c["variable"], P)
                        else np.ones(n, bool) for c in constraints])
    reasons = design_constraint_failures(group)
    feasible = np.array([r is None for r in reasons])
    control, demand = f"{P}P_dc", f"{P}P_em"
    tot = {k: np.zeros(n) for k in ("E_ec_hp", "E_ec_he", "E_t_hp", "E_t_he", "E_loss_hp",
                                    "E_loss_he", "E_loss_dc", "E_he_abs", "E_em", "E_shaft",
                                    "E_loss_em", "J_rate")}
    peak = {"hp": np.zeros(n), "he": np.zeros(n)}
    soc0 = {}
    traces = {k: np.zeros((steps, n)) for k in TRACE_NAMES} if keep_traces \
        else {}
    rate_fn = "rate_energy" if objective in ("energy", "energy_cs") else f"rate_{objective}"
    fx.update("pre", env)
    for b in ("hp", "he"):
        soc0[b] = np.where(exists[b], env[f"{P}{b}.cell.SoC"], 0.0)
        peak[b] = np.where(exists[b], env[f"{P}{b}.cell.T"], 0.0)

    for k in range(steps):
        dt = float(drive.dt[k])
        env[demand] = drive.P_em[k]
        env[DT] = dt
        fx.update("pre", env)
        lo, hi, lo_by, hi_by = _admissible(fx, env, constraints, limits, pack_on, control)
        # a pack that does not exist carries no power
        only_he = ~exists["hp"]
        only_hp = ~exists["he"]
        lo = np.where(only_he, drive.P_em[k], np.where(only_hp, 0.0, lo))
        hi = np.where(only_he, drive.P_em[k], np.where(only_hp, 0.0, hi))
        empty = lo > hi + INTERVAL_TOLERANCE * (1.0 + np.abs(drive.P_em[k]))
        newly = empty & feasible
        if newly.any():
            for d in np.flatnonzero(newly):
                reasons[d] = _step_reason(k, d, drive, lo[d], hi[d], constraints, lo_by[d],
                                          hi_by[d])
            feasible &= ~empty
        hi = np.fmax(hi, lo)
        u = _choose(fx, env, objective, rate_fn, control, lo, hi)
        env[control] = u
        fx.update("forward", env)
        # bookkeeping (pack level); a missing pack contributes nothing
        for b in ("hp", "he"):
            on = exists[b]
            Ib, Vb, Vocb = (env[f"{P}{b}.I"], env[f"{P}{b}.V"], env[f"{P}{b}.Voc"])
            tot[f"E_ec_{b}"] += np.where(on, Vocb * Ib, 0.0) * dt
            tot[f"E_t_{b}"] += np.where(on, Vb * Ib, 0.0) * dt
            tot[f"E_loss_{b}"] += np.where(on, (Vocb - Vb) * Ib, 0.0) * dt
        tot["E_loss_dc"] += np.where(exists["he"], env[f"{P}dcdc.P_loss"], 0.0) * dt
        tot["E_he_abs"] += np.where(exists["he"], np.abs(env[f"{P}dcdc.P_bat"]), 0.0) * dt
        tot["E_em"] += drive.P_em[k] * dt
        tot["E_shaft"] += drive.P_shaft[k] * dt
        tot["E_loss_em"] += drive.P_loss_em[k] * dt
        if keep_traces:
            _trace(traces, k, env, P, drive, exists)
        for s in states:
            b = "hp" if s.startswith(P + "hp.") else "he"
            env[s] = np.where(exists[b], env[s] + dt * env[f"der({s})"], env[s])
        for b in ("hp", "he"):
            peak[b] = np.where(exists[b], np.fmax(peak[b], env[f"{P}{b}.cell.T"]), 0.0)
        if on_step is not None:
            on_step(k + 1, steps)
    fx.update("pre", env)
    final = {s: env[s] for s in states}
    for b in ("hp", "he"):
        final[f"SoC_{b}"] = np.where(exists[b], env[f"{P}{b}.cell.SoC"], 0.0)
        tot[f"dSoC_{b}"] = np.where(exists[b], final[f"SoC_{b}"] - soc0[b], 0.0)
        tot[f"delta_{b}"] = np.where(exists[b], env[f"{P}{b}.cell.delta"], 0.0)
        tot[f"T_peak_{b}"] = peak[b]
    bad = ~np.all(np.isfinite(np.stack([v for v in tot.values()])), axis=0)
    for d in np.flatnonzero(bad & feasible):
        reasons[d] = "numerical failure: a quantity became NaN or infinite during the cycle"
    feasible &= ~bad
    return Simulation(tot, feasible, reasons, final, traces)


def _choose(fx: Compiled, env: dict, objective: str, rate_fn: str, control: str, lo, hi):
    """Minimiser of the convex rate on [lo, hi], kink at 0 handled side by side."""
    pos_lo, pos_hi = np.fmax(lo, 0.0), hi
    neg_lo, neg_hi = lo, np.fmin(hi, 0.0)
    if objective in ("energy", "energy_cs"):
        cands = [np.clip(c, pos_lo, np.fmax(pos_lo, pos_hi)) for c in
                 fx.call("stationary_pos", env)]
        cands += [np.clip(c, np.fmin(neg_lo, neg_hi), neg_hi) for c in
                  fx.call("stationary_neg", env)]
    else:
        cands = [_newton_side(fx, env, objective, control, pos_lo, pos_hi),
                 _newton_side(fx, env, objective, control, neg_lo, neg_hi)]
    cands += [lo, hi, np.clip(0.0, lo, hi)]
    stack = np.stack([np.where(np.isfinite(c), c, lo) for c in cands])
    stack = np.clip(stack, lo, hi)
    saved = env.get(control)
    env[control] = stack
    rate = np.asarray(fx.call(rate_fn, env)[0], dtype=float)
    env[control] = saved
    rate = np.where(np.isfinite(rate), rate, np.inf)
    best = np.argmin(rate, axis=0)
    return np.take_along_axis(stack, best[None, :], axis=0)[0]


def _newton_side(fx: Compiled, env: dict, objective: str, control: str, a, b):
    """Root of the rate's derivative on [a, b] (convex side): bisection-safeguarded Newton."""
    valid = a <= b
    a = np.where(valid, a, b)
    lo, hi = a.copy(), b.copy()
    x = 0.5 * (lo + hi)
    saved = env.get(control)
    for _ in range(NEWTON_ITERATIONS):
        env[control] = x
        g = np.asarray(fx.call(f"drate_{objective}", env)[0], dtype=float)
        h = np.asarray(fx.call(f"d2rate_{objective}", env)[0], dtype=float)
        lo = np.where(g > 0, lo, x)
        hi = np.where(g > 0, x, hi)
        step = np.where(h > 0, x - g / h, np.nan)
        inside = (step > lo) & (step < hi)
        new = np.where(inside, step, 0.5 * (lo + hi))
        if np.all(np.abs(new - x) <= 1e-9 * (1.0 + np.abs(x))):
            x = new
            break
        x = new
    env[control] = saved
    return x


def _trace(traces, k, env, P, drive, exists):
    def on(b, x):
        return np.where(exists[b], x, 0.0)

    traces["v"][k] = drive.v_mean[k]
    traces["P_em"][k] = drive.P_em[k]
    traces["P_dc"][k] = env[f"{P}P_dc"]
    for b in ("hp", "he"):
        traces[f"P_{b}"][k] = on(b, env[f"{P}{b}.P"])
        traces[f"I_{b}"][k] = on(b, env[f"{P}{b}.I"])
        traces[f"V_{b}"][k] = on(b, env[f"{P}{b}.V"])
        traces[f"SoC_{b}"][k] = on(b, env[f"{P}{b}.cell.SoC"])
        traces[f"T_{b}"][k] = on(b, env[f"{P}{b}.cell.T"])
        traces[f"delta_{b}"][k] = on(b, env[f"{P}{b}.cell.delta"])


def _pack_of(variable: str, prefix: str) -> str | None:
    for b in ("hp", "he"):
        if variable.startswith(f"{prefix}{b}."):
            return b
    return None


def _limit_arrays(group, env, constraints, n) -> np.ndarray:
    out = np.empty((len(constraints), 2, n))
    for i, c in enumerate(constraints):
        var = group.flat.variables[c["variable"]]
        for j, (expr, default) in enumerate(((var.min, -np.inf), (var.max, np.inf))):
            out[i, j] = default if expr is None else evaluate(expr, env)
    return out


def _admissible(fx: Compiled, env: dict, constraints, limits, pack_on, control):
    """Admissible control interval [lo, hi] per design, and which limit sets each end.

    Each limited variable is monotone in the control along the solution branch. Both of
    its bounds are inverted; an inverse the forward model does not reproduce (the bound lies
    beyond the branch, e.g. a current past the maximum-power point) is a bound the branch
    never reaches: that side is open, or closed if the whole branch violates it. The side
    each bound closes follows from the slope of the variable between the two probes."""
    finite = np.isfinite(limits)
    for i, c in enumerate(constraints):
        env[c["bound"]] = np.where(finite[i], limits[i], 0.0)
    ends = np.stack([np.broadcast_to(e, limits.shape[1:]) for e in fx.call("bounds", env)])
    probes = np.where(np.isfinite(ends), ends, 0.0)
    for i, c in enumerate(constraints):
        env[c["control"]] = probes[i]
    x = np.stack([np.broadcast_to(v, limits.shape[1:]) for v in fx.call("values", env)])
    tol = 1e-6 * (1.0 + np.abs(np.where(finite, limits, 0.0)))
    valid = finite & np.isfinite(ends) & (np.abs(x - limits) <= tol)
    slope = np.sign((x[:, 1] - x[:, 0]) * (probes[:, 1] - probes[:, 0]))
    slope = np.where(slope == 0, 1.0, slope)
    up = slope > 0
    lower = np.fmax(np.where(valid[:, 0] & up, ends[:, 0], -np.inf),
                    np.where(valid[:, 1] & ~up, ends[:, 1], -np.inf))
    upper = np.fmin(np.where(valid[:, 0] & ~up, ends[:, 0], np.inf),
                    np.where(valid[:, 1] & up, ends[:, 1], np.inf))
    never = (~valid[:, 0] & finite[:, 0] & (x[:, 0] < limits[:, 0] - tol[:, 0])) | \
            (~valid[:, 1] & finite[:, 1] & (x[:, 1] > limits[:, 1] + tol[:, 1]))
    lower = np.where(never, np.inf, lower)
    lower = np.where(pack_on, lower, -np.inf)
    upper = np.where(pack_on, upper, np.inf)
    lo_by, hi_by = np.argmax(lower, axis=0), np.argmin(upper, axis=0)
    return lower.max(axis=0), upper.min(axis=0), lo_by, hi_by


def _step_reason(k, d, drive, lo, hi, constraints, lo_by, hi_by) -> str:
    def name(i):
        return f"the limits of {constraints[i]['variable']}"

    return (f"no admissible P_dc at step {k} (t = {drive.t0[k]:g} s, P_em = "
            f"{drive.P_em[k, d] / 1e3:.4g} kW): {name(lo_by)} need P_dc >= {lo / 1e3:.4g} kW, "
            f"{name(hi_by)} need P_dc <= {hi / 1e3:.4g} kW")
