"""The study screen: status, progress, the live table, sweep plots and the selected design.

It is handed results as they stream in and shows them; what to load, run and when is the
app's (:mod:`hessdsl.views.tui.app`). Its layout's CSS is in app.tcss."""

from __future__ import annotations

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

PLOT_REDRAW_S = 0.25  # streamed points are drawn into the sweep plots at most this often


class StudyScreen(Screen):
    """The main screen of `hess tui`."""

    def __init__(self, show_timing: bool = True):
        super().__init__()
        self.show_timing = show_timing
        self.results: Results | None = None
        self._best: dict[tuple[str, ...], Point] = {}
        self._plots_dirty = False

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
        self.query_one(SweepTable).reset()
        self.query_one("#progress", ProgressBar).update(total=total, progress=0)
        self._set_progress_text(0, total, 0.0)
        self.show_point(None)
        self._redraw_plots()

    def progress(self, p: Progress) -> None:
        self.query_one("#progress", ProgressBar).update(total=p.total, progress=p.done)
        self._set_progress_text(p.done, p.total, p.elapsed_s)

    def add_point(self, point: Point) -> int:
        """Show a point the run has added to the results; returns the table's row count."""
        results = self.results
        table = self.query_one(SweepTable)
        names = pair_names(results, results.pairs())
        best = results.optimum(point.pair)
        old = self._best.get(point.pair)
        table.add_point(point, names[point.pair], best is point)
        if best is not None and best is not old:
            if old is not None:
                table.set_best(old, False)
            self._best[point.pair] = best
        if self.query_one(PointInfo).point is None:
            self.show_point(table.point_at_cursor())
        self._plots_dirty = True
        return table.row_count

    def finish(self, elapsed: float) -> None:
        n = len(self.results.points) if self.results else 0
        self.query_one("#progress", ProgressBar).update(total=max(n, 1), progress=max(n, 1))
        self._set_progress_text(n, n, elapsed, finished=True)
        self._redraw_plots()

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
        traces = None
        if point is not None and results is not None:
            try:
                traces = results.trace(point)
            except KeyError:
                traces = None
        for plot in self.query(TracePlot):
            plot.draw(results.time_of(point) if traces is not None else None, traces,
                      point.store_names if point is not None else ())
