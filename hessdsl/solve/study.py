"""The public API: load a study, run it (outer γ/cell sweep over the vectorised inner layer),
stream finished points, get the result store. The CLI, TUI and recordings all use this."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hessdsl.compile.objective_cache import with_objective
from hessdsl.compile.objectives import Objective, parameter_value
from hessdsl.compile.study import CompiledStudy, Group, compile_study
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.lang import ast
from hessdsl.results.store import KWH, Point, Results, objective_unit
from hessdsl.solve import cycle as cycles
from hessdsl.solve.kernel import leaf
from hessdsl.solve.pmp import (
    Drive,
    Simulation,
    compiled_objective,
    drive_for,
    simulate,
    store_exists,
)

CS_TOLERANCE = 1e-4  # |ΔSoC_hp| at the end of a charge-sustaining run
CS_ITERATIONS = 30
CS_SWEEPS = 4  # several sustained stores: Gauss-Seidel sweeps where Newton did not converge
CHUNK_ELEMENTS = 20_000_000  # steps x designs solved at once (each array 160 MB at most)
TRACE_MEMORY_LIMIT = 8 * 2**30  # bytes of time traces kept for a run
CS_LAMBDA_PER_CELL = 0.1  # V per series cell: first guess of the co-state's bracket
# the results contract's totals (results-json.md): the declared objective each reports, and
# the unit it is reported in; a topology without one reports NaN
CONTRACT_TOTALS = {"J_E_kWh": ("energy", KWH), "J_TCO_usd": ("tco", 1.0)}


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
    def part(values: dict) -> dict:
        return {k: (v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (group.n,) else v)
                for k, v in values.items()}

    return replace(group, params=part(group.params), kernel_params=part(group.kernel_params),
                   value_points=[group.value_points[i] for i in idx])


def concatenate(parts: list[Group]) -> Group:
    """Groups with the same generated code as one group over all their designs."""
    first = parts[0]
    if len(parts) == 1:
        return first

    def joined(which) -> dict:
        out = {}
        for k, v in which(first).items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (first.n,):
                out[k] = np.concatenate([which(p)[k] for p in parts])
            else:
                out[k] = v
        return out

    return replace(first, params=joined(lambda g: g.params),
                   kernel_params=joined(lambda g: g.kernel_params),
                   value_points=[pt for p in parts for pt in p.value_points])


class Study:
    """A compiled study plus its cycles: run it as often as you like, any objective."""

    def __init__(self, compiled: CompiledStudy):
        self.compiled = compiled
        self.minimiser = "auto"  # or "numeric": every objective minimised numerically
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
    def objective(self) -> Objective:
        """What the study minimises (its `objective`, or the one it was loaded with)."""
        return self.compiled.objective

    def objectives(self) -> dict[str, Objective]:
        """Every objective this study can minimise, by name (see CompiledStudy.objectives)."""
        return self.compiled.objectives()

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

    def batches(self, objective: Objective | str | None = None) -> list[Batch]:
        """The designs in solving order: groups with the same compiled code (e.g. the three
        chemistry pairs) and the same cycle are solved together, with the generated functions
        of ``objective`` (None: the study's)."""
        groups = self.compiled.groups
        objective = self.compiled.objective_named(objective)
        return [Batch(with_objective(concatenate([groups[gi] if len(idx) == groups[gi].n
                                                  else subset(groups[gi], idx)
                                                  for gi, idx in parts]), objective),
                      np.concatenate([np.column_stack([np.full(len(idx), gi), idx])
                                      for gi, idx in parts]), c)
                for c, parts in self._batch_plan()]

    def points(self, objective: Objective | str | None = None, keep_traces: bool = False,
               chunk: int | None = None, results: Results | None = None,
               on_progress: Callable[[Progress], None] | None = None,
               executor=None, chunk_seconds: float | None = None) -> Iterator[Point]:
        """Yield design points as they finish, a batch (see :meth:`batches`) at a time,
        ``chunk`` designs at once.

        ``chunk_seconds`` (in process, without ``chunk``) sizes the chunks from the measured
        rate so that each takes about that long (the first of a batch is one design): a
        caller that stops iterating between chunks (the TUI cancelling) is answered quickly.
        ``executor`` (e.g. hessdsl.solve.executors.DaskExecutor) solves the chunks elsewhere
        and yields them as they complete, in any order; None solves them here, in order."""
        objective = self.compiled.objective_named(objective)
        t0 = time.perf_counter()
        done, total = 0, self.total_points
        groups = self.compiled.groups
        if keep_traces:
            self._check_trace_memory()

        def chunks():  # (designs, their (group, design) indices, cycle index), in order
            for batch in self.batches(objective):
                # bounded memory: the motor-power arrays are steps x designs per chunk
                steps = self.cycles[batch.cycle].intervals.n
                most = chunk or min(batch.group.n, max(1, CHUNK_ELEMENTS // steps))
                timed = chunk is None and chunk_seconds is not None
                size, start = (1 if timed else most), 0
                while start < batch.group.n:
                    idx = np.arange(start, min(batch.group.n, start + size))
                    part = subset(batch.group, idx) if len(idx) != batch.group.n \
                        else batch.group
                    began = time.perf_counter()
                    yield part, batch.members[idx], batch.cycle
                    start += len(idx)
                    if timed:  # from the rate of this chunk (solved before the next request)
                        took = max(time.perf_counter() - began, 1e-9)
                        size = min(most, max(1, int(chunk_seconds * len(idx) / took)))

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
                yield self._point(int(gi), groups[gi], part, sim, drive, j, int(d), lam,
                                  objective)
            done += len(where)
            if on_progress is not None:
                on_progress(Progress(done, total, time.perf_counter() - t0))

    def drive(self, part: Group, c: int) -> Drive:
        """The vehicle's demand for designs ``part`` on cycle ``c``."""
        cyc = self.cycles[c]
        return drive_for(part, cyc.intervals, cyc.samples.distance_m)

    def _check_trace_memory(self) -> None:
        traces = max(len(g.contract.stores) * 6 + 5 for g in self.compiled.groups)
        need = sum(cyc.intervals.n * n * 8 * traces
                   for cyc, n in zip(self.cycles, self.designs_per_cycle, strict=True))
        if need > TRACE_MEMORY_LIMIT:
            raise HessError(Diagnostic(
                self.compiled.study.entry.node.span,
                f"time traces of {self.total_points} designs need {need / 2**30:.1f} GiB "
                f"(limit {TRACE_MEMORY_LIMIT / 2**30:.0f} GiB)",
                ("run without traces, on fewer design points, or on a shorter cycle",)))

    def new_results(self, objective: Objective | str | None = None) -> Results:
        """An empty result store for this study (fill it with :meth:`points`)."""
        return Results(self.name, self.compiled.path, self.compiled.objective_named(objective),
                       [c.info() for c in self.cycles],
                       times=[np.asarray(c.intervals.t0) for c in self.cycles])

    def store_traces(self, results: Results, sim: Simulation, where: np.ndarray,
                     c: int) -> None:
        """Copy a chunk's traces into the store's arrays of cycle ``c``, a column per design."""
        columns = np.array([self.design_column[gi][d] for gi, d in where])
        if c not in results.traces:
            results.traces[c] = {k: np.zeros((self.cycles[c].intervals.n,
                                              self.designs_per_cycle[c])) for k in sim.traces}
        store = results.traces[c]
        if np.array_equal(columns, np.arange(columns[0], columns[0] + len(columns))):
            # consecutive: a plain copy, which numpy runs without the GIL (the first chunk
            # faults in all the trace memory: the TUI's event loop keeps running meanwhile)
            columns = slice(columns[0], columns[0] + len(columns))
        for k, v in sim.traces.items():
            store[k][:, columns] = v

    def run(self, objective: Objective | str | None = None, keep_traces: bool = False,
            chunk: int | None = None,
            on_progress: Callable[[Progress], None] | None = None,
            on_point: Callable[[Point], None] | None = None, executor=None) -> Results:
        objective = self.compiled.objective_named(objective)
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
        results.timings = self.timings(time.perf_counter() - t0)
        return results

    def timings(self, solve_s: float) -> dict[str, float]:
        """Seconds of a run that solved for ``solve_s``: parse, compile, solve and total."""
        parse, compile_s = self.compiled.timings["parse"], self.compiled.timings["compile"]
        return {"parse": parse, "compile": compile_s, "solve": solve_s,
                "total": parse + compile_s + solve_s}

    @property
    def gamma_grid(self) -> list[float]:
        """The distinct values of the topology's γ over the study's designs, ascending."""
        topo = self.compiled.groups[0].roles["topology"]
        return sorted({pt[f"{topo}.gamma"] for g in self.compiled.groups
                       for pt in g.value_points if f"{topo}.gamma" in pt})

    def _sweep_labels(self, group: Group, values: dict) -> list[str]:
        """Labels of the sweeps other than γ and the stores' cells (e.g. 'cycle=UDDS',
        'E_tot=75 kW*h'): each combination has its own optimum."""
        topo = group.roles["topology"]
        out = []
        for s in self.compiled.study.sweeps:
            if s.kind == "class" and not any(s.path.startswith(st.path + ".")
                                             for st in group.contract.stores):
                out.append(f"{s.path.rsplit('.', 1)[-1]}={group.labels[s.path]}")
            elif s.kind == "value" and s.path != f"{topo}.gamma" and s.path in values:
                label = dict(zip(s.values, s.labels, strict=True)).get(values[s.path])
                unit = f" {s.unit}" if getattr(s, "unit", None) else ""
                out.append(f"{s.path.rsplit('.', 1)[-1]}={label}{unit}")
        return out

    # -- inner problem per objective
    def _solve(self, group: Group, drive: Drive, objective: Objective, keep_traces: bool):
        return solve_group(group, drive, objective, keep_traces, self.minimiser)

    def _point(self, gi, group: Group, part: Group, sim: Simulation, drive: Drive, j: int,
               d: int, lam, objective: Objective) -> Point:
        contract = group.contract
        P = part.params
        tot = {k: float(v[j]) for k, v in sim.totals.items()}

        def param(name, default=float("nan")):
            v = P.get(name)
            if v is None:
                return default
            return v if isinstance(v, str) else float(np.asarray(v)[j] if np.ndim(v) else v)

        d_c = drive.distance_m
        value = parameter_value(P, j)
        declared = {o.name: o for o in group.objectives.values() if not o.written}
        contract_totals = {
            key: declared[name].total(tot[f"J_{name}"], value, d_c) / unit
            if name in declared else float("nan")
            for key, (name, unit) in CONTRACT_TOTALS.items()}
        J = objective.total(tot[f"J_{objective.key}"], value, d_c)
        stores = contract.stores
        exists = {s.name: param(s.var("strings")) > 0 for s in stores}

        def per_store(key, value):
            return {key.format(s.name): value(s) for s in stores}

        mass = param(contract.mass[0]) if contract.mass else \
            sum(param(s.var("m_store")) for s in stores)
        metrics = {
            **contract_totals, "J": J / objective_unit(objective)[1],
            **per_store("E_ec_{}_kWh", lambda s: tot[f"E_ec_{s.name}"] / KWH),
            **per_store("E_t_{}_kWh", lambda s: tot[f"E_t_{s.name}"] / KWH),
            "E_shaft_kWh": tot["E_shaft"] / KWH, "E_em_kWh": tot["E_em"] / KWH,
            "E_loss_em_kWh": tot["E_loss_em"] / KWH,
            "E_loss_dc_kWh": sum(tot[f"E_loss_{leaf(c)}"] for c in contract.converters) / KWH,
            **per_store("E_loss_{}_kWh", lambda s: tot[f"E_loss_{s.name}"] / KWH),
            "mass_cells_kg": mass,
            **{k: v for s in stores for k, v in (
                (f"Ns_{s.name}", param(s.var("series")) if exists[s.name] else 0),
                (f"Np_{s.name}", param(s.var("strings"))))},
            **per_store("dSoC_{}", lambda s: tot[f"dSoC_{s.name}"]),
            **per_store("delta_{}", lambda s: tot[f"delta_{s.name}"]),
            **per_store("T_peak_{}_K", lambda s: tot[f"T_peak_{s.name}"]),
        }
        extra = {"E_conv_abs_kWh": sum(tot[f"E_abs_{leaf(c)}"] for c in contract.converters)
                 / KWH, "converters": float(len(contract.converters)),
                 **{f"E_loss_{leaf(c)}_kWh": tot[f"E_loss_{leaf(c)}"] / KWH
                    for c in contract.converters},
                 **per_store("E_abs_{}_kWh", lambda s: tot[f"E_abs_{s.name}"] / KWH),
                 **per_store("E_{}_kWh", lambda s: param(s.var("E_store")) / KWH),
                 "P_design_kW": param(f"{contract.topology}.P_design") / 1e3,
                 "design_constraints_ok": float(not sim.design_failures[j])}
        covered = design_power(group)
        if covered is not None:
            extra["P_avail_kW"] = param(covered) / 1e3
        if lam is not None:  # the shot co-states: lam_V, and per store where several
            row = np.ravel(lam[j])
            extra["lam_V"] = float(row[0])
            if row.size > 1:
                held = compiled_objective(group, objective).stores(contract, group.params)
                extra.update({f"lam_{s.name}_V": float(x) for s, x in zip(held, row,
                                                                           strict=True)})
        info = store_info(group)
        values = dict(part.value_points[j])
        pair = (*[s["cell"] for s in info], *self._sweep_labels(group, values))
        feasible, reason = bool(sim.feasible[j]), sim.reasons[j]
        bad = [k for k, v in metrics.items() if not np.isfinite(v) and k != "J_TCO_usd"]
        undefined = [k for k in ("J_TCO_usd", "J") if not np.isfinite(metrics[k])]
        if feasible and (bad or (d_c > 0 and undefined)):
            feasible = False
            reason = f"numerical failure: {(bad or undefined)[0]} is not finite"
        gamma = param(f"{contract.topology}.gamma", None)
        return Point(pair, tuple(s["chemistry"] for s in info), gamma, values, feasible, reason,
                     metrics, extra, gi, d, int(self.design_cycle[gi][d]),
                     int(self.design_column[gi][d]), contract.cls, tuple(info))


def design_power(group: Group) -> str | None:
    """The design-constraint parameter of the topology bounded below by its P_design (the
    power the stores can deliver on the bus), if it declares one."""
    demand = f"{group.contract.topology}.P_design"
    for v in group.flat.variables.values():
        if v.is_parameter and isinstance(v.min, ast.Ref) and v.min.name == (demand,):
            return v.name
    return None


def store_info(group: Group) -> list[dict]:
    """Name, class, cell (the class of its subcomponent) and chemistry (that subcomponent's
    String parameters) of every store, as the JSON lists them."""
    out = []
    for s in group.contract.stores:
        parts = [p for p in group.flat.components if p.startswith(s.path + ".")
                 and "." not in p[len(s.path) + 1:]]
        text = [str(group.params[v.name]) for v in group.flat.variables.values()
                if v.base_type == "String" and v.is_parameter and ".".join(v.owner) in parts]
        out.append({"name": s.name, "class": s.cls,
                    "cell": "+".join(leaf(group.flat.components[p]) for p in parts) or leaf(s.cls),
                    "chemistry": "+".join(text)})
    return out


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

    def dsoc(lam, idx):
        sim = simulate(subset(group, idx), _drive_subset(drive, idx), objective, lam[idx],
                       minimiser=minimiser)
        return np.nan_to_num(sim.totals[swing], nan=1.0)

    first = simulate(group, drive, objective, np.zeros(n), minimiser=minimiser)
    both &= ~first.design_failures  # the sizing fails whatever λ is: nothing to shoot
    scale = CS_LAMBDA_PER_CELL * np.asarray(group.params[held.var("series")], dtype=float)
    lam, unbracketed = shoot_costate(dsoc, np.zeros(n),
                                     np.nan_to_num(first.totals[swing], nan=1.0), scale, both)
    sim = simulate(group, drive, objective, lam, keep_traces, minimiser)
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

    def swing(lam, idx):
        sim = simulate(subset(group, idx), _drive_subset(drive, idx), objective, lam[idx],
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
    sim = simulate(group, drive, objective, lam, keep_traces, minimiser)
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
