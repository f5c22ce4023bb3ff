"""Charge-sustaining shooting: the constant co-state(s) that bring the stores an objective
holds back to their start SoC (one store: bracketed regula falsi; several: damped
Newton-Broyden with Gauss-Seidel fallback)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hessdsl.compile.study import Group
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import Drive, compiled_objective, simulate, store_exists

CS_TOLERANCE = 1e-4  # |ΔSoC_hp| at the end of a charge-sustaining run
CS_ITERATIONS = 30
CS_SWEEPS = 4  # several sustained stores: Gauss-Seidel sweeps where Newton did not converge
CS_LAMBDA_PER_CELL = 0.1  # V per series cell: first guess of the co-state's bracket


def solve_group(group: Group, drive: Drive, objective, keep_traces: bool,
                minimiser: str = "auto"):
    """(simulation, co-states or None): an objective that holds stores shoots a co-state per
    held store, any other is one simulation. ``minimiser`` "numeric" minimises every
    objective numerically (a check of the closed forms)."""
    objective = compiled_objective(group, objective)
    held = objective.stores(group.contract, group.params)
    if len(held) > 1 and group.contract.controls:
        return sustain_several(group, drive, objective, keep_traces, minimiser, held)
    if held and group.contract.controls:
        return charge_sustaining(group, drive, objective, keep_traces, minimiser, held)
    sim = simulate(group, drive, objective, keep_traces=keep_traces, minimiser=minimiser)
    for s in held:  # nothing to shoot: the wiring alone decides where the store ends
        swing = sim.totals[f"dSoC_{s.name}"]
        for d in np.flatnonzero(sim.feasible & (np.abs(swing) > CS_TOLERANCE)):
            sim.feasible[d] = False
            sim.reasons[d] = (f"charge-sustaining is impossible without a control: store "
                              f"'{s.name}' ends at dSoC_{s.name} = {swing[d]:.3g}")
    return sim, None


def charge_sustaining(group: Group, drive: Drive, objective, keep_traces: bool,
                      minimiser: str = "auto", held=None):
    """Shoot the constant co-state λ on the held store's current so that store ends at its
    start SoC (``held``: the objective's stores, one here; :func:`shoot_costate` from
    λ = 0)."""
    n = group.n
    objective = compiled_objective(group, objective)
    held = (held or objective.stores(group.contract, group.params))[0]
    others = " and ".join(s.name for s in group.contract.stores if s is not held)
    swing = f"dSoC_{held.name}"
    both = np.all(store_exists(group), axis=1)

    uses = []

    def dsoc(lam, idx):
        sim = counted(uses, subset(group, idx), _drive_subset(drive, idx), objective, lam[idx],
                      minimiser=minimiser)
        return np.nan_to_num(sim.totals[swing], nan=1.0)

    first = counted(uses, group, drive, objective, np.zeros(n), minimiser=minimiser)
    both &= ~first.design_failures  # the sizing fails whatever λ is: nothing to shoot
    scale = CS_LAMBDA_PER_CELL * np.asarray(group.params[held.var("series")], dtype=float)
    lam, unbracketed = shoot_costate(dsoc, np.zeros(n),
                                     np.nan_to_num(first.totals[swing], nan=1.0), scale, both)
    sim = counted(uses, group, drive, objective, lam, keep_traces, minimiser)
    sim.kernels = uses
    end = sim.totals[swing]
    for d in range(n):
        if not sim.feasible[d]:
            continue
        if both[d] and unbracketed[d]:
            sim.reasons[d] = (f"charge-sustaining is out of reach: the {held.name} pack still "
                              f"ends at {swing} = {end[d]:.3g} with lam = {lam[d]:.4g} V "
                              f"(the {others} pack cannot carry the cycle alone)")
        elif both[d] and abs(end[d]) > CS_TOLERANCE:
            sim.reasons[d] = (f"charge-sustaining shooting did not reach |{swing}| <= "
                              f"{CS_TOLERANCE} (got {end[d]:.2e} with lam = {lam[d]:.4g} V)")
        elif not both[d] and abs(end[d]) > CS_TOLERANCE:
            sim.reasons[d] = f"charge-sustaining is impossible with the {held.name} pack alone"
        else:
            continue
        sim.feasible[d] = False
    return sim, lam


def shoot_costate(dsoc, start: np.ndarray, f_start: np.ndarray, scale, shoot: np.ndarray,
                  plateaus: bool = True):
    """Per design of ``shoot``, the co-state λ (one, the others held) at which its store ends
    at its start SoC: ``dsoc(lam, idx)`` is the store's ΔSoC for the designs ``idx``, at
    ``f_start`` from ``start``. ΔSoC grows monotonically with λ: a bracket is grown from the
    start (steps of ``scale``, times 4 each time), then closed by regula falsi with the
    Illinois modification; every iteration re-simulates only the designs not converged.
    Returns λ (``start`` outside ``shoot``) and where no bracket was found (the limits pin
    the split: the sign change is out of reach). ``plateaus``: a ΔSoC that does not move
    between two probes ends the search; False keeps growing the bracket (a store that
    saturates, e.g. a small supercapacitor bank full or empty, moves again further on)."""
    n = len(start)
    lo, f_lo = start.copy(), f_start.copy()
    hi = np.where(f_lo < 0, start + scale, start - scale)
    f_hi = np.zeros(n)
    todo = np.flatnonzero(shoot & (np.abs(f_lo) > CS_TOLERANCE))
    unbracketed = np.zeros(n, dtype=bool)
    for _ in range(6):  # grow the bracket until ΔSoC changes sign
        if todo.size == 0:
            break
        f_hi[todo] = dsoc(hi, todo)
        same = todo[np.sign(f_hi[todo]) == np.sign(f_lo[todo])]
        # ΔSoC no longer moves with λ: the limits pin the split, the sign change is out of reach
        pinned = (np.abs(f_hi[same] - f_lo[same]) <= CS_TOLERANCE) & plateaus
        unbracketed[same[pinned]] = True
        lo[same], f_lo[same] = hi[same], f_hi[same]
        hi[same] = start[same] + 4 * (hi[same] - start[same])
        todo = same[~pinned]
    unbracketed[todo] = True
    lam = np.where(np.abs(f_lo) <= CS_TOLERANCE, lo, hi)
    active = np.flatnonzero(shoot & (np.abs(f_lo) > CS_TOLERANCE)
                            & (np.abs(f_hi) > CS_TOLERANCE) & (np.sign(f_lo) != np.sign(f_hi)))
    kept = np.zeros(n, dtype=int)  # which end survived last time: Illinois halves a stale end
    for _ in range(CS_ITERATIONS):
        if active.size == 0:
            break
        a, b, fa, fb = lo[active], hi[active], f_lo[active], f_hi[active]
        c = b - fb * (b - a) / (fb - fa)
        lam[active] = c
        fc = dsoc(lam, active)
        left = np.sign(fc) == np.sign(fa)  # root lies between c and b
        lo[active] = np.where(left, c, a)
        f_lo[active] = np.where(left, fc, np.where(kept[active] == -1, fa / 2, fa))
        hi[active] = np.where(left, b, c)
        f_hi[active] = np.where(left, np.where(kept[active] == 1, fb / 2, fb), fc)
        kept[active] = np.where(left, 1, -1)
        active = active[np.abs(fc) > CS_TOLERANCE]
    return np.where(shoot, lam, start), unbracketed


def sustain_several(group: Group, drive: Drive, objective, keep_traces: bool,
                    minimiser: str = "auto", held=None):
    """Shoot a constant co-state per sustained store (the columns of λ) so that every one of
    them ends at its start SoC: the ΔSoC vector is driven to 0 by a damped Newton iteration
    per design, its Jacobian first by finite differences (a simulation per store) and then
    updated from every trial by Broyden's rank-one rule; a trial that does not reduce the
    largest |ΔSoC| is refused and the design's step halved (its Jacobian re-measured).
    A store that does not exist has no current to move: pinv gives its co-state no step.
    Where Newton does not converge, Gauss-Seidel sweeps shoot each store's co-state in turn
    with the one-store bracketed regula falsi (:func:`shoot_costate`), the others held.
    Vectorised over the designs not yet converged, like the one-store shooting."""
    n = group.n
    objective = compiled_objective(group, objective)
    held = held or objective.stores(group.contract, group.params)
    names = [s.name for s in held]
    S = len(held)
    exists = store_exists(group)
    index = [group.contract.stores.index(s) for s in held]
    free = np.delete(exists, index, axis=1).any(axis=1)  # a store left to carry the demand

    uses = []

    def swing(lam, idx):
        sim = counted(uses, subset(group, idx), _drive_subset(drive, idx), objective, lam[idx],
                      minimiser=minimiser)
        return np.column_stack([np.nan_to_num(sim.totals[f"dSoC_{m}"], nan=1.0)
                                for m in names]), sim

    lam = np.zeros((n, S))
    r, first = swing(lam, np.arange(n))
    shoot = free & ~first.design_failures
    scale = CS_LAMBDA_PER_CELL * np.column_stack(
        [np.broadcast_to(np.asarray(group.params[s.var("series")], dtype=float), (n,))
         for s in held])
    J = np.zeros((n, S, S))
    damp = np.ones(n)
    measure = shoot.copy()  # designs whose Jacobian is (re-)measured by finite differences
    active = np.flatnonzero(shoot & (np.abs(r).max(axis=1) > CS_TOLERANCE))
    for _ in range(CS_ITERATIONS):
        fresh = active[measure[active]]
        for j in range(S):  # a column of the Jacobian per sustained store
            if fresh.size == 0:
                break
            probe = lam.copy()
            probe[fresh, j] += scale[fresh, j]
            J[fresh, :, j] = (swing(probe, fresh)[0] - r[fresh]) / scale[fresh, j, None]
        measure[fresh] = False
        if active.size == 0:
            break
        step = -np.einsum("dij,dj->di", np.linalg.pinv(J[active]), r[active])
        step = np.clip(step, -16 * scale[active], 16 * scale[active]) * damp[active, None]
        trial = lam.copy()
        trial[active] += step
        r_trial = swing(trial, active)[0]
        change = r_trial - r[active]
        J[active] += np.einsum("di,dj->dij", change - np.einsum("dij,dj->di", J[active], step),
                               step) / np.maximum((step ** 2).sum(axis=1), 1e-300)[:, None, None]
        better = np.abs(r_trial).max(axis=1) < np.abs(r[active]).max(axis=1)
        took, refused = active[better], active[~better]
        lam[took], r[took] = trial[took], r_trial[better]
        damp[took] = np.minimum(1.0, 2 * damp[took])
        damp[refused] *= 0.5
        measure[refused] = True
        active = active[(np.abs(r[active]).max(axis=1) > CS_TOLERANCE) & (damp[active] > 1e-3)]
    # the bracketed fallback where Newton did not converge (a ΔSoC that the limits flatten
    # or steepen over λ): Gauss-Seidel sweeps, each store's co-state shot in turn by the
    # one-store regula falsi with the others held
    for _ in range(CS_SWEEPS):
        rest = shoot & (np.abs(r).max(axis=1) > CS_TOLERANCE)
        if not rest.any():
            break
        for j in range(S):
            def own(column, idx, j=j):
                trial = lam.copy()
                trial[:, j] = column
                return swing(trial, idx)[0][:, j]

            lam[:, j] = shoot_costate(own, lam[:, j], r[:, j], scale[:, j], rest, False)[0]
            r[rest] = swing(lam, np.flatnonzero(rest))[0]
    lam = np.where(shoot[:, None], lam, 0.0)
    sim = counted(uses, group, drive, objective, lam, keep_traces, minimiser)
    sim.kernels = uses
    for d in np.flatnonzero(sim.feasible):
        ends = {m: float(sim.totals[f"dSoC_{m}"][d]) for m in names}
        missed = {m: v for m, v in ends.items() if abs(v) > CS_TOLERANCE}
        if not missed:
            continue
        got = ", ".join(f"dSoC_{m} = {v:.3g}" for m, v in missed.items())
        sim.reasons[d] = (f"charge-sustaining shooting did not bring {', '.join(missed)} back "
                          f"to the start SoC (|dSoC| <= {CS_TOLERANCE}): {got} with lam = "
                          f"{', '.join(f'{x:.4g}' for x in lam[d])} V" if free[d] else
                          f"charge-sustaining is impossible: no store other than "
                          f"{', '.join(names)} exists to carry the cycle ({got})")
        sim.feasible[d] = False
    return sim, lam


def counted(uses: list, *args, **kwargs):
    """simulate(*args, **kwargs), its kernel calls added to ``uses``: a shooting objective's
    run reports every simulation it ran, not only its last."""
    sim = simulate(*args, **kwargs)
    uses.extend(sim.kernels)
    return sim


def _drive_subset(drive: Drive, idx) -> Drive:
    P_em, P_shaft, P_loss_em = (None if a is None else a[:, idx] for a in drive.per_step())
    return replace(drive, P_em=P_em, P_shaft=P_shaft, P_loss_em=P_loss_em,
                   integrals=None if drive.integrals is None else
                   tuple(e[idx] for e in drive.integrals),
                   demand_keys=None if drive.demand_keys is None else
                   tuple(drive.demand_keys[i] for i in np.arange(len(drive.demand_keys))[idx]))
