"""Deterministic dynamic programming over one store's SoC: a global reference for PMP.

The grid store is the one the objective holds (its terminal constraint; else the store of
``sustained = true``, else the topology's first); "hp" below stands for it, as in the paper's
topology. The power split of each design is solved backward in time on a grid of its state of
charge (``grid`` points between its limits), with linear interpolation of the cost-to-go, all
grid points and control candidates of a step evaluated at once over numpy arrays. All physics
comes from the functions compiled from the .hess models (``group.functions``: pre, bounds,
values, stationary_*, rate_energy, forward); nothing of the cell or the vehicle is written here.

Approximation (documented in docs/optimality.md): the DP state is the hp pack's SoC only. The
other states (he SoC, both temperatures, both degradations) are frozen, for the cost-to-go, to
the PMP λ = 0 trajectory of the same design. The final forward pass is a true simulation: every
state evolves with the forward model from the controls the DP picks, the admissible set is
re-evaluated at the true state, and each step is the PMP kernel's own generated step
(``advance_array``: the forward model, the totals, the state update), not a copy of it.

Per step and grid state, the candidates are a dense set of P_dc in the admissible interval
(the solver's: the same inverses of every limited variable, checked against the forward model,
vectorised), P_dc = 0 (the converter's kink) and the PMP minimiser (λ = 0); then, around the
best of those, the closed-form minimisers of rate + λ·I_hp with λ from the slopes of the
cost-to-go there (exact on a linear piece of the interpolated cost-to-go), and optionally the
controls that land the hp SoC exactly on the neighbouring grid points (its breakpoints). The
chosen control of every grid point is checked against every limited variable with the compiled
``values``; a violation discards it and the next best is taken.

Objectives: any whose compiled rate carries a co-state on the grid store (the library's
``energy`` through ``energy_cs``, which has the same rate; every objective a study writes):
free end, or charge-sustaining where the objective holds the store (the hp pack ends within
CS_TOLERANCE of its initial SoC). For the charge-sustaining case the grid of
each step spans the states from which that terminal window is still reachable (computed
backward from the window with the extreme admissible controls), so the terminal constraint is
exact. Grid points with no admissible path are +inf; the edge of the feasible range inside the
cell next to them is estimated from the margins that fail there, and the cost-to-go is
extrapolated up to it (linear interpolation towards an infeasible point would otherwise make
its neighbour infeasible one step earlier, and the infeasible set creep over the grid).
"""

from __future__ import annotations

import time
from collections import ChainMap
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hessdsl.compile.contract import declaration_span
from hessdsl.compile.kernel_parts import (
    INTERVAL_TOLERANCE,
    leaf,
    parameter_names,
)
from hessdsl.compile.kernel_source import KERNEL_ARRAYS, kernel_source
from hessdsl.compile.names import LAM
from hessdsl.compile.objective_cache import with_objective
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.model.evaluate import evaluate
from hessdsl.results.store import KWH, Results
from hessdsl.solve.designs import Progress, subset
from hessdsl.solve.kernel import load_kernel
from hessdsl.solve.pmp import (
    Drive,
    Simulation,
    compiled_objective,
    complete_totals,
    design_constraint_failures,
    kernel_arrays,
    limit_arrays,
    mark_numerical_failures,
    simulate,
    step_reason,
    store_exists,
)
from hessdsl.solve.sustaining import CS_TOLERANCE

if TYPE_CHECKING:  # the Study calls solve_dp for method "dp": only its type is needed here
    from hessdsl.solve.study import Study

GRID = 201  # grid points of the hp SoC between its limits
CANDIDATES = 25  # dense P_dc candidates per grid point and step
LIMIT_TOLERANCE = 1e-7  # relative slack of a candidate on a limit (rounding of the inverse)
SNAP = 1e-7  # a next state within SNAP grid cells of a grid point is on it
PENALTY = 1e12  # J per unit SoC outside the feasible tube (forward pass only)
MAX_DESIGNS = 16  # designs solved together (memory: steps x designs x grid values)


class _Next:
    """The cost-to-go of step k+1: values V (D, G) on the grid [a, b] (D,), feasible on
    [lo, hi] (D,) (default: the finite grid points). Between the last feasible grid point and
    the feasibility edge inside the next cell, V is extrapolated linearly (``ext``)."""

    def __init__(self, V, a, b, lo=None, hi=None):
        self.V, self.a, self.b = V, a, b
        D, G = V.shape
        self.h = (b - a) / (G - 1)
        fin = np.isfinite(V)
        any_ = fin.any(axis=1)
        first = np.where(any_, np.argmax(fin, axis=1), 0)
        last = np.where(any_, G - 1 - np.argmax(fin[:, ::-1], axis=1), -1)
        self.first, self.last = first, last
        self.lo = np.where(any_, a + self.h * first, np.inf) if lo is None else lo
        self.hi = np.where(any_, a + self.h * last, -np.inf) if hi is None else hi
        ext = V.copy()
        rows = np.arange(D)
        for edge, inner, out in ((last, last - 1, last + 1), (first, first + 1, first - 1)):
            ok = any_ & (out >= 0) & (out < G)
            e, i, o = edge[ok], inner[ok], out[ok]
            r = rows[ok]
            ve = V[r, e]
            vi = np.where((i >= 0) & (i < G), V[r, np.clip(i, 0, G - 1)], np.nan)
            ext[r, o] = np.where(np.isfinite(vi), 2 * ve - vi, ve)
        self.ext = ext

    def filled(self) -> np.ndarray:
        if not hasattr(self, "_filled"):
            self._filled = _fill(self.ext, self.a, self.b)
        return self._filled


class Model:
    """The compiled functions of a batch of designs (both packs present), over numpy arrays.

    Arrays of one step have the shape (designs, points, candidates): per-design parameters are
    (D, 1, 1), the state of each point (D, M, 1), controls (D, M, C)."""

    def __init__(self, group, drive: Drive, objective):
        self.objective = objective = compiled_objective(group, objective)
        self.drive = drive
        contract = self.contract = group.contract
        if not contract.controls:
            raise HessError(Diagnostic(group.flat.span or Span(group.flat.name),
                                       f"dynamic programming needs a control: {contract.cls} "
                                       "has none (hess run simulates it)"))
        self.control, self.demand = contract.controls[0], contract.demand
        self.held = grid_store(group, objective)
        self.soc_name = self.held.var("SoC")
        where = group.flat.variables[self.soc_name].span
        self.rate = co_state_rate(group.split, objective, self.held, where)
        self.group = group = with_objective(group, self.rate)  # the functions it runs on
        self.fn = group.functions
        self.args = group.split["args"]
        self.outs = group.split["outputs"]
        self.sustaining = bool(objective.stores(contract, group.params))
        self.states = list(group.split["states"])
        self.ders = group.split["derivatives"]
        self.constraints = group.split["constraints"]
        self.n = group.n
        env = dict(group.params)
        names = [p for p in parameter_names(group.split, self.states)
                 if p not in (self.control, self.demand)]
        self.params = {}
        with np.errstate(all="ignore"):
            for name in names:
                v = np.asarray(env[name], dtype=float)
                self.params[name] = v.reshape(-1, 1, 1) if v.ndim else float(v)
            self.start = {s: np.broadcast_to(np.asarray(
                evaluate(group.flat.variables[s].start, env), dtype=float), (self.n,)).copy()
                for s in self.states}
        self.lim = limit_arrays(group, env, self.constraints, self.n)  # (limits, 2, D)
        self.kernel = load_kernel(kernel_source(group.split, contract,
                                                group.objectives[self.rate]))
        exists = store_exists(group)
        self.exists = {st.name: exists[:, j] for j, st in enumerate(contract.stores)}
        self.on = [c["store"] for c in self.constraints]
        start = self.env(0, {s: v.reshape(-1, 1, 1) for s, v in self.start.items()})
        # the store's SoC limit: the after-step limit of its own that is its SoC
        soc = [i for i, c in enumerate(self.constraints)
               if c["after_step"] and c["store"] == self.held.name
               and np.array_equal(np.asarray(start[c["variable"]]),
                                  np.asarray(start[self.soc_name]))]
        if len(soc) != 1:
            raise HessError(Diagnostic(where, "dynamic programming needs a min/max limit on "
                                              f"the SoC of store '{self.held.name}'"))
        self.i_soc = soc[0]
        self.soc_lim = (self.lim[self.i_soc, 0], self.lim[self.i_soc, 1])
        charge = [s for s in self.held.states if self._moves_soc(start, s)]
        if len(charge) != 1:
            raise HessError(Diagnostic(where, "dynamic programming needs one state of store "
                                              f"'{self.held.name}' that sets its SoC, found "
                                              f"{charge}"))
        self.charge = charge[0]
        self._affine = None  # hp SoC -> charge state, per design

    def _moves_soc(self, env, state: str) -> bool:
        """Does the grid store's SoC (in ``pre``) change with ``state``?"""
        moved = dict(env)
        moved[state] = np.asarray(env[state]) * 1.01 + 1.0
        moved.update(self.call("pre", ChainMap(moved, self.params)))
        return not np.allclose(np.asarray(moved[self.soc_name]), np.asarray(env[self.soc_name]))

    # -- calls of the generated functions
    def call(self, fname: str, env, **subs) -> dict[str, np.ndarray]:
        with np.errstate(all="ignore"):
            out = self.fn[fname](*[subs[a] if a in subs else env[a]
                                   for a in self.args[fname]])
        return dict(zip(self.outs[fname], out, strict=True))

    def env(self, k: int, states: dict[str, np.ndarray]) -> ChainMap:
        """Everything of step k at the given states: parameters, inputs, the pre outputs."""
        step = {self.demand: self.drive.P_em[k].reshape(-1, 1, 1), "dt": float(self.drive.dt[k]),
                LAM: 0.0}
        step.update(states)
        env = ChainMap(step, self.params)
        step.update(self.call("pre", env))
        return env

    def states_at(self, aux: dict[str, np.ndarray], k: int, soc: np.ndarray | None = None):
        """States of step k: the frozen trajectory ``aux`` (N+1, D), the hp SoC replaced by
        ``soc`` (D, M) if given."""
        st = {s: aux[s][k].reshape(-1, 1, 1) for s in self.states}
        if soc is not None:
            st[self.charge] = self.charge_for(soc, st)[..., None]
        return st

    def charge_for(self, soc: np.ndarray, states: dict) -> np.ndarray:
        """The hp charge state at which pre's hp SoC is ``soc`` (D, M): the inverse of an
        affine map fitted once and checked at every use (secant iterations otherwise)."""
        name = self.soc_name

        def soc_of(x):
            st = dict(states)
            st[self.charge] = x[..., None]
            env = ChainMap(st, self.params)
            return self.call("pre", env)[name][..., 0]

        if self._affine is None:
            x0 = self.start[self.charge][:, None]
            x1 = x0 * 1.5 + 1.0
            s0, s1 = soc_of(x0), soc_of(x1)
            slope = (s1 - s0) / (x1 - x0)
            self._affine = (x0, s0, slope)
        x0, s0, slope = self._affine
        x = x0 + (soc - s0) / slope
        for _ in range(8):
            err = soc_of(x) - soc
            if np.all(np.abs(err) <= 1e-13):
                return x
            x = x - err / slope
        if np.any(np.abs(soc_of(x) - soc) > 1e-9):
            raise HessError(Diagnostic(self.group.flat.variables[name].span,
                                       f"dynamic programming: the SoC of store "
                                       f"'{self.held.name}' is not invertible in its charge "
                                       "state"))
        return x

    # -- the admissible interval: the kernel's own compiled rule, over the grid
    def interval(self, env) -> tuple[np.ndarray, ...]:
        """[lo, hi] of P_dc and the limits that set them (-1: none), shape (D, M, 1), by the
        kernel's ``admissible`` at every point of the grid."""
        names = self.kernel.INTERVAL_INPUTS
        shape = np.broadcast_shapes((self.n, 1, 1), *[np.shape(env[a]) for a in names])
        size = int(np.prod(shape))
        inputs = np.empty((len(names), size))
        for k, a in enumerate(names):
            inputs[k] = np.broadcast_to(np.asarray(env[a], dtype=float), shape).ravel()
        per_design = (len(self.constraints), self.n) + (1,) * (len(shape) - 1)
        lim = np.broadcast_to(self.lim.reshape(len(self.constraints), 2, *per_design[1:]),
                              (len(self.constraints), 2, *shape))
        on = np.broadcast_to(np.stack([self.exists[o] if o else np.ones(self.n, dtype=bool)
                                       for o in self.on]).reshape(per_design),
                             (len(self.constraints), *shape))
        with np.errstate(all="ignore"):
            out = self.kernel.admissible_array(
                inputs, np.ascontiguousarray(lim.reshape(len(self.constraints), 2, size)),
                np.ascontiguousarray(on.reshape(len(self.constraints), size)))
        return tuple(x.reshape(shape) for x in out)

    # -- candidates
    def check(self, env, u: np.ndarray, lo=None, hi=None):
        """Every limited variable at controls u (compiled ``values``): the stage rate (W), the
        hp SoC after the step, and whether u is admissible (within [lo, hi] if given)."""
        vals = self.call("values", env, **{c["control"]: u for c in self.constraints})
        ok = np.isfinite(u)
        for i, y in enumerate(vals.values()):
            b0, b1 = (self.lim[i, j].reshape(-1, 1, 1) for j in (0, 1))
            slack0 = LIMIT_TOLERANCE * (1.0 + np.where(np.isfinite(b0), np.abs(b0), 0.0))
            slack1 = LIMIT_TOLERANCE * (1.0 + np.where(np.isfinite(b1), np.abs(b1), 0.0))
            with np.errstate(invalid="ignore"):
                inside = (y >= b0 - slack0) & (y <= b1 + slack1)
            if self.on[i]:
                inside |= ~self.exists[self.on[i]].reshape(-1, 1, 1)
            ok &= inside
        if lo is not None:
            ok &= self.within(env, u, lo, hi)
        rate = self.call(f"rate_{self.rate}", env, **{self.control: u, LAM: 0.0})["value"]
        s_next = np.asarray(vals[self.outs["values"][self.i_soc]], dtype=float)
        ok &= np.isfinite(rate) & np.isfinite(s_next)
        return np.where(ok, rate, np.inf), s_next, ok

    def within(self, env, u, lo, hi):
        tol = INTERVAL_TOLERANCE * (1.0 + np.abs(env[self.demand]))
        return (u >= lo - tol) & (u <= hi + tol)

    def soc_after(self, env, u: np.ndarray) -> np.ndarray:
        vals = self.call("values", env, **{c["control"]: u for c in self.constraints})
        return np.asarray(vals[self.outs["values"][self.i_soc]], dtype=float)

    def rate_current(self, env, u: np.ndarray):
        """Energy rate P_ec and hp pack current at controls u, from ``rate_energy`` alone: the
        compiled rate is P_ec + lam·I_hp (the charge-sustaining co-state term)."""
        fn, args = self.fn[f"rate_{self.rate}"], self.args[f"rate_{self.rate}"]
        with np.errstate(all="ignore"):
            r0 = fn(*[u if a == self.control else 0.0 if a == LAM else env[a]
                      for a in args])[0]
            r1 = fn(*[u if a == self.control else 1.0 if a == LAM else env[a]
                      for a in args])[0]
        return r0, r1 - r0

    def stationary(self, env, lam, lo, hi, only_lam: bool = False) -> list[np.ndarray]:
        """The closed-form minimisers of rate + lam·I_hp on each side of the kink, clipped
        (``only_lam``: only the roots that depend on lam, the others are already candidates)."""
        pos_lo = np.maximum(lo, 0.0)
        pos_hi = np.maximum(pos_lo, hi)
        neg_hi = np.minimum(hi, 0.0)
        neg_lo = np.minimum(lo, neg_hi)
        out = []
        if self.rate not in self.group.split["closed_form"]:
            return out  # no closed form: the dense candidates (and landings) alone
        for side, a, b in (("pos", pos_lo, pos_hi), ("neg", neg_lo, neg_hi)):
            roots = self.call(f"stationary_{self.rate}_{side}", env, **{LAM: lam})
            for name, x in roots.items():
                if only_lam and name not in self._lam_roots(env, side):
                    continue
                x = np.asarray(x, dtype=float)
                out.append(np.where(np.isfinite(x), np.clip(x, a, b), lo))
        return out

    def _lam_roots(self, env, side: str) -> set[str]:
        """Names of the stationary roots that change with lam (found once, at this step)."""
        key = f"_lam_{side}"
        if not hasattr(self, key):
            r0 = self.call(f"stationary_{self.rate}_{side}", env, **{LAM: 0.0})
            r1 = self.call(f"stationary_{self.rate}_{side}", env, **{LAM: 1.0})
            setattr(self, key, {k for k in r0 if not np.array_equal(
                np.asarray(r0[k]), np.asarray(r1[k]), equal_nan=True)})
        return getattr(self, key)

    def landing(self, env, target: np.ndarray) -> np.ndarray:
        """Controls that put the hp SoC exactly at ``target`` after the step (the compiled
        inverse of the SoC limit); NaN where there is none."""
        c = self.constraints[self.i_soc]
        subs = {k["bound"]: 0.0 for k in self.constraints}
        subs[c["bound"]] = target
        out = np.asarray(self.call("bounds", env, **subs)[c["control"]], dtype=float)
        return np.broadcast_to(out, np.broadcast_shapes(out.shape, target.shape))


BIG = 1e300  # an infeasible grid point inside the interpolation (anything above 1e200 is +inf)


def interp(nxt: _Next, s: np.ndarray, penalty: bool = False) -> np.ndarray:
    """Cost-to-go at hp SoC s (D, M, C): linear between grid points (extrapolated from the
    feasible side up to the feasibility edge), +inf outside the feasible range; with
    ``penalty`` (forward pass), finite everywhere: PENALTY per unit SoC outside that range."""
    a = nxt.a
    D, G = nxt.V.shape
    sh = (D,) + (1,) * (s.ndim - 1)
    h = nxt.h
    pos = (s - a.reshape(sh)) / np.where(h > 0, h, 1.0).reshape(sh)
    near = np.rint(pos)
    pos = np.where(np.abs(pos - near) <= SNAP, near, pos)
    work = nxt.filled() if penalty else np.where(np.isfinite(nxt.ext), nxt.ext, BIG)
    posc = np.clip(np.nan_to_num(pos, nan=0.0), 0.0, G - 1.0)
    j = np.minimum(posc.astype(np.intp), G - 2)
    w = posc - j
    flat = work.ravel()
    at = j + (np.arange(D) * G).reshape(sh)
    val = (1.0 - w) * flat[at] + w * flat[at + 1]
    slack = (SNAP * np.where(h > 0, h, 0.0) + 1e-15).reshape(sh)
    lo, hi = nxt.lo.reshape(sh), nxt.hi.reshape(sh)
    if penalty:
        dist = np.maximum(lo - slack - s, 0.0) + np.maximum(s - hi - slack, 0.0)
        return np.where(np.isfinite(s), val + PENALTY * np.nan_to_num(dist, posinf=1.0), np.inf)
    out = (s < lo - slack) | (s > hi + slack) | ~np.isfinite(pos) | (val > 1e200)
    return np.where(out, np.inf, val)


def _fill(V, a, b):
    """Infeasible grid points get the nearest feasible value plus PENALTY per unit SoC."""
    D, G = V.shape
    fin = np.isfinite(V)
    if fin.all():
        return V
    idx = np.arange(G)
    h = (b - a) / (G - 1)
    left = np.maximum.accumulate(np.where(fin, idx, -1), axis=1)
    right = np.minimum.accumulate(np.where(fin, idx, G)[:, ::-1], axis=1)[:, ::-1]
    out = V.copy()
    for d in range(D):
        if not fin[d].any():
            out[d] = PENALTY * np.abs(idx - (G - 1) / 2) * h[d]
            continue
        dl = np.where(left[d] >= 0, idx - left[d], 10 * G)
        dr = np.where(right[d] < G, right[d] - idx, 10 * G)
        src = np.clip(np.where(dl <= dr, left[d], right[d]), 0, G - 1)
        out[d] = V[d, src] + PENALTY * np.abs(idx - src) * h[d]
    return out


@dataclass
class Options:
    grid: int = GRID
    candidates: int = CANDIDATES
    refine: bool = True  # slope (and landing) candidates around the best dense one
    landing: bool = False  # land exactly on the grid points around the best dense one
    landing_only: bool = False  # candidates: land exactly on every next grid point (tests)


def choose(model: Model, env, lo, hi, nxt: _Next, opt: Options, penalty: bool = False):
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
        nxt = _Next(V[k + 1], a[k + 1], b[k + 1], flo[k + 1], fhi[k + 1])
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
    value0 = interp(_Next(V[0], a[0], b[0], flo[0], fhi[0]), soc0.reshape(D, 1, 1))[:, 0, 0]

    def policy(k, env, lo, hi):
        nxt = _Next(V[k + 1], a[k + 1], b[k + 1], flo[k + 1], fhi[k + 1])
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


def _single_pack(group, drive: Drive, objective, keep_traces: bool) -> Simulation:
    """A single store fixes the control at every step: the DP has nothing to choose, PMP is
    exact."""
    objective = compiled_objective(group, objective)
    sim = simulate(group, drive, objective, keep_traces=keep_traces)
    if objective.stores(group.contract, group.params):
        held = grid_store(group, objective)
        exists = store_exists(group)
        alone = exists[:, group.contract.stores.index(held)] & ~np.all(exists, axis=1)
        swing = sim.totals[f"dSoC_{held.name}"]
        for d in range(group.n):
            if sim.feasible[d] and alone[d] and abs(swing[d]) > CS_TOLERANCE:
                sim.reasons[d] = (f"charge-sustaining is impossible with the {held.name} "
                                  "pack alone")
                sim.feasible[d] = False
    return sim


def grid_store(group, objective):
    """The store whose SoC the DP grids: the one the objective holds, else the sustained
    one, else the topology's first."""
    held = objective.stores(group.contract, group.params) or \
        group.contract.sustained(group.params)
    return held[0] if held else group.contract.stores[0]


def co_state_rate(split: dict, objective, store, where) -> str:
    """The compiled objective the DP runs on: ``objective`` itself where its rate carries a
    co-state on the grid store, else a declared one with the same rate that does (the
    co-state term gives the store's current)."""
    if split["co_states"][objective.key] == [store.name]:
        return objective.key
    same = [k for k in split["objectives"] if split["co_states"][k] == [store.name]
            and split["rates"][k] == split["rates"][objective.key]]
    if not same:
        raise HessError(Diagnostic(where, f"dynamic programming solves an objective whose "
                                          f"rate has a co-state on store '{store.name}': "
                                          f"'{objective}' has none",
                                   ("write the objective in the study (objective EXPR;), "
                                    "or declare it with sustained = true",)))
    return same[0]


def refuse_several_controls(study: Study, group) -> None:
    """The DP grids one store's SoC and searches one control per step; with two controls it
    would grid a SoC per sustained store and search a 2-D control set at every grid point
    (G² states × C² candidates × steps: 201² × 25² × 9000 for the paper's cycle), beyond what
    it can hold, so such a topology is refused at its declaration, not solved in part."""
    contract = group.contract
    if len(contract.controls) < 2:
        return
    node = study.compiled.study.entry.node
    found = ", ".join(leaf(c) for c in contract.controls)
    raise HessError(Diagnostic(
        declaration_span(node, contract.topology, node.span),
        f"dynamic programming handles one control: topology '{contract.topology}' "
        f"({contract.cls}) has {len(contract.controls)} ({found})",
        ("a DP over two controls and the SoC of every sustained store would need "
         f"{GRID}² grid states × {CANDIDATES}² candidates per step, too large to hold",
         "solve it by PMP: hess run without --method dp")))


def solve_dp(study: Study, gammas: list[float] | None = None, objective=None,
             grid: int = GRID, candidates: int = CANDIDATES, keep_traces: bool = False,
             on_progress: Callable[[Progress], None] | None = None,
             designs: list[tuple[int, int]] | None = None) -> Results:
    """Solve the study's power split by dynamic programming over the hp pack's SoC.

    ``gammas`` selects the design points whose γ is in the list (None: every point of the
    study); ``designs`` instead selects points by (group, index), as a PMP run's points name
    them (``Point.group``, ``Point.index``). ``objective``: an Objective or a name (None:
    the study's), free end or charge-sustaining (see co_state_rate); ``grid`` points of the
    hp SoC between its limits,
    ``candidates`` dense P_dc candidates per grid point and step. Returns the same
    Results/Point objects as ``study.run`` (every metric from a true simulation of the DP's
    controls); ``extra["dp_value_kWh"]`` is the DP's own cost-to-go at the start, whose gap to
    J_E measures the interpolation error."""
    objective = study.compiled.objective_named(objective)
    where = study.compiled.study.objective_span or study.compiled.study.entry.node.span
    for g in study.compiled.groups:  # before any work: what the DP cannot solve
        refuse_several_controls(study, g)
        if g.contract.controls:
            co_state_rate(g.split, objective, grid_store(g, objective), where)
    if grid < 2 or candidates < 2:
        raise HessError(Diagnostic(study.compiled.study.entry.node.span,
                                   "dynamic programming needs grid >= 2 and candidates >= 2"))
    opt = Options(grid=grid, candidates=candidates)
    groups = study.compiled.groups
    results = study.new_results(objective)
    results.method = "dp"
    t0 = time.perf_counter()
    points = []
    total = done = 0
    plan = []
    for b in study.batches(objective):
        batch, members = b.group, b.members
        topo = batch.roles["topology"]
        g = np.asarray(batch.params[f"{topo}.gamma"], dtype=float)
        g = np.broadcast_to(g, (batch.n,))
        if designs is not None:
            wanted = {(int(gi), int(d)) for gi, d in designs}
            idx = np.array([m for m, (gi, d) in enumerate(members.tolist()) if (gi, d) in wanted],
                           dtype=int)
        elif gammas is None:
            idx = np.arange(batch.n)
        else:
            idx = np.flatnonzero([any(abs(x - y) <= 1e-9 for y in gammas) for x in g])
        plan.append((batch, members, idx, b.cycle))
        total += len(idx)
    if designs is None and gammas is not None and total == 0:
        have = sorted({float(x) for b, *_ in plan
                       for x in np.atleast_1d(b.params[f"{b.roles['topology']}.gamma"])})
        raise HessError(Diagnostic(study.compiled.study.entry.node.span,
                                   f"no design point has gamma in {gammas}",
                                   (f"the study's gammas: {have[:12]}"
                                    f"{' ...' if len(have) > 12 else ''}; load the study with "
                                    "gamma=[...] to solve others",)))
    for batch, members, idx, c in plan:
        if len(idx) == 0:
            continue
        both = np.all(store_exists(batch), axis=1)
        chunks = [idx[~both[idx]]] if np.any(~both[idx]) else []
        pair = idx[both[idx]]
        chunks += [pair[i:i + MAX_DESIGNS] for i in range(0, len(pair), MAX_DESIGNS)]
        for chunk in chunks:
            part = subset(batch, chunk)
            drive = study.drive(part, c)
            value0 = None
            if both[chunk[0]]:
                sol = solve_batch(part, drive, objective, opt, keep_traces)
                sim, value0 = sol.sim, sol.value0
            else:
                sim = _single_pack(part, drive, objective, keep_traces)
            if keep_traces:
                study.store_traces(results, sim, members[chunk], c)
            for j, m in enumerate(chunk):
                gi, d = (int(x) for x in members[m])
                p = study._point(gi, groups[gi], part, sim, drive, j, d, None, objective)
                p.extra["dp_grid"] = float(grid)  # solved by DP (extra holds numbers only)
                if value0 is not None:
                    p.extra["dp_value_kWh"] = float(value0[j]) / KWH
                points.append((m, gi, d, p))
            done += len(chunk)
            if on_progress is not None:
                on_progress(Progress(done, total, time.perf_counter() - t0))
    points.sort(key=lambda x: (x[1], x[2]))
    results.points = [p for *_, p in points]
    results.timings = study.timings(time.perf_counter() - t0)
    return results
