"""The public API: load a study, run it (outer γ/cell sweep over the vectorised inner layer),
stream finished points, get the result store. The CLI, TUI and recordings all use this."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hessdsl.compile.check import check_file
from hessdsl.compile.cycle import DriveCycle, cycle_settings, load_cycle, setting_spans
from hessdsl.compile.kernel_parts import leaf
from hessdsl.compile.objective_cache import with_objective
from hessdsl.compile.objectives import Objective, parameter_value
from hessdsl.compile.study import CompiledStudy, Group, compile_study
from hessdsl.diagnostics import Diagnostic, HessError, Located
from hessdsl.lang import ast
from hessdsl.results.store import KWH, Point, Results, objective_unit
from hessdsl.solve.designs import Batch, Progress, concatenate, subset
from hessdsl.solve.pmp import Drive, Simulation, compiled_objective, drive_for
from hessdsl.solve.sustaining import solve_group

CHUNK_ELEMENTS = 20_000_000  # steps x designs solved at once (each array 160 MB at most)
TRACE_MEMORY_LIMIT = 8 * 2**30  # bytes of time traces kept for a run
# the results contract's totals (results-json.md): the declared objective each reports, and
# the unit it is reported in; a topology without one reports NaN
CONTRACT_TOTALS = {"J_E_kWh": ("energy", KWH), "J_TCO_usd": ("tco", 1.0)}
METHODS = ("pmp", "dp")  # the power splits Study.run solves by


@dataclass(frozen=True)
class LoadedWith:
    """What a study was loaded with: its variants are loaded the same way."""

    lib_paths: tuple = ()
    objective: str | None = None
    gamma: list[float] | None = None
    study_name: str | None = None
    overrides: dict[str, list[float]] | None = None


class Study:
    """A compiled study plus its cycles: run it as often as you like, any objective."""

    def __init__(self, compiled: CompiledStudy, loaded_with: LoadedWith | None = None):
        self.compiled = compiled
        self.loaded_with = loaded_with or LoadedWith(study_name=compiled.name)
        self.minimiser = "auto"  # or "numeric": every objective minimised numerically
        # per group index: what every point of the group reports alike (_point)
        self._group_facts: dict[int, tuple] = {}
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
            spans = setting_spans(group.flat, group.roles, compiled.study.sweeps)
            for d, settings in enumerate(cycle_settings(group.flat, group.params, group.roles,
                                                        group.n)):
                if settings not in known:
                    known[settings] = len(self.cycles)
                    self.cycles.append(load_cycle(settings, spans))
                    count.append(0)
                ids[d] = known[settings]
            columns = np.empty(group.n, dtype=int)
            for c in sorted(set(ids.tolist())):  # np.unique imports numpy.ma: 11 ms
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
        reused = 0
        for part, where, c, drive, sim, lam in stream:
            reused += sim.reused
            if results is not None:
                results.reused = reused
                for use in sim.kernels:
                    results.count_kernel(use)
            if results is not None and keep_traces:
                self.store_traces(results, sim, where, c)
            for j in range(len(where)):
                gi, d = where[j]
                yield self._point(int(gi), groups[gi], part, sim, drive, j, int(d), lam,
                                  objective)
            done += len(where)
            if on_progress is not None:
                on_progress(Progress(done, total, time.perf_counter() - t0, reused))

    def drive(self, part: Group, c: int, every_output: bool = False) -> Drive:
        """The vehicle's demand for designs ``part`` on cycle ``c`` (``every_output``: each
        of the vehicle's outputs per interval, not only the demand: see drive_for)."""
        cyc = self.cycles[c]
        return drive_for(part, cyc.intervals, cyc.samples.distance_m, every_output)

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

    def traces(self, point: Point, objective: Objective | str | None = None
               ) -> dict[str, np.ndarray]:
        """The time traces of one design point, as :meth:`Results.trace` gives them from a
        run that kept them: its design solved again alone, on the same code path (with its
        co-states shot again), so that a sweep need not keep the traces of every design
        (the TUI shows those of the selected one)."""
        objective = self.compiled.objective_named(objective)
        part = with_objective(subset(self.compiled.groups[point.group],
                                     np.array([point.index])), objective)
        c = int(self.design_cycle[point.group][point.index])
        sim, _ = self._solve(part, self.drive(part, c), objective, True)
        return {k: np.asarray(v[:, 0], dtype=float) for k, v in sim.traces.items()}

    def run(self, objective: Objective | str | None = None, keep_traces: bool = False,
            chunk: int | None = None,
            on_progress: Callable[[Progress], None] | None = None,
            on_point: Callable[[Point], None] | None = None, executor=None,
            method: str = "pmp", overrides: dict[str, list[float]] | None = None) -> Results:
        """Solve every design by ``method`` (one of :data:`METHODS`: PMP streamed a chunk at
        a time through :meth:`points`, here or on ``executor``; or dynamic programming,
        :func:`hessdsl.solve.dp.solve_dp` at its default grid, in process: no executor, chunk
        or numeric minimiser, which only PMP has) into a result store. ``overrides`` runs the
        variant :meth:`with_overrides` loads instead."""
        if overrides:
            return self.with_overrides(overrides).run(objective, keep_traces, chunk,
                                                      on_progress, on_point, executor, method)
        if method not in METHODS:
            raise ValueError(f"unknown method '{method}': one of {', '.join(METHODS)}")
        if method == "dp":
            if executor is not None:
                raise ValueError("dynamic programming runs in process only: no executor")
            if chunk is not None:
                raise ValueError("dynamic programming solves in its own batches: no chunk")
            if self.minimiser != "auto":
                raise ValueError(f"dynamic programming has no per-step minimiser: "
                                 f"minimiser '{self.minimiser}' is PMP's")
            from hessdsl.solve.dp import solve_dp  # DP's modules: 14 ms of every PMP run

            results = solve_dp(self, None, objective, keep_traces=keep_traces,
                               on_progress=on_progress)
            for p in results.points if on_point is not None else ():
                on_point(p)
            return results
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

    def with_overrides(self, overrides: dict[str, list[float]]) -> Study:
        """The same study loaded again with ``overrides`` (dotted path -> SI values) on top of
        those it was loaded with: a variant to compare with (e.g. :meth:`lossless`)."""
        w = self.loaded_with
        merged = {**(w.overrides or {}), **overrides}
        return load(self.compiled.path, w.lib_paths, w.objective, w.gamma, w.study_name,
                    merged)

    def lossless(self) -> Study:
        """The variant with every converter lossless, at the parameter bound its own
        equations say removes its loss (hessdsl.compile.lossless; paper Fig. 5's twin)."""
        # SymPy expands the converters' equations: only on this cold path, not on every load
        from hessdsl.compile.lossless import lossless_values

        group = self.compiled.groups[0]
        values = lossless_values(group.flat, group.contract.converters)
        return self.with_overrides({name: [v] for name, v in values.items()})

    @property
    def path(self) -> str:
        """The study's file."""
        return self.compiled.path

    def source_files(self) -> list[str]:
        """The study's file and every library file it was compiled from (to watch)."""
        return [self.compiled.path, *(getattr(self.compiled.library, "texts", {}) or {})]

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
            if isinstance(v, np.ndarray):
                return float(v[j] if v.ndim else v)
            return v if isinstance(v, str) else float(v)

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
        if gi not in self._group_facts:
            self._group_facts[gi] = deliverable_power(group), store_info(group)
        covered, info = self._group_facts[gi]
        if covered is not None:
            extra["P_deliverable_kW"] = param(covered) / 1e3
        if lam is not None:  # the shot co-states: lam_V, and per store where several
            row = np.ravel(lam[j])
            extra["lam_V"] = float(row[0])
            if row.size > 1:
                held = compiled_objective(group, objective).stores(contract, group.params)
                extra.update({f"lam_{s.name}_V": float(x) for s, x in zip(held, row,
                                                                           strict=True)})
        values = dict(part.value_points[j])
        pair = (*[s["cell"] for s in info], *self._sweep_labels(group, values))
        feasible, reason = bool(sim.feasible[j]), sim.reasons[j]
        bad = [k for k, v in metrics.items() if not math.isfinite(v) and k != "J_TCO_usd"]
        undefined = [k for k in ("J_TCO_usd", "J") if not math.isfinite(metrics[k])]
        if feasible and (bad or (d_c > 0 and undefined)):
            feasible = False
            reason = f"numerical failure: {(bad or undefined)[0]} is not finite"
        gamma = param(f"{contract.topology}.gamma", None)
        return Point(pair, tuple(s["chemistry"] for s in info), gamma, values, feasible, reason,
                     metrics, extra, gi, d, int(self.design_cycle[gi][d]),
                     int(self.design_column[gi][d]), contract.cls, tuple(info),
                     reason.diagnostic if isinstance(reason, Located) else None)


def deliverable_power(group: Group) -> str | None:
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


def load(path: str | Path, lib_paths=(), objective: str | None = None,
         gamma: list[float] | None = None, study_name: str | None = None,
         overrides: dict[str, list[float]] | None = None) -> Study:
    """Parse, check and compile a study file (compiled code is cached on disk).

    ``gamma`` replaces the study's γ grid; ``overrides`` sweeps (or fixes) any other
    parameter by its dotted path, in SI units, e.g. {"hess.dcdc.eta": [1.0]}."""
    return Study(compile_study(str(path), lib_paths, objective, gamma, study_name, overrides),
                 LoadedWith(tuple(lib_paths), objective, gamma, study_name, overrides))


def problems(path: str | Path, lib_paths=()) -> tuple[list[Diagnostic], dict[str, str]]:
    """What `hess check` finds in a study file, and the library texts it read (path -> text):
    why a study does not load, with every file to watch for the fix."""
    _, found, lib = check_file(str(path), lib_paths)
    return found, lib.texts
