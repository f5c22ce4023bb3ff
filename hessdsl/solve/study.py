"""The public API: load a study, run it (outer γ/cell sweep over the vectorised inner layer),
stream finished points, get the result store. The CLI, TUI and recordings all use this."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hessdsl.compile.study import CompiledStudy, Group, compile_study
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.results.store import KWH, Point, Results
from hessdsl.solve import cycle as cycles
from hessdsl.solve.pmp import Drive, Simulation, drive_for, simulate

CS_TOLERANCE = 1e-4  # |ΔSoC_hp| at the end of a charge-sustaining run
CS_ITERATIONS = 30
CHUNK_ELEMENTS = 20_000_000  # steps x designs solved at once (each array 160 MB at most)
TRACE_MEMORY_LIMIT = 8 * 2**30  # bytes of time traces kept for a run
CS_LAMBDA_PER_CELL = 0.1  # V per series cell: first guess of the co-state's bracket


@dataclass
class Progress:
    done: int
    total: int
    elapsed_s: float


def _scalar(group: Group, name: str, span: Span):
    value = group.params[name]
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.ndim and not np.all(arr == arr.flat[0]):
        raise HessError(Diagnostic(span, f"'{name}' must be the same for every design point"))
    return float(arr.flat[0])


def load_cycle(group: Group, span: Span) -> cycles.CycleSamples:
    """Samples of the study's cycle component (file relative to the .hess that named it)."""
    c = group.roles["cycle"]
    var = group.flat.variables[f"{c}.file"]
    if var.value is None:
        raise HessError(Diagnostic(var.span, f"cycle '{c}' has no file",
                                   ("set file = \"my_cycle.csv\" or use a shipped cycle",)))
    path = Path(var.value_file).parent / _scalar(group, f"{c}.file", span)
    grade_col = _scalar(group, f"{c}.grade_column", span) or None
    samples = cycles.read_cycle_csv(path, _scalar(group, f"{c}.time_column", span),
                                    _scalar(group, f"{c}.speed_column", span), grade_col,
                                    name=group.flat.components[c].rsplit(".", 1)[-1])
    scale = _scalar(group, f"{c}.time_scale", span)
    if scale != 1:
        samples = cycles.scale_time(samples, scale, span=span)
    grade = _scalar(group, f"{c}.grade", span)
    if grade:
        samples = cycles.with_grade(samples, grade, span=span)
    n = _scalar(group, f"{c}.repeat", span)
    if n != int(n):
        raise HessError(Diagnostic(span, f"repeat must be a whole number, found {n:g}"))
    return cycles.repeat(samples, int(n), span=span) if n != 1 else samples


def subset(group: Group, idx: np.ndarray) -> Group:
    """The designs ``idx`` of a group (arrays sliced, everything else shared)."""
    params = {k: (v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (group.n,) else v)
              for k, v in group.params.items()}
    return replace(group, params=params, value_points=[group.value_points[i] for i in idx])


def merge_groups(groups: list[Group]) -> list[tuple[Group, list[tuple[int, int]]]]:
    """Batches of groups sharing generated code, as one group over all their designs, with
    (group index, design index) for every design of the batch."""
    batches: dict[str, list[int]] = {}
    for gi, g in enumerate(groups):
        batches.setdefault(g.split["source"] + g.vehicle["source"], []).append(gi)
    out = []
    for members in batches.values():
        first = groups[members[0]]
        params = {}
        for k, v in first.params.items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (first.n,):
                params[k] = np.concatenate([groups[gi].params[k] for gi in members])
            else:
                params[k] = v
        points = [pt for gi in members for pt in groups[gi].value_points]
        merged = replace(first, params=params, value_points=points)
        out.append((merged, [(gi, d) for gi in members for d in range(groups[gi].n)]))
    return out


class Study:
    """A compiled study plus its cycle: run it as often as you like, any objective."""

    def __init__(self, compiled: CompiledStudy):
        self.compiled = compiled
        span = compiled.study.entry.node.span
        first = compiled.groups[0]
        self.samples = load_cycle(first, span)
        self.intervals = cycles.intervals(self.samples)
        self.name = compiled.name

    @property
    def objective(self) -> str:
        return self.compiled.objective

    @property
    def total_points(self) -> int:
        return sum(g.n for g in self.compiled.groups)

    def cycle_info(self) -> dict:
        group = self.compiled.groups[0]
        c = group.roles["cycle"]
        return {"name": group.flat.components[c].rsplit(".", 1)[-1],
                "repeat": int(_scalar(self.compiled.groups[0], f"{c}.repeat", Span(""))),
                "distance_km": self.samples.distance_m / 1e3,
                "duration_s": self.samples.duration_s, "steps": self.intervals.n}

    def points(self, objective: str | None = None, keep_traces: bool = False,
               chunk: int | None = None, results: Results | None = None,
               on_progress: Callable[[Progress], None] | None = None,
               executor=None) -> Iterator[Point]:
        """Yield design points as they finish. Groups with the same compiled code (e.g. the
        three chemistry pairs) are solved together, ``chunk`` designs at a time.

        ``executor`` (e.g. hessdsl.solve.executors.DaskExecutor) solves the chunks elsewhere
        and yields them as they complete, in any order; None solves them here, in order."""
        objective = objective or self.objective
        t0 = time.perf_counter()
        done, total = 0, self.total_points
        groups = self.compiled.groups
        steps = self.intervals.n
        if keep_traces and steps * self.total_points * 8 * 17 > TRACE_MEMORY_LIMIT:
            need = steps * self.total_points * 8 * 17 / 2**30
            raise HessError(Diagnostic(
                self.compiled.study.entry.node.span,
                f"time traces of {self.total_points} designs x {steps} steps need "
                f"{need:.1f} GiB (limit {TRACE_MEMORY_LIMIT / 2**30:.0f} GiB)",
                ("run without traces, on fewer design points, or on a shorter cycle",)))

        def chunks():  # (designs, their (group, design) indices), in order
            for batch, members in merge_groups(groups):
                # bounded memory: the motor-power arrays are steps x designs per chunk
                size = chunk or min(batch.n, max(1, CHUNK_ELEMENTS // steps))
                for start in range(0, batch.n, size):
                    idx = np.arange(start, min(batch.n, start + size))
                    part = subset(batch, idx) if len(idx) != batch.n else batch
                    yield part, np.array([members[m] for m in idx])

        def solved():  # in process, one chunk after the other
            for part, where in chunks():
                drive = drive_for(part, self.intervals, self.samples.distance_m)
                yield (part, where, drive, *self._solve(part, drive, objective, keep_traces))

        stream = solved() if executor is None else \
            executor.solve(self, chunks(), objective, keep_traces)
        for part, where, drive, sim, lam in stream:
            if results is not None and keep_traces:
                self._store_traces(results, sim, where)
            for j in range(len(where)):
                gi, d = where[j]
                yield self._point(int(gi), groups[gi], part, sim, drive, j, int(d), lam)
            done += len(where)
            if on_progress is not None:
                on_progress(Progress(done, total, time.perf_counter() - t0))

    def new_results(self, objective: str | None = None) -> Results:
        """An empty result store for this study (fill it with :meth:`points`)."""
        return Results(self.name, self.compiled.path, objective or self.objective,
                       self.cycle_info(), time=np.asarray(self.intervals.t0))

    def _store_traces(self, results: Results, sim: Simulation, where: np.ndarray) -> None:
        """Copy a chunk's traces into the per-group arrays of the store, a slice per group."""
        groups = self.compiled.groups
        for gi in np.unique(where[:, 0]):
            cols = np.flatnonzero(where[:, 0] == gi)
            store = results.traces.setdefault(int(gi), {
                k: np.zeros((self.intervals.n, groups[gi].n)) for k in sim.traces})
            for k, v in sim.traces.items():
                store[k][:, where[cols, 1]] = v[:, cols]

    def run(self, objective: str | None = None, keep_traces: bool = False,
            chunk: int | None = None,
            on_progress: Callable[[Progress], None] | None = None,
            on_point: Callable[[Point], None] | None = None, executor=None) -> Results:
        objective = objective or self.objective
        results = self.new_results(objective)
        t0 = time.perf_counter()
        for p in self.points(objective, keep_traces, chunk, results, on_progress, executor):
            results.points.append(p)
            if on_point is not None:
                on_point(p)
        if executor is not None:  # chunks finish in any order: restore the in-process one
            rank = {m: r for r, m in enumerate(
                m for _, members in merge_groups(self.compiled.groups) for m in members)}
            results.points.sort(key=lambda p: rank[(p.group, p.index)])
        solve = time.perf_counter() - t0
        results.timings = {"parse": self.compiled.timings["parse"],
                           "compile": self.compiled.timings["compile"], "solve": solve,
                           "total": self.compiled.timings["parse"] +
                           self.compiled.timings["compile"] + solve}
        return results

    def _other_sweeps(self, values: dict, gamma: str) -> list[str]:
        """Labels of the swept values other than γ: each combination has its own optimum."""
        out = []
        for s in self.compiled.study.sweeps:
            if s.kind == "value" and s.path != gamma and s.path in values:
                label = dict(zip(s.values, s.labels, strict=True)).get(values[s.path])
                unit = f" {s.unit}" if getattr(s, "unit", None) else ""
                out.append(f"{s.path.rsplit('.', 1)[-1]}={label}{unit}")
        return out

    # -- inner problem per objective
    def _solve(self, group: Group, drive: Drive, objective: str, keep_traces: bool):
        if objective != "energy_cs":
            return simulate(group, drive, objective, keep_traces=keep_traces), None
        return charge_sustaining(group, drive, keep_traces)

    def _point(self, gi, group: Group, part: Group, sim: Simulation, drive: Drive, j: int,
               d: int, lam) -> Point:
        topo = group.roles["topology"]
        P = part.params
        tot = {k: float(v[j]) for k, v in sim.totals.items()}

        def param(name):
            v = P[f"{topo}.{name}"]
            return v if isinstance(v, str) else float(np.asarray(v)[j] if np.ndim(v) else v)

        d_c = drive.distance_m
        J_E = tot["E_ec_hp"] + tot["E_ec_he"]
        # TCO scales the cycle to the vehicle's lifetime distance: undefined for a standstill
        J_TCO = (param("hp.J_b") * (param("d_l") * tot["delta_hp"] / d_c + 1)
                 + param("he.J_b") * (param("d_l") * tot["delta_he"] / d_c + 1)
                 + param("J_Q") * J_E * param("d_l") / d_c) if d_c > 0 else float("nan")
        metrics = {
            "J_E_kWh": J_E / KWH, "J_TCO_usd": J_TCO,
            "E_ec_hp_kWh": tot["E_ec_hp"] / KWH, "E_ec_he_kWh": tot["E_ec_he"] / KWH,
            "E_t_hp_kWh": tot["E_t_hp"] / KWH, "E_t_he_kWh": tot["E_t_he"] / KWH,
            "E_shaft_kWh": tot["E_shaft"] / KWH, "E_em_kWh": tot["E_em"] / KWH,
            "E_loss_em_kWh": tot["E_loss_em"] / KWH, "E_loss_dc_kWh": tot["E_loss_dc"] / KWH,
            "E_loss_hp_kWh": tot["E_loss_hp"] / KWH, "E_loss_he_kWh": tot["E_loss_he"] / KWH,
            "mass_cells_kg": param("m_cells"),
            "Ns_hp": param("hp.Ns") if param("hp.Np") > 0 else 0, "Np_hp": param("hp.Np"),
            "Ns_he": param("he.Ns") if param("he.Np") > 0 else 0, "Np_he": param("he.Np"),
            "dSoC_hp": tot["dSoC_hp"], "dSoC_he": tot["dSoC_he"],
            "delta_hp": tot["delta_hp"], "delta_he": tot["delta_he"],
            "T_peak_hp_K": tot["T_peak_hp"], "T_peak_he_K": tot["T_peak_he"],
        }
        extra = {"E_he_abs_kWh": tot["E_he_abs"] / KWH,
                 "P_avail_kW": param("P_avail") / 1e3, "P_design_kW": param("P_design") / 1e3,
                 "design_constraints_ok": float(not sim.design_failures[j]),
                 "E_hp_kWh": param("hp.E_rated") / KWH, "E_he_kWh": param("he.E_rated") / KWH}
        if lam is not None:
            extra["lam_V"] = float(lam[j])
        he = group.flat.components[f"{topo}.he.cell"].rsplit(".", 1)[-1]
        hp = group.flat.components[f"{topo}.hp.cell"].rsplit(".", 1)[-1]
        chem = (str(group.params[f"{topo}.he.cell.chemistry"]),
                str(group.params[f"{topo}.hp.cell.chemistry"]))
        values = dict(part.value_points[j])
        pair = (he, hp, *self._other_sweeps(values, f"{topo}.gamma"))
        feasible, reason = bool(sim.feasible[j]), sim.reasons[j]
        bad = [k for k, v in metrics.items() if not np.isfinite(v) and k != "J_TCO_usd"]
        if feasible and (bad or (d_c > 0 and not np.isfinite(J_TCO))):
            feasible = False
            reason = f"numerical failure: {(bad or ['J_TCO_usd'])[0]} is not finite"
        return Point(pair, chem, param("gamma"), values,
                     feasible, reason, metrics, extra, gi, d)


def charge_sustaining(group: Group, drive: Drive, keep_traces: bool):
    """Shoot the constant co-state λ on the hp current so the hp pack ends at its start SoC.

    ΔSoC_hp grows monotonically with λ. Per design, a bracket [λ_lo, λ_hi] around the root is
    grown from λ = 0, then closed by regula falsi with the Illinois modification; every
    iteration re-simulates only the designs that have not converged (vectorised over them)."""
    topo = group.roles["topology"]
    n = group.n
    both = (np.asarray(group.params[f"{topo}.hp.Np"]) > 0) & \
        (np.asarray(group.params[f"{topo}.he.Np"]) > 0)

    def dsoc(lam, idx):
        sim = simulate(subset(group, idx), _drive_subset(drive, idx), "energy_cs", lam[idx])
        return np.nan_to_num(sim.totals["dSoC_hp"], nan=1.0)

    everyone = np.arange(n)
    lo = np.zeros(n)
    f_lo = dsoc(lo, everyone)
    scale = CS_LAMBDA_PER_CELL * np.asarray(group.params[f"{topo}.hp.Ns"], dtype=float)
    hi = np.where(f_lo < 0, scale, -scale)
    f_hi = np.zeros(n)
    todo = np.flatnonzero(both & (np.abs(f_lo) > CS_TOLERANCE))
    for _ in range(6):  # grow the bracket until ΔSoC changes sign
        if todo.size == 0:
            break
        f_hi[todo] = dsoc(hi, todo)
        same = todo[np.sign(f_hi[todo]) == np.sign(f_lo[todo])]
        lo[same], f_lo[same] = hi[same], f_hi[same]
        hi[same] *= 4
        todo = same
    unbracketed = np.zeros(n, dtype=bool)
    unbracketed[todo] = True
    lam = np.where(np.abs(f_lo) <= CS_TOLERANCE, lo, hi)
    active = np.flatnonzero(both & (np.abs(f_lo) > CS_TOLERANCE) & (np.abs(f_hi) > CS_TOLERANCE)
                            & (np.sign(f_lo) != np.sign(f_hi)))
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
    lam = np.where(both, lam, 0.0)
    sim = simulate(group, drive, "energy_cs", lam, keep_traces)
    for d in range(n):
        if not sim.feasible[d]:
            continue
        if both[d] and unbracketed[d]:
            sim.reasons[d] = (f"charge-sustaining is out of reach: the hp pack still ends at "
                              f"dSoC_hp = {sim.totals['dSoC_hp'][d]:.3g} with lam = "
                              f"{lam[d]:.4g} V (the he pack cannot carry the cycle alone)")
        elif both[d] and abs(sim.totals["dSoC_hp"][d]) > CS_TOLERANCE:
            sim.reasons[d] = (f"charge-sustaining shooting did not reach |dSoC_hp| <= "
                              f"{CS_TOLERANCE} (got {sim.totals['dSoC_hp'][d]:.2e} with "
                              f"lam = {lam[d]:.4g} V)")
        elif not both[d] and abs(sim.totals["dSoC_hp"][d]) > CS_TOLERANCE:
            sim.reasons[d] = "charge-sustaining is impossible with the hp pack alone"
        else:
            continue
        sim.feasible[d] = False
    return sim, lam


def _drive_subset(drive: Drive, idx) -> Drive:
    return replace(drive, P_em=drive.P_em[:, idx], P_shaft=drive.P_shaft[:, idx],
                   P_loss_em=drive.P_loss_em[:, idx])


def load(path: str | Path, lib_paths=(), objective: str | None = None,
         gamma: list[float] | None = None, study_name: str | None = None,
         overrides: dict[str, list[float]] | None = None) -> Study:
    """Parse, check and compile a study file (compiled code is cached on disk).

    ``gamma`` replaces the study's γ grid; ``overrides`` sweeps (or fixes) any other
    parameter by its dotted path, in SI units, e.g. {"hess.dcdc.eta": [1.0]}."""
    return Study(compile_study(str(path), lib_paths, objective, gamma, study_name, overrides))
