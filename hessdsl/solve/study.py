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


CYCLE_SETTINGS = ("file", "time_column", "speed_column", "grade_column", "time_scale",
                  "grade", "repeat")  # the parameters of HESS.Cycles.Cycle the solver reads


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """One distinct cycle of a study, as driven (after repeat, time scale and grade)."""

    name: str
    repeat: int
    samples: cycles.CycleSamples
    intervals: cycles.Intervals

    def info(self) -> dict:
        return {"name": self.name, "repeat": self.repeat,
                "distance_km": self.samples.distance_m / 1e3,
                "duration_s": self.samples.duration_s, "steps": self.intervals.n}


@dataclass
class Batch:
    """Designs solved together: same generated code and same cycle, from one or more groups."""

    group: Group  # the designs, merged into one group
    members: np.ndarray  # (n, 2): (group index, design index) of every design
    cycle: int  # index into Study.cycles


def cycle_settings(group: Group) -> list[tuple]:
    """The cycle of every design of a group: (class, folder of the .hess file that names the
    CSV, where it names it, settings...).

    Settings may be swept (e.g. ``sweep cycle.grade in {0, 0.02};``), so they are read per
    design; designs with equal settings share one loaded cycle."""
    c = group.roles["cycle"]
    var = group.flat.variables[f"{c}.file"]
    if var.value is None:
        raise HessError(Diagnostic(var.span, f"cycle '{c}' has no file",
                                   ("set file = \"my_cycle.csv\" or use a shipped cycle",)))
    columns = []
    for name in CYCLE_SETTINGS:
        value = group.params[f"{c}.{name}"]
        columns.append([value] * group.n if isinstance(value, str) else
                       np.broadcast_to(np.asarray(value, dtype=float), (group.n,)).tolist())
    head = (group.flat.components[c].rsplit(".", 1)[-1], str(Path(var.value_file).parent),
            getattr(var.value, "span", None) or var.span)
    return [head + row for row in zip(*columns, strict=True)]


def load_cycle(settings: tuple, span: Span) -> DriveCycle:
    """Read and prepare the cycle one :func:`cycle_settings` row describes."""
    name, folder, named_at, file, time_col, speed_col, grade_col, scale, grade, n = settings
    path = Path(folder) / file
    try:
        samples = cycles.read_cycle_csv(path, time_col, speed_col, grade_col or None, name=name)
    except HessError as err:
        if any(d.span.line for d in err.diagnostics):
            raise  # a problem inside the CSV: its own line and column say where
        # the file itself (missing, empty, unreadable): point at where the study names it
        raise HessError([Diagnostic(named_at, f"{d.message}: {path}", (
            *d.hints, f"the path is relative to the folder of {Path(named_at.path).name}"))
            for d in err.diagnostics]) from None
    if scale != 1:
        samples = cycles.scale_time(samples, scale, span=span)
    if grade:
        samples = cycles.with_grade(samples, grade, span=span)
    if n != int(n):
        raise HessError(Diagnostic(span, f"repeat must be a whole number, found {n:g}"))
    if n != 1:
        samples = cycles.repeat(samples, int(n), span=span)
    return DriveCycle(name, int(n), samples, cycles.intervals(samples))


def subset(group: Group, idx: np.ndarray) -> Group:
    """The designs ``idx`` of a group (arrays sliced, everything else shared)."""
    params = {k: (v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (group.n,) else v)
              for k, v in group.params.items()}
    return replace(group, params=params, value_points=[group.value_points[i] for i in idx])


def concatenate(parts: list[Group]) -> Group:
    """Groups with the same generated code as one group over all their designs."""
    first = parts[0]
    if len(parts) == 1:
        return first
    params = {}
    for k, v in first.params.items():
        if isinstance(v, np.ndarray) and v.shape[:1] == (first.n,):
            params[k] = np.concatenate([p.params[k] for p in parts])
        else:
            params[k] = v
    return replace(first, params=params,
                   value_points=[pt for p in parts for pt in p.value_points])


class Study:
    """A compiled study plus its cycles: run it as often as you like, any objective."""

    def __init__(self, compiled: CompiledStudy):
        self.compiled = compiled
        span = compiled.study.entry.node.span
        self.name = compiled.name
        self.cycles: list[DriveCycle] = []
        # per group: the index into self.cycles of every design, and its column among the
        # designs of that cycle (where its time traces are kept)
        self.design_cycle: list[np.ndarray] = []
        self.design_column: list[np.ndarray] = []
        known: dict[tuple, int] = {}
        count: list[int] = []
        for group in compiled.groups:
            ids = np.empty(group.n, dtype=int)
            for d, settings in enumerate(cycle_settings(group)):
                if settings not in known:
                    known[settings] = len(self.cycles)
                    self.cycles.append(load_cycle(settings, span))
                    count.append(0)
                ids[d] = known[settings]
            columns = np.empty(group.n, dtype=int)
            for c in np.unique(ids):
                at = np.flatnonzero(ids == c)
                columns[at] = count[c] + np.arange(len(at))
                count[c] += len(at)
            self.design_cycle.append(ids)
            self.design_column.append(columns)
        self.designs_per_cycle = count

    @property
    def objective(self) -> str:
        return self.compiled.objective

    @property
    def total_points(self) -> int:
        return sum(g.n for g in self.compiled.groups)

    @property
    def cycle(self) -> DriveCycle:
        """The study's one cycle (a study that sweeps cycles has :attr:`cycles`)."""
        if len(self.cycles) != 1:
            raise ValueError(f"study {self.name} drives {len(self.cycles)} cycles: "
                             "use Study.cycles")
        return self.cycles[0]

    def _batch_plan(self) -> list[tuple[int, list[tuple[int, np.ndarray]]]]:
        """Per batch, its cycle and the (group index, design indices) it takes, in order."""
        code: dict[str, int] = {}
        keyed: dict[tuple[int, int], list[tuple[int, np.ndarray]]] = {}
        for gi, g in enumerate(self.compiled.groups):
            kind = code.setdefault(g.split["source"] + g.vehicle["source"], len(code))
            ids = self.design_cycle[gi]
            for c in dict.fromkeys(ids.tolist()):
                keyed.setdefault((kind, c), []).append((gi, np.flatnonzero(ids == c)))
        return [(c, parts) for (_, c), parts in keyed.items()]

    def batches(self) -> list[Batch]:
        """The designs in solving order: groups with the same compiled code (e.g. the three
        chemistry pairs) and the same cycle are solved together."""
        groups = self.compiled.groups
        return [Batch(concatenate([groups[gi] if len(idx) == groups[gi].n
                                   else subset(groups[gi], idx) for gi, idx in parts]),
                      np.concatenate([np.column_stack([np.full(len(idx), gi), idx])
                                      for gi, idx in parts]), c)
                for c, parts in self._batch_plan()]

    def points(self, objective: str | None = None, keep_traces: bool = False,
               chunk: int | None = None, results: Results | None = None,
               on_progress: Callable[[Progress], None] | None = None,
               executor=None) -> Iterator[Point]:
        """Yield design points as they finish, a batch (see :meth:`batches`) at a time,
        ``chunk`` designs at once.

        ``executor`` (e.g. hessdsl.solve.executors.DaskExecutor) solves the chunks elsewhere
        and yields them as they complete, in any order; None solves them here, in order."""
        objective = objective or self.objective
        t0 = time.perf_counter()
        done, total = 0, self.total_points
        groups = self.compiled.groups
        if keep_traces:
            self._check_trace_memory()

        def chunks():  # (designs, their (group, design) indices, cycle index), in order
            for batch in self.batches():
                # bounded memory: the motor-power arrays are steps x designs per chunk
                steps = self.cycles[batch.cycle].intervals.n
                size = chunk or min(batch.group.n, max(1, CHUNK_ELEMENTS // steps))
                for start in range(0, batch.group.n, size):
                    idx = np.arange(start, min(batch.group.n, start + size))
                    part = subset(batch.group, idx) if len(idx) != batch.group.n \
                        else batch.group
                    yield part, batch.members[idx], batch.cycle

        def solved():  # in process, one chunk after the other
            for part, where, c in chunks():
                drive = self.drive(part, c)
                yield (part, where, c, drive, *self._solve(part, drive, objective, keep_traces))

        stream = solved() if executor is None else \
            executor.solve(self, chunks(), objective, keep_traces)
        for part, where, c, drive, sim, lam in stream:
            if results is not None and keep_traces:
                self.store_traces(results, sim, where, c)
            for j in range(len(where)):
                gi, d = where[j]
                yield self._point(int(gi), groups[gi], part, sim, drive, j, int(d), lam)
            done += len(where)
            if on_progress is not None:
                on_progress(Progress(done, total, time.perf_counter() - t0))

    def drive(self, part: Group, c: int) -> Drive:
        """The vehicle's demand for designs ``part`` on cycle ``c``."""
        cyc = self.cycles[c]
        return drive_for(part, cyc.intervals, cyc.samples.distance_m)

    def _check_trace_memory(self) -> None:
        need = sum(cyc.intervals.n * n * 8 * 17
                   for cyc, n in zip(self.cycles, self.designs_per_cycle, strict=True))
        if need > TRACE_MEMORY_LIMIT:
            raise HessError(Diagnostic(
                self.compiled.study.entry.node.span,
                f"time traces of {self.total_points} designs need {need / 2**30:.1f} GiB "
                f"(limit {TRACE_MEMORY_LIMIT / 2**30:.0f} GiB)",
                ("run without traces, on fewer design points, or on a shorter cycle",)))

    def new_results(self, objective: str | None = None) -> Results:
        """An empty result store for this study (fill it with :meth:`points`)."""
        return Results(self.name, self.compiled.path, objective or self.objective,
                       [c.info() for c in self.cycles],
                       times=[np.asarray(c.intervals.t0) for c in self.cycles])

    def store_traces(self, results: Results, sim: Simulation, where: np.ndarray,
                     c: int) -> None:
        """Copy a chunk's traces into the store's arrays of cycle ``c``, a column per design."""
        columns = np.array([self.design_column[gi][d] for gi, d in where])
        store = results.traces.setdefault(c, {
            k: np.zeros((self.cycles[c].intervals.n, self.designs_per_cycle[c]))
            for k in sim.traces})
        for k, v in sim.traces.items():
            store[k][:, columns] = v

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
            rank = {(gi, int(d)): r for r, (gi, d) in enumerate(
                (gi, d) for _, parts in self._batch_plan() for gi, idx in parts for d in idx)}
            results.points.sort(key=lambda p: rank[(p.group, p.index)])
        solve = time.perf_counter() - t0
        results.timings = {"parse": self.compiled.timings["parse"],
                           "compile": self.compiled.timings["compile"], "solve": solve,
                           "total": self.compiled.timings["parse"] +
                           self.compiled.timings["compile"] + solve}
        return results

    def _sweep_labels(self, group: Group, values: dict) -> list[str]:
        """Labels of the sweeps other than γ and the two cells (e.g. 'cycle=UDDS',
        'E_tot=75 kW*h'): each combination has its own optimum."""
        topo = group.roles["topology"]
        out = []
        for s in self.compiled.study.sweeps:
            if s.kind == "class" and s.path not in (f"{topo}.he.cell", f"{topo}.hp.cell"):
                out.append(f"{s.path.rsplit('.', 1)[-1]}={group.labels[s.path]}")
            elif s.kind == "value" and s.path != f"{topo}.gamma" and s.path in values:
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
        pair = (he, hp, *self._sweep_labels(group, values))
        feasible, reason = bool(sim.feasible[j]), sim.reasons[j]
        bad = [k for k, v in metrics.items() if not np.isfinite(v) and k != "J_TCO_usd"]
        if feasible and (bad or (d_c > 0 and not np.isfinite(J_TCO))):
            feasible = False
            reason = f"numerical failure: {(bad or ['J_TCO_usd'])[0]} is not finite"
        return Point(pair, chem, param("gamma"), values, feasible, reason, metrics, extra,
                     gi, d, int(self.design_cycle[gi][d]), int(self.design_column[gi][d]))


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

    lo = np.zeros(n)
    first = simulate(group, drive, "energy_cs", lo)
    f_lo = np.nan_to_num(first.totals["dSoC_hp"], nan=1.0)
    both &= ~first.design_failures  # the sizing fails whatever λ is: nothing to shoot
    scale = CS_LAMBDA_PER_CELL * np.asarray(group.params[f"{topo}.hp.Ns"], dtype=float)
    hi = np.where(f_lo < 0, scale, -scale)
    f_hi = np.zeros(n)
    todo = np.flatnonzero(both & (np.abs(f_lo) > CS_TOLERANCE))
    unbracketed = np.zeros(n, dtype=bool)
    for _ in range(6):  # grow the bracket until ΔSoC changes sign
        if todo.size == 0:
            break
        f_hi[todo] = dsoc(hi, todo)
        same = todo[np.sign(f_hi[todo]) == np.sign(f_lo[todo])]
        # ΔSoC no longer moves with λ: the limits pin the split, the sign change is out of reach
        pinned = np.abs(f_hi[same] - f_lo[same]) <= CS_TOLERANCE
        unbracketed[same[pinned]] = True
        lo[same], f_lo[same] = hi[same], f_hi[same]
        hi[same] *= 4
        todo = same[~pinned]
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
