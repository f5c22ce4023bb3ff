"""Independent checks of a solved power split, for tests and benchmarks (docs/solver.md):

- ``balance_residual``: the energy balance of a feasible point (topologies.md): the stores'
  electrochemical energy is the demand at the bus plus the losses in the stores and the
  converters, and J_E (the integral of the model's energy rate) is the stores' sum;
- ``brute_force_excess``: the kernel's minimiser against a dense grid over the admissible
  interval, step by step along the kernel's own trajectory.
"""

from __future__ import annotations

import numpy as np

from hessdsl.compile.kernel_parts import leaf
from hessdsl.model.evaluate import evaluate
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import drive_for, simulate, store_exists


def balance_residual(point) -> float:
    """The larger of the two balance gaps of a feasible point, relative to the energy the
    stores move (J_E, or the demand where J_E is small)."""
    m = point.metrics
    stores = point.store_names
    losses = sum(m[f"E_loss_{s}_kWh"] for s in stores) + m["E_loss_dc_kWh"]
    chemical = sum(m[f"E_ec_{s}_kWh"] for s in stores)
    scale = max(abs(m["J_E_kWh"]), abs(m["E_em_kWh"]), 1e-12)
    return max(abs(chemical - losses - m["E_em_kWh"]), abs(m["J_E_kWh"] - chemical)) / scale


def brute_force_excess(study, objective: str = "energy", steps: int = 100,
                       designs_per_group: int = 3, grid: int = 4001) -> tuple[float, int]:
    """Replay the kernel's controls over the first ``steps`` steps of a few feasible designs
    of every group (cell pair) whose stores all exist (γ inside (0, 1)), spread over the
    group's sweep, and search the admissible interval the
    kernel reports on ``grid`` points plus 0 and the demand (the converters' kinks) at every
    step. Returns the worst excess of the kernel's rate over the grid's least rate (relative
    to 1 + |least rate|; 0 where the kernel is never beaten) and how many steps were checked."""
    worst, checked = 0.0, 0
    for batch in study.batches(objective):
        group, cycle = batch.group, study.cycles[batch.cycle]
        drive = drive_for(group, cycle.intervals, cycle.samples.distance_m)
        feasible = simulate(group, drive, objective).feasible
        candidates = feasible & np.all(store_exists(group), axis=1)
        for g in np.unique(batch.members[:, 0]):
            inside = np.flatnonzero(candidates & (batch.members[:, 0] == g))
            if not len(inside):
                continue
            spread = np.linspace(0, len(inside) - 1, min(designs_per_group, len(inside)))
            for d in inside[spread.astype(int)]:
                part = subset(group, np.array([d]))
                own = drive_for(part, cycle.intervals, cycle.samples.distance_m)
                sim = simulate(part, own, objective, keep_traces=True)
                excess, n = _replay(part, own, sim, objective, steps, grid)
                worst, checked = max(worst, excess), checked + n
    return worst, checked


def _replay(part, drive, sim, objective: str, steps: int, grid: int) -> tuple[float, int]:
    fn, args, outs = part.functions, part.split["args"], part.split["outputs"]
    control, demand = part.contract.controls[0], part.contract.demand
    env = {k: (float(np.asarray(v).ravel()[0]) if isinstance(v, np.ndarray) else v)
           for k, v in part.kernel_params.items()}
    for s in part.split["states"]:
        env[s] = float(evaluate(part.flat.variables[s].start, env))
    name = leaf(control)
    rate_fn = f"rate_{objective}"
    worst, n = 0.0, min(steps, len(drive.dt))
    for k in range(n):
        env[demand], env["dt"] = float(drive.P_em[k, 0]), float(drive.dt[k])
        env.update(zip(outs["pre"], fn["pre"](*[env[a] for a in args["pre"]]), strict=True))
        lo, hi = sim.traces[f"{name}_min"][k, 0], sim.traces[f"{name}_max"][k, 0]
        chosen = sim.traces[name][k, 0]
        points = np.concatenate([np.linspace(lo, hi, grid), [0.0, env[demand]]])
        points = points[(points >= lo) & (points <= hi)]

        def rate(u, env=env):
            e = dict(env, **{control: u})
            return np.asarray(fn[rate_fn](*[e[a] for a in args[rate_fn]])[0], dtype=float)

        best = float(np.nanmin(rate(points)))
        mine = float(rate(np.array([chosen]))[0])
        worst = max(worst, (mine - best) / (1.0 + abs(best)))
        env[control] = chosen
        env.update(zip(outs["forward"], fn["forward"](*[env[a] for a in args["forward"]]),
                       strict=True))
        for s, der in part.split["derivatives"].items():
            env[s] = env[s] + env["dt"] * env[der]
    return worst, n
