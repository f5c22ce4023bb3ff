"""The study screen: status, progress, the live table, sweep plots and the selected design.

It is handed results as they stream in and shows them; what to load, run and when is the
app's (:mod:`hessdsl.views.tui.app`). Its layout's CSS is in app.tcss."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Label, ProgressBar, Static

from hessdsl.results.store import Point, Results
from hessdsl.solve.study import Progress
from hessdsl.views.tui.widgets import (
    EnergyBar,
    ErrorPanel,
    PointInfo,
    SweepPlot,
    SweepTable,
    TracePlot,
    pair_names,
)

PLOT_REDRAW_S = 1.0  # streamed points are drawn into the sweep plots at most this often
# streamed points reach the table at most this often: each row added redraws the table (40 ms
# for the paper study's), so a row per point kept a core busy and a value edit's 303 new rows
# took 7 s to show instead of 1.5
TABLE_FLUSH_S = 0.5


class StudyScreen(Screen):
    """The main screen of `hess tui`."""

    def __init__(self, traces_of: Callable[[Point], dict[str, np.ndarray]],
                 show_timing: bool = True):
        super().__init__()
        self.traces_of = traces_of  # a design point's time traces (the app solves them)
        self.show_timing = show_timing
        self.results: Results | None = None
        self._best: dict[tuple[str, ...], Point] = {}
        self._plots_dirty = False
        self._pending: list[Point] = []  # streamed, not in the table yet
        self._flushed = 0.0  # perf_counter of the last rows added
        self.stream_log: list[int] = []  # table rows after each streamed point
        self._traced: tuple | None = None  # (point, results) whose traces are drawn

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
        self.set_interval(PLOT_REDRAW_S, self._redraw_if_dirty)
        self.set_interval(TABLE_FLUSH_S, self.flush)

    # -- what the app hands over --------------------------------------------------------------
    def show_status(self, text: str) -> None:
        self.query_one("#status", Static).update(text)

    def show_failure(self, title: str, text: str) -> None:
        self.query_one("#progress", ProgressBar).update(total=1, progress=0)
        self.query_one(ErrorPanel).show_text(title, text)

    def hide_errors(self) -> None:
        self.query_one(ErrorPanel).hide()

    def start(self, results: Results, total: int) -> None:
        """A new run: an empty table filled by :meth:`add_point`."""
        self.results = results
        self._best = {}
        self._pending, self.stream_log = [], []
        self.query_one(SweepTable).reset()
        self.query_one("#progress", ProgressBar).update(total=total, progress=0)
        self._set_progress_text(0, total, 0.0)
        self.show_point(None)
        self._redraw_plots()

    def progress(self, p: Progress) -> None:
        self.query_one("#progress", ProgressBar).update(total=p.total, progress=p.done)
        self._set_progress_text(p.done, p.total, p.elapsed_s)

    def add_point(self, point: Point) -> None:
        """Show a point the run has added to the results: in the table now, if no rows were
        added for :data:`TABLE_FLUSH_S`, else with the next :meth:`flush`."""
        self._pending.append(point)
        self._plots_dirty = True
        if time.perf_counter() - self._flushed >= TABLE_FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Add the points streamed since the last flush to the table, best marks updated."""
        if not self._pending:
            return
        results, pending, self._pending = self.results, self._pending, []
        table = self.query_one(SweepTable)
        names = pair_names(results, results.pairs())
        for point in pending:
            best = results.optimum(point.pair)
            old = self._best.get(point.pair)
            table.add_point(point, names[point.pair], best is point)
            if best is not None and best is not old:
                if old is not None:
                    table.set_best(old, False)
                self._best[point.pair] = best
            self.stream_log.append(table.row_count)
        if self.query_one(PointInfo).point is None:
            self.show_point(table.point_at_cursor())
        self._flushed = time.perf_counter()

    def finish(self, elapsed: float) -> None:
        self.flush()
        n = len(self.results.points) if self.results else 0
        self.query_one("#progress", ProgressBar).update(total=max(n, 1), progress=max(n, 1))
        self._set_progress_text(n, n, elapsed, finished=True)
        self._redraw_plots()

    def _set_progress_text(self, done: int, total: int, elapsed: float,
                           finished: bool = False) -> None:
        if finished:
            text = f"done: {done} design points"
            if self.show_timing:  # like the time, it depends on the runs before
                text += f" in {elapsed:.2f} s"
                if self.results is not None and self.results.reused:
                    text += f" ({self.results.reused} read back: solved before)"
                if self.results is not None and self.results.kernels:
                    runs: dict[str, int] = {}  # by kernel, whatever the scalar one's reason
                    for (kernel, _), n in self.results.kernels.items():
                        runs[kernel] = runs.get(kernel, 0) + n
                    text += " · kernel: " + ", ".join(f"{k} {n}" for k, n in runs.items()) + \
                        " design runs"
        else:
            text = f"{done}/{total} design points"
            if self.show_timing:
                eta = elapsed / done * (total - done) if done else float("nan")
                text += f" · {elapsed:.1f} s · ETA {eta:.0f} s" if done else " · ETA --"
        self.query_one("#progress-text", Label).update(text)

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
        self.show_point(self.query_one(SweepTable).point_at_cursor())

    @on(DataTable.HeaderSelected, "#table")
    def _on_header(self, event: DataTable.HeaderSelected) -> None:
        table = self.query_one(SweepTable)
        table.sort_by(event.column_key.value)
        self.show_point(table.point_at_cursor())

    def selected_point(self) -> Point | None:
        return self.query_one(SweepTable).point_at_cursor()

    def show_point(self, point: Point | None) -> None:
        results = self.results
        name = ""
        if point is not None and results is not None:
            name = pair_names(results, results.pairs())[point.pair]
        cycle = results.cycle_of(point) if point is not None and results is not None else None
        self.query_one(PointInfo).show_point(point, name, cycle)
        self.query_one(EnergyBar).show_point(point)
        if self._traced is not None and self._traced[0] is point and \
                self._traced[1] is results:
            return  # its traces are drawn (rows streaming in move the cursor's row again)
        self._traced = (point, results)
        traces = None
        if point is not None and results is not None:
            traces = self.traces_of(point)
        for plot in self.query(TracePlot):
            plot.draw(results.time_of(point) if traces is not None else None, traces,
                      point.store_names if point is not None else ())
