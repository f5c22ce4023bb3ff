"""The DP's passes over the grid of hessdsl.solve.dp_model: the grid bounds of every step
(``tube``), the backward pass of the cost-to-go (``backward``), the choice of a control per
grid point (``choose``) and the true forward simulation (``rollout``), one batch at a time
(``solve_batch``). "hp" is the grid store, as in hessdsl.solve.dp.

Per step and grid state, the candidates are a dense set of P_dc in the admissible interval
(the solver's: the same inverses of every limited variable, checked against the forward model,
vectorised), P_dc = 0 (the converter's kink) and the PMP minimiser (λ = 0); then, around the
best of those, the closed-form minimisers of rate + λ·I_hp with λ from the slopes of the
cost-to-go there (exact on a linear piece of the interpolated cost-to-go), and optionally the
controls that land the hp SoC exactly on the neighbouring grid points (its breakpoints). The
chosen control of every grid point is checked against every limited variable with the compiled
``values``; a violation discards it and the next best is taken.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hessdsl.compile.kernel_parts import INTERVAL_TOLERANCE, leaf
from hessdsl.compile.kernel_source import KERNEL_ARRAYS
from hessdsl.solve.dp_model import SNAP, CostToGo, Model, interp
from hessdsl.solve.pmp import (
    Drive,
    Simulation,
    complete_totals,
    design_constraint_failures,
    kernel_arrays,
    mark_numerical_failures,
    simulate,
    step_reason,
)
from hessdsl.solve.sustaining import CS_TOLERANCE

GRID = 201  # grid points of the hp SoC between its limits
CANDIDATES = 25  # dense P_dc candidates per grid point and step


@dataclass
class Options:
    grid: int = GRID
    candidates: int = CANDIDATES
    refine: bool = True  # slope (and landing) candidates around the best dense one
    landing: bool = False  # land exactly on the grid points around the best dense one
    landing_only: bool = False  # candidates: land exactly on every next grid point (tests)


def choose(model: Model, env, lo, hi, nxt: CostToGo, opt: Options, penalty: bool = False):
    """Best control per point (D, M, 1), its cost dt·rate + V_{k+1}, its next hp SoC, and the
    hp SoC after the step at the two ends of [lo, hi] (D, M, 2).

    Candidates outside [lo, hi] are discarded; the chosen control of every point is checked
    against every limited variable with the compiled ``values`` (a violation discards it and
    the next best is taken), and its cost is recomputed with the exact SoC after the step."""
    dt = env["dt"]
    D, G = nxt.V.shape
    M = lo.shape[1]
    if opt.landing_only:
        targets = (nxt.a[:, None] + nxt.h[:, None] * np.arange(G)[None, :])[:, None, :]
        U = np.ascontiguousarray(model.landing(env, np.broadcast_to(targets, (D, M, G))))
        rate, s1, ok = model.check(env, U, lo, hi)
        F = np.where(ok, rate * dt + interp(nxt, s1, penalty), np.inf)
        ends = np.concatenate([lo, hi], axis=-1)
        return (*_pick(U, F, s1), model.soc_after(env, ends))
    # SoC after the step is affine in the hp current: measured at the interval's two ends
    ends = np.concatenate([lo, hi], axis=-1)
    s_end = model.soc_after(env, ends)
    _, I_end = model.rate_current(env, ends)
    with np.errstate(invalid="ignore", divide="ignore"):
        beta = (s_end[..., 1:] - s_end[..., :1]) / (I_end[..., 1:] - I_end[..., :1])
    beta = np.where(np.isfinite(beta), beta, 0.0)

    def cost(U):
        rate, current = model.rate_current(env, U)
        s = s_end[..., :1] + beta * (current - I_end[..., :1])
        keep = model.within(env, U, lo, hi) & np.isfinite(rate) & np.isfinite(s)
        return np.where(keep, rate * dt + interp(nxt, s, penalty), np.inf), s

    t = np.linspace(0.0, 1.0, max(opt.candidates, 2))
    width = hi - lo
    parts = [lo + width * t, np.clip(0.0, lo, hi)] + model.stationary(env, 0.0, lo, hi)
    U = np.concatenate([np.broadcast_to(c, (D, M) + c.shape[2:]) for c in parts], axis=-1)
    F, S = cost(U)
    if opt.refine:
        # around the best: land on the two grid points bracketing its next SoC, and the
        # minimisers of rate + lam·I_hp with lam from the slopes of the cost-to-go there
        i = np.argmin(F, axis=-1)[..., None]
        s = np.take_along_axis(S, i, axis=-1)
        h = nxt.h.reshape(D, 1, 1)
        a = nxt.a.reshape(D, 1, 1)
        hs = np.where(h > 0, h, 1.0)
        j = np.clip(np.floor((np.where(np.isfinite(s), s, a) - a) / hs), 0, G - 2)
        land = model.landing(env, a + h * (j + np.array([0.0, 1.0]))) if opt.landing else None
        V = nxt.filled() if penalty else nxt.ext
        seg = np.clip(j + np.array([-1.0, 0.0, 1.0]), 0, G - 2).astype(np.intp)
        flat = seg.reshape(D, -1)
        with np.errstate(invalid="ignore"):
            slope = ((np.take_along_axis(V, flat + 1, axis=1) -
                      np.take_along_axis(V, flat, axis=1)).reshape(seg.shape) / hs)
            lam = np.where(np.isfinite(slope), slope * beta / dt, np.nan)
        parts = ([land] if opt.landing else []) + model.stationary(env, lam, lo, hi, True)
        if parts:
            U2 = np.concatenate(parts, axis=-1)
            F2, S2 = cost(U2)
            U, F, S = (np.concatenate(x, axis=-1) for x in ((U, U2), (F, F2), (S, S2)))
    F = np.where(np.isnan(F), np.inf, F)
    for _ in range(len(model.constraints) + 2):
        i = np.argmin(F, axis=-1)[..., None]
        u = np.take_along_axis(U, i, axis=-1)
        f = np.take_along_axis(F, i, axis=-1)
        rate, s_true, ok = model.check(env, u, lo, hi)
        bad = ~ok & np.isfinite(f)
        if not bad.any():
            break
        np.put_along_axis(F, i, np.where(bad, np.inf, f), axis=-1)
    f = np.where(np.isfinite(f) & ok, rate * dt + interp(nxt, s_true, penalty), np.inf)
    return u, f, s_true, s_end


def _pick(U, F, S):
    F = np.where(np.isnan(F), np.inf, F)
    i = np.argmin(F, axis=-1)[..., None]
    return (np.take_along_axis(U, i, axis=-1), np.take_along_axis(F, i, axis=-1),
            np.take_along_axis(S, i, axis=-1))


# -- trajectories
def rollout(model: Model, policy: Callable, keep_traces: bool = True, replay: bool = False):
    """Simulate every design from its start states with control = policy(k, env, lo, hi)
    (``replay``: given controls, no admissible interval): each step is the kernel's own step
    routine (``advance_array``: the forward model, the totals, the traces, the explicit Euler
    update). Returns (totals, states (N+1, D) per state, traces, first failure per design)."""
    N, D, kernel = len(model.drive.dt), model.n, model.kernel
    arrays = kernel_arrays(model.group, kernel, model.drive, keep_traces=keep_traces)
    arrays["PEM"] = np.ascontiguousarray(arrays["PEM"])  # one compiled layout for all
    states = arrays["S"]
    traj = {s: np.empty((N + 1, D)) for s in kernel.STATES}
    fail: list = [None] * D
    for j, s in enumerate(kernel.STATES):
        traj[s][0] = states[:, j]
    for k in range(N):
        env = model.env(k, {s: states[:, j].reshape(-1, 1, 1)
                            for j, s in enumerate(kernel.STATES)})
        if replay:
            u = np.asarray(policy(k, env, None, None), dtype=float).reshape(D, 1, 1)
            lo = hi = u
        else:
            lo, hi, lo_by, hi_by = model.interval(env)
            tol = INTERVAL_TOLERANCE * (1.0 + np.abs(env[model.demand]))
            for d in np.flatnonzero((lo > hi + tol).ravel()):
                if fail[d] is None:
                    fail[d] = (k, float(lo.ravel()[d]), float(hi.ravel()[d]),
                               int(lo_by.ravel()[d]), int(hi_by.ravel()[d]))
            hi = np.maximum(hi, lo)
            u = np.asarray(policy(k, env, lo, hi), dtype=float).reshape(D, 1, 1)
        step = [np.ascontiguousarray(np.broadcast_to(x, (D, 1, 1)).reshape(1, D))
                for x in (u, lo, hi)]
        with np.errstate(all="ignore"):
            kernel.advance_array(k, *step, *(arrays[a] for a in KERNEL_ARRAYS))
        for j, s in enumerate(kernel.STATES):
            traj[s][k + 1] = states[:, j]
    tot = {name: arrays["TOT"][:, i] for i, name in enumerate(kernel.TOTALS)}
    tr = {name: arrays["TR"][i] for i, name in enumerate(kernel.TRACES)} if keep_traces else {}
    return tot, traj, tr, fail


def tube(model: Model, aux: dict, soc0: np.ndarray):
    """Grid bounds (N+1, D) per step: the SoC limits, and for charge-sustaining the states
    from which the terminal window |SoC - SoC0| <= CS_TOLERANCE is still reachable with the
    extreme admissible controls (a fixed point per edge and step, on the frozen trajectory).
    Once the window is reachable from the whole range, earlier steps use the whole range:
    the tube only places the grid, feasibility of every grid point is the DP's own."""
    N, D = len(model.drive.dt), model.n
    lim = [np.where(np.isfinite(x), x, d) for x, d in zip(model.soc_lim, (0.0, 1.0), strict=True)]
    a = np.empty((N + 1, D))
    b = np.empty((N + 1, D))
    a[:], b[:] = lim
    if not model.sustaining:
        return a, b
    window = CS_TOLERANCE * (1 - 1e-6)
    a[N] = np.maximum(lim[0], soc0 - window)
    b[N] = np.minimum(lim[1], soc0 + window)
    lo_lim, hi_lim = lim[0][:, None], lim[1][:, None]
    edge = 1e-9 * (hi_lim - lo_lim)
    for k in range(N - 1, -1, -1):
        target = np.stack([a[k + 1], b[k + 1]], axis=1)  # (D, 2): lower and upper edge
        x = target.copy()
        for _ in range(2):
            env = model.env(k, model.states_at(aux, k, x))
            lo, hi, _, _ = model.interval(env)
            s_end = model.soc_after(env, np.concatenate([lo, np.maximum(hi, lo)], axis=-1))
            with np.errstate(all="ignore"):
                reach = np.stack([np.nanmax(s_end[:, 0], axis=-1),
                                  np.nanmin(s_end[:, 1], axis=-1)], axis=1)
            step = np.where(np.isfinite(reach), target - reach, 0.0)
            x = np.clip(x + step, lo_lim, hi_lim)
            if np.all(np.abs(step) <= 1e-12):
                break
        a[k] = np.maximum(x[:, 0] + edge[:, 0], lim[0])
        b[k] = np.minimum(x[:, 1] - edge[:, 0], lim[1])
        if np.all(a[k] <= lim[0]) and np.all(b[k] >= lim[1]):
            break  # a[:k], b[:k] stay at the limits
    return a, b


def backward(model: Model, aux: dict, a: np.ndarray, b: np.ndarray, opt: Options,
             on_step: Callable[[int], None] | None = None):
    """Cost-to-go V (N+1, D, G) on the grids [a_k, b_k] (terminal cost 0 on the last grid),
    and the feasible range [lo_k, hi_k] (N+1, D) of every step.

    A grid point is feasible if it has an admissible control whose next state is feasible.
    Between the outermost feasible grid point and the next (infeasible) one, the edge is where
    the margin that fails there crosses zero, linearly between the two: the width of the
    admissible interval, or the reach of the extreme controls into the next feasible range."""
    N, D, G = len(model.drive.dt), model.n, opt.grid
    t = np.linspace(0.0, 1.0, G)
    V = np.empty((N + 1, D, G))
    V[N] = np.where((b[N] >= a[N])[:, None], 0.0, np.inf)
    flo, fhi = np.empty((N + 1, D)), np.empty((N + 1, D))
    flo[N], fhi[N] = a[N], b[N]
    rows = np.arange(D)
    for k in range(N - 1, -1, -1):
        nodes = a[k][:, None] + (b[k] - a[k])[:, None] * t[None, :]
        env = model.env(k, model.states_at(aux, k, nodes))
        lo, hi, _, _ = model.interval(env)
        nxt = CostToGo(V[k + 1], a[k + 1], b[k + 1], flo[k + 1], fhi[k + 1])
        _, f, _, s_end = choose(model, env, lo, np.maximum(hi, lo), nxt, opt)
        V[k] = np.where((b[k] >= a[k])[:, None], f[..., 0], np.inf)
        # margins of every grid point (>= 0 where it holds): (D, G) each
        with np.errstate(invalid="ignore"):
            margins = np.stack([(hi - lo)[..., 0],
                                nxt.hi[:, None] - np.fmin(s_end[..., 0], s_end[..., 1]),
                                np.fmax(s_end[..., 0], s_end[..., 1]) - nxt.lo[:, None]])
        fin = np.isfinite(V[k])
        any_ = fin.any(axis=1)
        first = np.where(any_, np.argmax(fin, axis=1), 0)
        last = np.where(any_, G - 1 - np.argmax(fin[:, ::-1], axis=1), G - 1)
        h = (b[k] - a[k]) / (G - 1)
        flo[k] = np.where(any_, nodes[rows, first], np.inf)
        fhi[k] = np.where(any_, nodes[rows, last], -np.inf)
        for edge, out, sign in ((last, last + 1, 1.0), (first, first - 1, -1.0)):
            has = any_ & (out >= 0) & (out < G)
            o = np.clip(out, 0, G - 1)
            m_in = margins[:, rows, edge]  # (conditions, D)
            m_out = margins[:, rows, o]
            with np.errstate(invalid="ignore", divide="ignore"):
                frac = np.where((m_out < 0) & (m_in >= 0), m_in / (m_in - m_out), np.inf)
            frac = np.min(np.where(np.isfinite(frac), frac, np.inf), axis=0)
            # the edge stays clear of the infeasible grid point (beyond the snapping slack)
            frac = np.where(np.isfinite(frac), np.clip(frac, 0.0, 1.0 - 100 * SNAP), 0.0)
            x = nodes[rows, edge] + sign * frac * h
            if sign > 0:
                fhi[k] = np.where(has, x, fhi[k])
            else:
                flo[k] = np.where(has, x, flo[k])
        if on_step is not None:
            on_step(k)
    return V, flo, fhi


@dataclass
class Solution:
    """One DP solve of a batch: the true-simulation totals and the DP tables."""

    sim: Simulation
    V: np.ndarray  # (N+1, D, G) cost-to-go, J
    a: np.ndarray  # (N+1, D) grid bounds
    b: np.ndarray
    lo: np.ndarray  # (N+1, D) feasible range of the hp SoC
    hi: np.ndarray
    aux: dict  # the frozen PMP λ = 0 trajectory (N+1, D) per state
    value0: np.ndarray  # (D,) cost-to-go at the initial state, J


def solve_batch(group, drive: Drive, objective, opt: Options | None = None,
                keep_traces: bool = False, aux_controls: np.ndarray | None = None) -> Solution:
    """DP power split of every design of ``group`` (both packs present). The states other than
    the hp SoC follow the replay of ``aux_controls`` (N, D) (default: the PMP λ = 0 controls)."""
    opt = opt or Options()
    model = Model(group, drive, objective)
    N, D = len(drive.dt), group.n
    pmp = simulate(group, drive, model.objective, keep_traces=True)
    controls = pmp.traces[leaf(model.control)] if aux_controls is None else aux_controls
    _, aux, _, _ = rollout(model, lambda k, env, lo, hi: controls[k], keep_traces=False,
                           replay=True)
    soc0 = np.ravel(model.env(0, model.states_at(aux, 0))[model.soc_name])
    a, b = tube(model, aux, soc0)
    V, flo, fhi = backward(model, aux, a, b, opt)
    value0 = interp(CostToGo(V[0], a[0], b[0], flo[0], fhi[0]), soc0.reshape(D, 1, 1))[:, 0, 0]

    def policy(k, env, lo, hi):
        nxt = CostToGo(V[k + 1], a[k + 1], b[k + 1], flo[k + 1], fhi[k + 1])
        return choose(model, env, lo, hi, nxt, opt, penalty=True)[0]

    tot, traj, tr, fail = rollout(model, policy, keep_traces)
    totals = complete_totals(group, tot, drive)
    swing = f"dSoC_{model.held.name}"
    reasons = design_constraint_failures(group)
    design_failures = np.array([r is not None for r in reasons])
    for d in range(D):
        if reasons[d] is None and not pmp.feasible[d]:
            reasons[d] = f"the DP needs a feasible PMP lambda = 0 trajectory: {pmp.reasons[d]}"
        if reasons[d] is None and fail[d] is not None:
            reasons[d] = step_reason(fail[d][0], d, drive, fail[d][1], fail[d][2],
                                      model.constraints, fail[d][3], fail[d][4],
                                      leaf(model.control), leaf(model.demand))
        if reasons[d] is None and not np.isfinite(value0[d]):
            reasons[d] = ("charge-sustaining is out of reach for the DP: no admissible path "
                          f"ends at the initial {model.held.name} SoC"
                          if model.sustaining else "the DP found no admissible path")
        if reasons[d] is None and model.sustaining and \
                abs(totals[swing][d]) > CS_TOLERANCE:
            reasons[d] = (f"the DP trajectory ends at {swing} = {totals[swing][d]:.3g} "
                          f"(|{swing}| > {CS_TOLERANCE})")
    first_bad: list = [None] * D
    for s in model.states:  # the first step after which a state is not finite
        bad = ~np.isfinite(traj[s][1:])
        for d in np.flatnonzero(bad.any(axis=0)):
            k = int(np.argmax(bad[:, d]))
            if first_bad[d] is None or k < first_bad[d][0]:
                first_bad[d] = (k, s)
    mark_numerical_failures(reasons, totals, drive, first_bad)
    feasible = np.array([r is None for r in reasons])
    final = {s: traj[s][-1] for s in model.states}
    if keep_traces:
        tr["v"] = np.broadcast_to(drive.v_mean[:, None], (N, D))
        tr[leaf(model.demand)] = drive.P_em
    sim = Simulation(totals, feasible, reasons, final, tr)
    sim.design_failures = design_failures  # what Study._point reads (sizing held or not)
    return Solution(sim, V, a, b, flo, fhi, aux, value0)
