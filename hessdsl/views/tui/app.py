"""`hess tui`: open a study, watch its sweep stream in, inspect designs, write outputs.

Loading (parse, check, compile) and the sweep are Textual workers (``exclusive``: a new load
or run cancels the one before); their blocking part runs in daemon threads (see
:mod:`hessdsl.views.tui.runner`), so a cancelled or quitting app never waits for the solver.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from textual import on, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.reactive import reactive
from textual.widgets import DataTable, Footer, Header, Label, ProgressBar, Static

from hessdsl import __version__
from hessdsl.compile.check import check_file
from hessdsl.diagnostics import HessError, SourceCache, render_all
from hessdsl.results import export
from hessdsl.results.store import Point, Results, pair_label
from hessdsl.solve.study import Progress, Study, load
from hessdsl.views.tui.runner import Finished, in_daemon_thread, sweep
from hessdsl.views.tui.screens import (
    GammaDialog,
    SourceView,
    StudyPicker,
    display_path,
    grid_text,
)
from hessdsl.views.tui.widgets import (
    EnergyBar,
    ErrorPanel,
    PointInfo,
    SweepPlot,
    SweepTable,
    TracePlot,
    pair_names,
)

OBJECTIVES = ("energy", "tco", "energy_cs")


class State(StrEnum):
    """Where the app is: what the keys may do and what the status line says."""

    IDLE = "idle"
    LOADING = "loading"
    LOADED = "loaded"
    RUNNING = "running"
    DONE = "done"
    ERROR = "error"


@dataclass(frozen=True)
class Failure:
    """A study that does not check: its diagnostics, rendered, and the files to watch."""

    title: str
    text: str
    watched: list[str]


class HessApp(App):
    """The study screen: status, progress, live table, sweep plots, selected design."""

    state: reactive[State] = reactive(State.IDLE, init=False)

    TITLE = "hess"
    CSS_PATH = "app.tcss"
    BINDINGS = [
        Binding("r", "run", "run"),
        Binding("o", "objective", "objective"),
        Binding("g", "gamma", "γ grid"),
        Binding("e", "export", "export JSON"),
        Binding("w", "rrd_point", ".rrd point"),
        Binding("W", "rrd_sweep", ".rrd sweep"),
        Binding("f", "figures", "figures"),
        Binding("s", "source", "source"),
        Binding("q", "quit", "quit"),
    ]

    def __init__(self, path: str | None = None, *, gamma: list[float] | None = None,
                 objective: str | None = None, lib_paths=(), out_dir: str | Path = ".",
                 chunk: int | None = None, auto_run: bool = True, poll_interval: float = 1.0,
                 show_timing: bool = True, roots: list[Path] | None = None,
                 study_name: str | None = None):
        super().__init__()
        self.roots = roots
        self.study_name = study_name  # which study of the file (None: the last one)
        self.path = path
        self.gamma = gamma
        self.objective = objective
        self.lib_paths = tuple(lib_paths)
        self.out_dir = Path(out_dir)
        self.chunk = chunk
        self.auto_run = auto_run
        self.poll_interval = poll_interval
        self.show_timing = show_timing
        self.study = None
        self.results: Results | None = None
        self.error_text = ""
        self.progress_log: list[tuple[int, int]] = []
        self.stream_log: list[int] = []  # table rows after each streamed point
        self._watched: dict[str, float | None] = {}
        self._best: dict[tuple[str, str], Point] = {}
        self._plots_dirty = False
        self.last_output: Path | None = None

    # -- layout -------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield Header()
        yield Static("no study open", id="status")
        with Horizontal(id="progress-row"):
            yield ProgressBar(total=None, show_eta=False, id="progress")
            yield Label("", id="progress-text")
        yield ErrorPanel(id="errors")
        with Horizontal(id="main"):
            yield SweepTable(id="table")
            with Vertical(id="plots"):
                yield SweepPlot("J_E_kWh", "J_E [kWh] vs γ", id="plot-je")
                yield SweepPlot("J_TCO_usd", "J_TCO [USD] vs γ", id="plot-tco")
        with Horizontal(id="detail"):
            with Vertical(id="detail-left"):
                yield PointInfo(id="info")
                yield EnergyBar(id="energy")
            yield TracePlot("power [kW]", "P", 1e-3, bus=True, id="trace-power")
            yield TracePlot("SoC", "SoC", id="trace-soc")
            yield TracePlot("cell T [K]", "T", id="trace-temp")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one(SweepTable).focus()
        self.set_interval(self.poll_interval, self._poll_files)
        self.set_interval(0.25, self._redraw_if_dirty)
        if self.path is None:
            self.push_screen(StudyPicker(self.roots), self.open)
        else:
            self.open(self.path)

    # -- loading ------------------------------------------------------------------------------
    def open(self, path: str | None) -> None:
        if not path:
            return
        self.path = str(path)
        self.workers.cancel_group(self, "run")
        self.state = State.LOADING
        self.sub_title = display_path(Path(self.path).resolve())
        self.query_one("#status", Static).update(f"loading {self.sub_title} …")
        self._load(self.path, self.gamma)

    @work(exclusive=True, group="load")
    async def _load(self, path: str, gamma) -> None:
        def produce(emit) -> None:
            try:
                emit(load(path, self.lib_paths, None, gamma, self.study_name))
            except HessError as err:
                emit(self._diagnose(path, err))

        try:
            async for outcome in in_daemon_thread(produce, "hess-load"):
                if isinstance(outcome, Failure):
                    self._show_failure(outcome)
                else:
                    self._loaded(outcome)
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            self._show_failure(Failure(
                f"internal error while loading {path}",
                f"{type(err).__name__}: {err}. This is a bug; please report it.\n\n"
                + "".join(traceback.format_exception(err)), [path]))

    def _diagnose(self, path: str, err: HessError) -> Failure:
        """`hess check` diagnostics of the file (all of them), else the load error's."""
        sources = SourceCache()
        diags = list(err.diagnostics)
        watched = [path]
        try:
            _, problems, lib = check_file(path, self.lib_paths)
            sources.texts.update(lib.texts)
            watched += list(lib.texts)
            if problems:
                diags = problems + [d for d in diags if d not in problems]
        except Exception:  # noqa: BLE001 - fall back to the load error alone
            pass
        n = len(diags)
        title = f"{display_path(Path(path).resolve())}: {n} problem{'s' if n != 1 else ''}"
        return Failure(title, render_all(diags, sources), watched)

    def _show_failure(self, failure: Failure) -> None:
        self._watch(failure.watched)
        self.state = State.ERROR
        self.study = None
        self.error_text = failure.text
        self.query_one("#progress", ProgressBar).update(total=1, progress=0)
        self.query_one(ErrorPanel).show_text(failure.title, failure.text)
        self.query_one("#status", Static).update(
            f"{self.sub_title}: does not check — fix the file, it reloads on save")

    def _loaded(self, study: Study) -> None:
        self._watch([study.compiled.path, *(getattr(study.compiled.library, "texts", {}) or {})])
        self.query_one(ErrorPanel).hide()
        self.error_text = ""
        self.study = study
        self.objective = self.objective or study.objective
        self.state = State.LOADED
        self._update_status()
        if self.auto_run:
            self.action_run()

    def _update_status(self) -> None:
        s = self.study
        if s is None:
            return
        # one cycle in full; several by name only (each design's panel gives its cycle)
        cycles = ", ".join(f"{c.name} ×{c.repeat}" + (
            f" ({c.info()['distance_km']:.1f} km, {c.intervals.n} steps)"
            if len(s.cycles) == 1 else "") for c in s.cycles)
        grid = s.gamma_grid
        self.query_one("#status", Static).update(
            f"{s.name} · cycle{'s' if len(s.cycles) > 1 else ''} {cycles} · objective "
            f"{self.objective} · γ {grid_text(grid)} · {s.total_points} designs")

    # -- running ------------------------------------------------------------------------------
    def action_run(self) -> None:
        if self.study is None:
            if self.path:
                self.open(self.path)
            return
        self.state = State.RUNNING
        self._run(self.study, self.objective)

    @work(exclusive=True, group="run")
    async def _run(self, study: Study, objective: str) -> None:
        """Stream the sweep into the screen; cancelled (quit, new run, reload), it stops
        listening at once and the solver thread stops after its chunk."""
        results = study.new_results(objective)
        self._started(results, study.total_points)

        def produce(emit) -> None:
            try:
                sweep(study, objective, results, self.chunk, emit)
            except HessError as err:
                emit(self._diagnose(study.compiled.path, err))

        try:
            async for item in in_daemon_thread(produce, "hess-sweep"):
                if isinstance(item, Point):
                    self._add_point(item)
                elif isinstance(item, Progress):
                    self._progress(item)
                elif isinstance(item, Failure):
                    self._show_failure(item)
                elif isinstance(item, Finished):
                    results.timings = item.timings
                    self._finished(item.timings["solve"])
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            self.state = State.ERROR
            self.error_text = f"{type(err).__name__}: {err}\n\n" + "".join(
                traceback.format_exception(err))
            self.query_one(ErrorPanel).show_text("internal error while solving (a bug; please "
                                                 "report it)", self.error_text)

    def _started(self, results: Results, total: int) -> None:
        self.results = results
        self._best = {}
        self.progress_log = []
        self.stream_log = []
        self.query_one(SweepTable).reset()
        self.query_one("#progress", ProgressBar).update(total=total, progress=0)
        self._set_progress_text(0, total, 0.0)
        self._update_status()
        self._show_point(None)
        self._redraw_plots()

    def _progress(self, p: Progress) -> None:
        self.progress_log.append((p.done, p.total))
        self.query_one("#progress", ProgressBar).update(total=p.total, progress=p.done)
        self._set_progress_text(p.done, p.total, p.elapsed_s)

    def _set_progress_text(self, done: int, total: int, elapsed: float,
                           finished: bool = False) -> None:
        if finished:
            text = f"done: {done} design points"
            if self.show_timing:
                text += f" in {elapsed:.2f} s"
        else:
            text = f"{done}/{total} design points"
            if self.show_timing:
                eta = elapsed / done * (total - done) if done else float("nan")
                text += f" · {elapsed:.1f} s · ETA {eta:.0f} s" if done else " · ETA --"
        self.query_one("#progress-text", Label).update(text)

    def _add_point(self, point: Point) -> None:
        results = self.results
        results.points.append(point)
        table = self.query_one(SweepTable)
        names = pair_names(results, results.pairs())
        best = results.optimum(point.pair)
        old = self._best.get(point.pair)
        table.add_point(point, names[point.pair], best is point)
        if best is not None and best is not old:
            if old is not None:
                table.set_best(old, False)
            self._best[point.pair] = best
        self.stream_log.append(table.row_count)
        if self.query_one(PointInfo).point is None:
            self._show_point(table.point_at_cursor())
        self._plots_dirty = True

    def _finished(self, elapsed: float) -> None:
        self.state = State.DONE
        n = len(self.results.points) if self.results else 0
        self.query_one("#progress", ProgressBar).update(total=max(n, 1), progress=max(n, 1))
        self._set_progress_text(n, n, elapsed, finished=True)
        self._redraw_plots()

    def _redraw_if_dirty(self) -> None:
        if self._plots_dirty:
            self._redraw_plots()

    def _redraw_plots(self) -> None:
        self._plots_dirty = False
        key = self.results.key_metric() if self.results is not None else None
        for plot in self.query(SweepPlot):
            plot.draw(self.results, key)

    # -- the selected design ------------------------------------------------------------------
    @on(DataTable.RowHighlighted, "#table")
    def _on_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        # the cursor, not the event's row: a sort may have moved rows since it was posted
        self._show_point(self.query_one(SweepTable).point_at_cursor())

    @on(DataTable.HeaderSelected, "#table")
    def _on_header(self, event: DataTable.HeaderSelected) -> None:
        table = self.query_one(SweepTable)
        table.sort_by(event.column_key.value)
        self._show_point(table.point_at_cursor())

    def selected_point(self) -> Point | None:
        return self.query_one(SweepTable).point_at_cursor()

    def _show_point(self, point: Point | None) -> None:
        results = self.results
        name = ""
        if point is not None and results is not None:
            name = pair_names(results, results.pairs())[point.pair]
        cycle = results.cycle_of(point) if point is not None and results is not None else None
        self.query_one(PointInfo).show_point(point, name, cycle)
        self.query_one(EnergyBar).show_point(point)
        traces = None
        if point is not None and results is not None:
            try:
                traces = results.trace(point)
            except KeyError:
                traces = None
        for plot in self.query(TracePlot):
            plot.draw(results.time_of(point) if traces is not None else None, traces,
                      point.store_names if point is not None else ())

    # -- keys ---------------------------------------------------------------------------------
    def action_objective(self) -> None:
        current = self.objective or "energy"
        self.objective = OBJECTIVES[(OBJECTIVES.index(current) + 1) % len(OBJECTIVES)] \
            if current in OBJECTIVES else OBJECTIVES[0]
        self._update_status()
        self.notify(f"objective: {self.objective}")
        self.action_run()

    def action_source(self) -> None:
        if self.path:
            self.push_screen(SourceView(self.path))

    def action_gamma(self) -> None:
        current = grid_text(self.study.gamma_grid) if self.study is not None else ""

        def apply(values: list[float] | None) -> None:
            if values:
                self.gamma = values
                self.open(self.path)

        self.push_screen(GammaDialog(current), apply)

    def _finished_results(self) -> Results | None:
        if self.results is None or self.state != State.DONE:
            self.notify("no finished run yet: press r and wait for it", severity="warning")
            return None
        return self.results

    def _stem(self) -> str:
        return Path(self.path).stem if self.path else "study"

    def action_export(self) -> None:
        results = self._finished_results()
        if results is None:
            return
        target = self.out_dir / f"{self._stem()}_{results.objective}.json"
        export.write_atomic(target, export.json_text(results, __version__))
        self.notify(f"wrote {target}")

    def action_rrd_point(self) -> None:
        point = self.selected_point()
        if self.results is None or point is None:
            self.notify("select a design first", severity="warning")
            return
        label = pair_label(point.pair, len(point.stores))
        target = self.out_dir / f"{self._stem()}_{label}_gamma_{point.gamma:g}.rrd"
        self._write_rrd(self.results, target, [point])

    def action_rrd_sweep(self) -> None:
        results = self._finished_results()
        if results is None:
            return
        self._write_rrd(results, self.out_dir / f"{self._stem()}_{results.objective}.rrd",
                        None)

    @work(thread=True, group="outputs")
    def _write_rrd(self, results: Results, target: Path, points) -> None:
        from hessdsl.views.rerun_log import write_recording  # rerun: heavy, on demand only

        self.call_from_thread(self.notify, f"writing {target} …")
        try:
            write_recording(results, target, points)
        except Exception as err:  # noqa: BLE001 - reported, the app keeps running
            self.call_from_thread(self.notify, f"could not write {target}: {err}",
                                  severity="error")
            return
        self.last_output = target
        self.call_from_thread(self.notify, f"wrote {target}; open it with: rerun {target}")

    def action_figures(self) -> None:
        results = self._finished_results()
        if results is None or self.study is None:
            return
        self._write_figures(self.study, results, self.out_dir / f"{self._stem()}_figures")

    @work(thread=True, group="outputs")
    def _write_figures(self, study, results: Results, folder: Path) -> None:
        from hessdsl.views.figures import study_figures  # matplotlib: heavy, on demand only

        self.call_from_thread(self.notify, "drawing the figures (and a run with a lossless "
                                           "DC-DC for Fig. 5) …")
        try:
            written, _, _ = study_figures(study, folder, lib_paths=self.lib_paths,
                                          results=results)
        except Exception as err:  # noqa: BLE001 - reported, the app keeps running
            self.call_from_thread(self.notify, f"could not draw the figures: {err}",
                                  severity="error")
            return
        self.last_output = folder
        n = sum(len(v) for v in written.files.values())
        self.call_from_thread(self.notify, f"wrote {n} files to {folder}")

    # -- watching the files -------------------------------------------------------------------
    def _watch(self, paths: list[str]) -> None:
        self._watched = {p: _mtime(p) for p in dict.fromkeys(paths)}

    def _poll_files(self) -> None:
        if not self._watched or self.state == State.LOADING:
            return
        for p, seen in self._watched.items():
            if _mtime(p) != seen:
                self.notify(f"{Path(p).name} changed: reloading")
                self._watched = {}
                self.open(self.path)
                return


def _mtime(path: str) -> float | None:
    try:
        return Path(path).stat().st_mtime_ns
    except OSError:
        return None
