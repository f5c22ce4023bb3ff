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

This module is the entry point over a study (``solve_dp``); a batch's compiled functions on
the grid are in hessdsl.solve.dp_model, the passes over the grid in hessdsl.solve.dp_passes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from hessdsl.compile.contract import declaration_span
from hessdsl.compile.kernel_parts import leaf
from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.results.store import KWH, Results
from hessdsl.solve.designs import Progress, subset
from hessdsl.solve.dp_model import co_state_rate, grid_store
from hessdsl.solve.dp_passes import CANDIDATES, GRID, Options, solve_batch
from hessdsl.solve.pmp import (
    Drive,
    Simulation,
    compiled_objective,
    simulate,
    store_exists,
)
from hessdsl.solve.sustaining import CS_TOLERANCE

if TYPE_CHECKING:  # the Study calls solve_dp for method "dp": only its type is needed here
    from hessdsl.solve.study import Study

MAX_DESIGNS = 16  # designs solved together (memory: steps x designs x grid values)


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
