"""`hess tui`: open a study, watch its sweep stream in, inspect designs, write outputs.

Threads: loading (parse, check, compile) and the sweep run in Textual thread workers; they
talk to the interface only through messages (``post_message`` is thread-safe), tagged with a
token so that a superseded load or run (file changed, objective switched, γ grid edited) is
ignored and stops at its next progress report.
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path

from textual import on, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.widgets import DataTable, Footer, Header, Label, ProgressBar, Static

from hessdsl.diagnostics import HessError, SourceCache, render_all
from hessdsl.results.store import Point, Results, pair_label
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


# -- messages from the workers ----------------------------------------------------------------

class Loaded(Message):
    def __init__(self, token: int, study, watched: list[str]):
        super().__init__()
        self.token, self.study, self.watched = token, study, watched


class LoadFailed(Message):
    def __init__(self, token: int, title: str, text: str, watched: list[str]):
        super().__init__()
        self.token, self.title, self.text, self.watched = token, title, text, watched


class RunStarted(Message):
    def __init__(self, token: int, results: Results, total: int):
        super().__init__()
        self.token, self.results, self.total = token, results, total


class PointReady(Message):
    def __init__(self, token: int, point: Point):
        super().__init__()
        self.token, self.point = token, point


class RunProgress(Message):
    def __init__(self, token: int, done: int, total: int, elapsed: float):
        super().__init__()
        self.token, self.done, self.total, self.elapsed = token, done, total, elapsed


class RunFinished(Message):
    def __init__(self, token: int, elapsed: float, error: str | None = None):
        super().__init__()
        self.token, self.elapsed, self.error = token, elapsed, error


class _Superseded(Exception):
    """Raised inside a stale run's progress callback to stop its solve early."""


def study_gammas(study) -> list[float]:
    """The γ grid of a loaded study (from its compiled design points)."""
    topo = study.compiled.groups[0].roles["topology"]
    return sorted({pt[f"{topo}.gamma"] for g in study.compiled.groups for pt in g.value_points
                   if f"{topo}.gamma" in pt})


def default_chunk(total: int) -> int:
    """Designs solved together: about 20 batches, so the table fills progressively."""
    return max(1, -(-total // 20))


class HessApp(App):
    """The study screen: status, progress, live table, sweep plots, selected design."""

    TITLE = "hess"
    CSS = """
    #status { height: 1; padding: 0 1; background: $boost; }
    #progress-row { height: 1; padding: 0 1; }
    #progress { width: 50; }
    #progress-text { padding: 0 2; }
    #main { height: 1fr; min-height: 8; }
    #table { width: 3fr; }
    #plots { width: 2fr; padding-left: 1; }
    #detail { height: 45%; min-height: 10; border-top: solid $accent; }
    #detail-left { width: 52; }
    """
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
        self.state = "idle"  # idle, loading, error, running, done
        self.error_text = ""
        self.progress_log: list[tuple[int, int]] = []
        self.stream_log: list[int] = []  # table rows after each streamed point
        self._token = 0
        self._watched: dict[str, float | None] = {}
        self._best: dict[tuple[str, str], Point] = {}
        self._plots_dirty = False
        self._run_started = 0.0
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
        self._token += 1
        self.state = "loading"
        self.sub_title = display_path(Path(self.path).resolve())
        self.query_one("#status", Static).update(f"loading {self.sub_title} …")
        self._load(self._token, self.path, self.gamma)

    @work(thread=True, exclusive=True, group="load")
    def _load(self, token: int, path: str, gamma) -> None:
        import hessdsl

        watched = [path]
        try:
            study = hessdsl.load(path, self.lib_paths, None, gamma, self.study_name)
        except HessError as err:
            title, text, watched = self._diagnose(path, err)
            self.post_message(LoadFailed(token, title, text, watched))
            return
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            self.post_message(LoadFailed(
                token, f"internal error while loading {path}",
                f"{type(err).__name__}: {err}. This is a bug; please report it.\n\n"
                + traceback.format_exc(), watched))
            return
        watched += list(getattr(study.compiled.library, "texts", {}) or {})
        self.post_message(Loaded(token, study, watched))

    def _diagnose(self, path: str, err: HessError) -> tuple[str, str, list[str]]:
        """`hess check` diagnostics of the file (all of them), else the load error's."""
        from hessdsl.compile.check import check_file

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
        return title, render_all(diags, sources), watched

    @on(LoadFailed)
    def _on_load_failed(self, msg: LoadFailed) -> None:
        if msg.token != self._token:
            return
        self._watch(msg.watched)
        self.state = "error"
        self.study = None
        self.error_text = msg.text
        self.query_one("#progress", ProgressBar).update(total=1, progress=0)
        self.query_one(ErrorPanel).show_text(msg.title, msg.text)
        self.query_one("#status", Static).update(
            f"{self.sub_title}: does not check — fix the file, it reloads on save")

    @on(Loaded)
    def _on_loaded(self, msg: Loaded) -> None:
        if msg.token != self._token:
            return
        self._watch(msg.watched)
        self.query_one(ErrorPanel).hide()
        self.error_text = ""
        self.study = msg.study
        self.objective = self.objective or msg.study.objective
        self.state = "loaded"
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
        grid = study_gammas(s)
        self.query_one("#status", Static).update(
            f"{s.name} · cycle{'s' if len(s.cycles) > 1 else ''} {cycles} · objective "
            f"{self.objective} · γ {grid_text(grid)} · {s.total_points} designs")

    # -- running ------------------------------------------------------------------------------
    def action_run(self) -> None:
        if self.study is None:
            if self.path:
                self.open(self.path)
            return
        self._token += 1
        self.state = "running"
        self._run(self._token, self.study, self.objective)

    @work(thread=True, exclusive=True, group="run")
    def _run(self, token: int, study, objective: str) -> None:
        results = study.new_results(objective)
        total = study.total_points
        self.post_message(RunStarted(token, results, total))
        t0 = time.perf_counter()

        def progress(p) -> None:
            if token != self._token:
                raise _Superseded
            self.post_message(RunProgress(token, p.done, p.total, p.elapsed_s))

        try:
            chunk = self.chunk or default_chunk(total)
            for point in study.points(objective, True, chunk, results, progress):
                if token != self._token:
                    return
                self.post_message(PointReady(token, point))
        except _Superseded:
            return
        except HessError as err:
            title, text, _ = self._diagnose(study.compiled.path, err)
            self.post_message(LoadFailed(token, title, text, [study.compiled.path]))
            return
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            self.post_message(RunFinished(token, time.perf_counter() - t0,
                                          f"{type(err).__name__}: {err}\n\n"
                                          + traceback.format_exc()))
            return
        solve = time.perf_counter() - t0
        tm = study.compiled.timings
        results.timings = {"parse": tm["parse"], "compile": tm["compile"], "solve": solve,
                           "total": tm["parse"] + tm["compile"] + solve}
        self.post_message(RunFinished(token, solve))

    @on(RunStarted)
    def _on_run_started(self, msg: RunStarted) -> None:
        if msg.token != self._token:
            return
        self.results = msg.results
        self._best = {}
        self.progress_log = []
        self.stream_log = []
        self._run_started = time.perf_counter()
        self.query_one(SweepTable).reset()
        self.query_one("#progress", ProgressBar).update(total=msg.total, progress=0)
        self._set_progress_text(0, msg.total, 0.0)
        self._update_status()
        self._show_point(None)
        self._redraw_plots()

    @on(RunProgress)
    def _on_run_progress(self, msg: RunProgress) -> None:
        if msg.token != self._token:
            return
        self.progress_log.append((msg.done, msg.total))
        self.query_one("#progress", ProgressBar).update(total=msg.total, progress=msg.done)
        self._set_progress_text(msg.done, msg.total, msg.elapsed)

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

    @on(PointReady)
    def _on_point(self, msg: PointReady) -> None:
        if msg.token != self._token or self.results is None:
            return
        results = self.results
        point = msg.point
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

    @on(RunFinished)
    def _on_run_finished(self, msg: RunFinished) -> None:
        if msg.token != self._token:
            return
        if msg.error:
            self.state = "error"
            self.error_text = msg.error
            self.query_one(ErrorPanel).show_text("internal error while solving (a bug; please "
                                                 "report it)", msg.error)
            return
        self.state = "done"
        n = len(self.results.points) if self.results else 0
        self.query_one("#progress", ProgressBar).update(total=max(n, 1), progress=max(n, 1))
        self._set_progress_text(n, n, msg.elapsed, finished=True)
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
        current = grid_text(study_gammas(self.study)) if self.study is not None else ""

        def apply(values: list[float] | None) -> None:
            if values:
                self.gamma = values
                self.open(self.path)

        self.push_screen(GammaDialog(current), apply)

    def _finished_results(self) -> Results | None:
        if self.results is None or self.state != "done":
            self.notify("no finished run yet: press r and wait for it", severity="warning")
            return None
        return self.results

    def _stem(self) -> str:
        return Path(self.path).stem if self.path else "study"

    def action_export(self) -> None:
        from hessdsl import __version__
        from hessdsl.results import export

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
        from hessdsl.views.rerun_log import write_recording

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
        from hessdsl.views.figures import study_figures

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
        if not self._watched or self.state == "loading":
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
