"""The DP's model of a batch of designs: the compiled functions over numpy arrays on the grid
of one store's SoC (``Model``), and the cost-to-go between grid points (``CostToGo``,
``interp``).

Which store is gridded (``grid_store``) and which compiled objective the DP runs on
(``co_state_rate``) are decided here, from the model; nothing of the cell or the vehicle is
written here. The passes over the grid are in hessdsl.solve.dp_passes.
"""

from __future__ import annotations

from collections import ChainMap

import numpy as np

from hessdsl.compile.kernel_parts import INTERVAL_TOLERANCE, parameter_names
from hessdsl.compile.kernel_source import kernel_sources
from hessdsl.compile.names import LAM
from hessdsl.compile.objective_cache import with_objective
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.model.evaluate import evaluate
from hessdsl.solve.kernel import load_kernel
from hessdsl.solve.pmp import (
    Drive,
    compiled_objective,
    limit_arrays,
    store_exists,
)

LIMIT_TOLERANCE = 1e-7  # relative slack of a candidate on a limit (rounding of the inverse)
SNAP = 1e-7  # a next state within SNAP grid cells of a grid point is on it
PENALTY = 1e12  # J per unit SoC outside the feasible tube (forward pass only)


class CostToGo:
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
        self.kernel = load_kernel(*kernel_sources(group.split, contract,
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


def interp(nxt: CostToGo, s: np.ndarray, penalty: bool = False) -> np.ndarray:
    """Cost-to-go at the gridded store's SoC s (D, M, C): linear between grid points
    (extrapolated from the feasible side up to the feasibility edge), +inf outside the
    feasible range; with ``penalty`` (forward pass), finite everywhere: PENALTY per unit SoC
    outside that range."""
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
