"""The widgets of the study screen; each one draws from the result store only."""

from __future__ import annotations

import math

import numpy as np
from rich.text import Text
from textual.containers import VerticalScroll
from textual.widgets import DataTable, Static
from textual_plotext import PlotextPlot

from hessdsl.diagnostics import render
from hessdsl.lang.highlight import rich_text
from hessdsl.results.store import Point, Results, efficiencies, store_efficiency
from hessdsl.views.tables import THROUGH

PLOT_COLORS = ("cyan", "orange", "green", "magenta", "red", "blue")
BREAKDOWN = (("E_shaft_kWh", "E_shaft", "blue"), ("E_loss_em_kWh", "E_loss_em", "dark_orange"),
             ("E_loss_dc_kWh", "E_loss_dc", "green"))
STORE_COLORS = ("red", "magenta", "yellow", "cyan")


def breakdown(point: Point) -> tuple[tuple[str, str, str], ...]:
    """The energy breakdown of a design: shaft, motor and converter losses, each store's loss
    (stores in reverse order: the paper's hp, he)."""
    stores = list(reversed(point.store_names))
    return BREAKDOWN + tuple((f"E_loss_{s}_kWh", f"E_loss_{s}", STORE_COLORS[k % 4])
                             for k, s in enumerate(stores))


def short_reason(point: Point) -> str:
    """A design's reason without the model line it cites (the detail panel shows that)."""
    return point.why.message if point.why is not None else point.reason or ""


def reason_text(point: Point) -> str:
    """Why a design is infeasible: a reason that cites a line of the model rendered as every
    diagnostic is (path:line:col, the line, a caret), any other as it is."""
    return render(point.why) if point.why is not None else f"infeasible: {point.reason}"


def pair_names(results: Results | None, pairs) -> dict:
    """Short labels of the combinations: 'NCA-NMC' when chemistries tell the cell pairs apart,
    else the cell names; labels of other swept values follow ('NCA-NMC E_tot=75 kWh')."""
    chem = {}
    for pair in pairs:
        pts = results.points_of(pair) if results is not None else []
        chem[pair] = " ".join(["-".join(pts[0].chemistry), *pair[len(pts[0].stores):]]) \
            if pts else None
    if None not in chem.values() and len(set(chem.values())) == len(chem):
        return chem
    cells = {pair: results.cells_in(pair) if results is not None else 2 for pair in pairs}
    return {pair: " ".join(["+".join(pair[:cells[pair]]), *pair[cells[pair]:]])
            for pair in pairs}


def _num(x, spec: str) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else format(float(x), spec)


class Cell:
    """A table cell that renders as text and sorts by its value (None sorts last)."""

    __slots__ = ("value", "text")

    def __init__(self, value, text: str, style: str = ""):
        self.value = value
        self.text = Text(text, style=style, justify="right" if value is not None and
                         not isinstance(value, str) else "left")

    def sort_key(self):
        v = self.value
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return (2, 0)
        return (0, v) if not isinstance(v, str) else (1, v)

    def __rich__(self) -> Text:
        return self.text

    def __str__(self) -> str:
        return self.text.plain


def columns(stores: list[str]) -> list[tuple[str, str]]:
    """(key, label) of the table's columns, the per-store ones named by the stores."""
    return [("pair", "pair"), ("gamma", "γ"), ("feasible", "feasible"), ("J_E", "J_E kWh"),
            ("J_TCO", "J_TCO USD"), ("mass", "cells kg"),
            *[(f"dSoC_{s}", f"ΔSoC {s}") for s in stores],
            *[(f"eff_{s}", f"η {s}") for s in stores], ("eff_dc", "η dc"), ("eff_em", "η em"),
            ("note", "note")]


def row_cells(point: Point, pair_name: str, best: bool) -> list[Cell]:
    m = point.metrics
    ok = point.feasible
    style = "" if ok else "dim"
    eff = efficiencies(point) if ok else {}

    def metric(key, spec):
        v = m.get(key) if ok else None
        return Cell(v, _num(v, spec), style)

    def ratio(key):
        v = eff.get(key)
        return Cell(v, _num(v, ".4f"), style)

    def store(name):  # marked where it is the throughput efficiency (store_efficiency)
        v, through = store_efficiency(eff, name)  # none where infeasible (eff is empty)
        return Cell(v, _num(v, ".4f") + (THROUGH if through and v is not None else ""), style)

    feasible = Cell("★ best" if best else ("yes" if ok else "no"), "★ best" if best else
                    ("yes" if ok else "no"), "bold yellow" if best else style)
    gamma = "-" if point.gamma is None else f"{point.gamma:g}"
    stores = point.store_names
    return [Cell(pair_name, pair_name, style), Cell(point.gamma, gamma, style),
            feasible, metric("J_E_kWh", ".5f"), metric("J_TCO_usd", ".1f"),
            Cell(m["mass_cells_kg"], _num(m["mass_cells_kg"], ".1f"), style),
            *[metric(f"dSoC_{s}", ".4f") for s in stores], *[store(s) for s in stores],
            ratio("eff_dc"), ratio("eff_em"),
            Cell(short_reason(point), short_reason(point), style)]


def row_key(point: Point) -> str:
    return f"{point.group}:{point.index}"


class SweepTable(DataTable):
    """Every finished design point; click a header to sort by it (again: reversed)."""

    DEFAULT_CSS = "SweepTable { height: 1fr; }"

    def __init__(self, **kwargs):
        super().__init__(cursor_type="row", zebra_stripes=True, **kwargs)
        self.points: dict[str, Point] = {}
        self.sorted_by: tuple[str, bool] | None = None
        self.stores: list[str] | None = None

    def on_mount(self) -> None:
        self.set_stores([])  # the stores' columns come with the first point

    def set_stores(self, stores: list[str]) -> None:
        """The columns of a topology's stores (the table is rebuilt when they change)."""
        if stores == self.stores:
            return
        self.clear(columns=True)
        self.points.clear()
        self.stores = list(stores)
        for key, label in columns(self.stores):
            self.add_column(label, key=key)

    def reset(self) -> None:
        self.clear()
        self.points.clear()
        self.sorted_by = None

    def add_point(self, point: Point, pair_name: str, best: bool) -> None:
        self.set_stores(point.store_names)
        key = row_key(point)
        self.points[key] = point
        self.add_row(*row_cells(point, pair_name, best), key=key)

    def set_best(self, point: Point, best: bool) -> None:
        key = row_key(point)
        if key in self.points:
            self.update_cell(key, "feasible", row_cells(point, "", best)[2])

    def point_at_cursor(self) -> Point | None:
        if not self.row_count:
            return None
        key = self.coordinate_to_cell_key((self.cursor_row, 0)).row_key.value
        return self.points.get(key)

    def sort_by(self, column: str, reverse: bool | None = None) -> None:
        if reverse is None:
            reverse = self.sorted_by == (column, False)
        self.sort(column, key=lambda cell: cell.sort_key(), reverse=reverse)
        self.sorted_by = (column, reverse)


class CachedPlot(PlotextPlot):
    """A Plotext plot that rebuilds its text only when its data, size or theme changed (a
    relayout of the screen, e.g. a table row added, would otherwise rebuild every plot)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._version = 0
        self._cache: tuple | None = None

    def changed(self) -> None:
        self._version += 1
        self.refresh()

    def render(self):
        key = (self._version, self.size, self.app.theme, self.theme)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, super().render())
        return self._cache[1]


class SweepPlot(CachedPlot):
    """One metric over γ per pair: feasible points, the optimum (◆) and the power-constraint
    boundary (dashed vertical line at the smallest γ meeting the design constraint)."""

    DEFAULT_CSS = "SweepPlot { height: 1fr; min-height: 8; }"

    def __init__(self, metric: str, title: str, **kwargs):
        super().__init__(**kwargs)
        self.metric = metric
        self.title = title
        self.data: dict = {}  # what is drawn, by pair (tests read it)

    def draw(self, results: Results | None, optimum_metric: str | None = None) -> None:
        # figures imports matplotlib (heavy): deferred until the screen is up and draws
        from hessdsl.views.figures import power_constraint_gamma

        plt = self.plt
        plt.clear_figure()
        plt.title(self.title)
        plt.xlabel("γ")
        self.data = {}
        if results is None or not results.points:
            self.changed()
            return
        names = pair_names(results, results.pairs())
        for k, pair in enumerate(results.pairs()):
            pts = sorted((p for p in results.points_of(pair) if p.feasible),
                         key=lambda p: p.gamma)
            color = PLOT_COLORS[k % len(PLOT_COLORS)]
            x = [p.gamma for p in pts]
            y = [p.metrics[self.metric] for p in pts]
            boundary = power_constraint_gamma(results.points_of(pair))
            if optimum_metric == self.metric:
                opt = results.optimum(pair)
            else:  # the least of this metric over the feasible points
                opt = min(pts, key=lambda p: p.metrics[self.metric]) if pts else None
            self.data[pair] = {"gamma": x, "value": y, "boundary": boundary,
                               "optimum": None if opt is None else
                               (opt.gamma, opt.metrics[self.metric])}
            if x:
                plt.plot(x, y, label=names[pair], color=color, marker="braille")
            if opt is not None:
                plt.scatter([opt.gamma], [opt.metrics[self.metric]], color=color, marker="◆")
            if boundary is not None:
                plt.vline(boundary, color=color)
        self.changed()


def decimate(t: np.ndarray, *ys: np.ndarray, limit: int = 600):
    """At most ``limit`` samples of each trace, for drawing only (a terminal has far fewer
    columns than a cycle has steps). A longer trace is cut into limit/2 runs of consecutive
    samples, each drawn as its least and its largest value in the order they occur, at the
    run's first and last time: a peak shorter than a run (a second of full power in a
    9000-step cycle) is still drawn, where every k-th sample would skip it. A run without a
    number (the pack does not exist) stays NaN."""
    n = len(t)
    if n <= limit:
        return (t, *ys)
    runs = limit // 2
    size = math.ceil(n / runs)
    runs = math.ceil(n / size)
    first = np.arange(runs) * size
    last = np.minimum(first + size, n) - 1
    times = np.empty(2 * runs)
    times[0::2], times[1::2] = t[first], t[last]
    return (times, *[_envelope(np.asarray(y, dtype=float), runs, size) for y in ys])


def _envelope(y: np.ndarray, runs: int, size: int) -> np.ndarray:
    """Each run of ``size`` samples of y as (least, largest) in the order they occur."""
    padded = np.full(runs * size, np.nan)
    padded[:len(y)] = y
    rows = padded.reshape(runs, size)
    number = np.isfinite(rows)
    lo = np.where(number, rows, np.inf).argmin(axis=1)
    hi = np.where(number, rows, -np.inf).argmax(axis=1)
    pick = np.empty((runs, 2), dtype=int)
    pick[:, 0], pick[:, 1] = np.minimum(lo, hi), np.maximum(lo, hi)
    out = np.take_along_axis(rows, pick, axis=1)
    out[~number.any(axis=1)] = np.nan
    return out.ravel()


def trace_series(traces: dict, stores: list[str], quantity: str, scale: float,
                 bus: bool) -> list[tuple[str, str, float]]:
    """(trace key, label, scale) of one quantity of every store (in the paper's order: hp,
    he), after the bus's own traces (the demand, then the controls) where ``bus``."""
    per_store = {f"{q}_{s}" for s in stores for q in ("P", "I", "V", "SoC", "T", "delta")}
    own = [k for k in traces if k != "v" and k not in per_store
           and not k.endswith(("_min", "_max"))]
    first = [own[-1], *own[:-1]] if bus and own else []  # the demand is stored last
    return [(k, k, scale) for k in first] + \
        [(f"{quantity}_{s}", f"{quantity}_{s}" if bus else s, scale)
         for s in reversed(stores)]


class TracePlot(CachedPlot):
    """Time traces of the selected design: one quantity (P, SoC, T …) of every store, after
    the bus's demand and controls where ``bus``."""

    DEFAULT_CSS = "TracePlot { width: 1fr; height: 1fr; }"

    def __init__(self, title: str, quantity: str, scale: float = 1.0, bus: bool = False,
                 **kwargs):
        super().__init__(**kwargs)
        self.title = title
        self.quantity, self.scale, self.bus = quantity, scale, bus
        self.keys: tuple[str, ...] = ()
        self.data: dict[str, list[float]] = {}  # what is drawn (tests read it)

    def draw(self, time: np.ndarray | None, traces: dict | None,
             stores: list[str] = ()) -> None:
        plt = self.plt
        plt.clear_figure()
        plt.title(self.title)
        self.keys = ()
        self.data = {}
        if traces is not None and time is not None:
            series = trace_series(traces, list(stores), self.quantity, self.scale, self.bus)
            plt.xlabel("t [s]")
            cols = decimate(np.asarray(time), *[np.asarray(traces[k]) * s
                                                for k, _, s in series])
            self.data["t"] = cols[0].tolist()
            for (key, label, _), y, color in zip(series, cols[1:], PLOT_COLORS,
                                                 strict=False):
                self.data[key] = y.tolist()
                shown = np.isfinite(y)  # NaN: the pack does not exist
                if shown.any():
                    plt.plot(cols[0][shown].tolist(), y[shown].tolist(), label=label,
                             color=color, marker="braille")
            self.keys = tuple(k for k, _, _ in series)
        self.changed()


class EnergyBar(Static):
    """The energy breakdown of a design (paper Table I) as one stacked bar plus its legend."""

    DEFAULT_CSS = "EnergyBar { height: auto; padding: 0 1; }"

    def __init__(self, **kwargs):
        super().__init__("", **kwargs)
        self.values: dict[str, float] = {}

    def show_point(self, point: Point | None, width: int = 44) -> None:
        self.values = {}
        if point is None:
            self.update("")
            return
        if not point.feasible:  # no totals: a failed sizing is not run (solve/pmp.simulate)
            self.update(Text("energy breakdown: none for an infeasible design", style="dim"))
            return
        m = point.metrics
        parts = breakdown(point)
        self.values = {key: float(m[key]) for key, _, _ in parts}
        total = sum(self.values.values())
        text = Text()
        text.append("energy breakdown", style="bold")
        text.append(f"   J_E = {_num(m['J_E_kWh'], '.5f')} kWh\n")
        shares = [max(v, 0.0) for v in self.values.values()]
        whole = sum(shares) or 1.0
        cells = [int(round(width * v / whole)) for v in shares]
        cells[0] += width - sum(cells)
        for n, (_, _, color) in zip(cells, parts, strict=True):
            text.append("█" * max(n, 0), style=color)
        text.append("\n")
        for key, label, color in parts:
            v = self.values[key]
            share = 100 * v / total if total else float("nan")
            text.append("■ ", style=color)
            text.append(f"{label:<10} {_num(v, '9.5f')} kWh {_num(share, '5.1f')} %\n")
        self.update(text)


class PointInfo(Static):
    """Headline facts of the selected design."""

    DEFAULT_CSS = "PointInfo { height: auto; padding: 0 1; }"

    def __init__(self, **kwargs):
        super().__init__("select a row to see its traces", **kwargs)
        self.point: Point | None = None
        self.text = ""

    def show_point(self, point: Point | None, pair_name: str = "",
                   cycle: dict | None = None) -> None:
        self.point = point
        if point is None:
            self.text = "select a row to see its traces"
            self.update(self.text)
            return
        m, e = point.metrics, point.extra
        stores = list(reversed(point.store_names))  # the paper's order: hp, he
        cells = dict(zip(point.store_names, point.cells, strict=True))
        gamma = "" if point.gamma is None else f"  γ = {point.gamma:g}"
        lines = [f"{pair_name}{gamma}",
                 " + ".join(f"{c} ({s})" for s, c in cells.items()),
                 "  ".join(f"{s} {int(m[f'Ns_{s}'])}s×{int(m[f'Np_{s}'])}p "
                           f"{_num(e.get(f'E_{s}_kWh'), '.1f')} kWh" for s in stores),
                 f"cells {_num(m['mass_cells_kg'], '.1f')} kg  bus power "
                 f"{_num(e.get('P_deliverable_kW'), '.0f')} kW"]
        if cycle is not None:
            lines.append(f"cycle {cycle['name']} ×{cycle['repeat']} "
                         f"({_num(cycle['distance_km'], '.1f')} km, {cycle['steps']} steps)")
        if point.feasible:
            lines.append(f"J_E {_num(m['J_E_kWh'], '.5f')} kWh  J_TCO "
                         f"{_num(m['J_TCO_usd'], '.1f')} USD")
            lines.append("T peak " + "  ".join(f"{s} {_num(m[f'T_peak_{s}_K'], '.2f')} K"
                                                for s in stores))
        else:
            lines.append(reason_text(point))
        self.text = "\n".join(lines)
        self.update(Text(self.text, style="" if point.feasible else "dim"))


class ErrorPanel(VerticalScroll):
    """`hess check` diagnostics of a broken study file: path:line:col, the line, a caret."""

    DEFAULT_CSS = """
    ErrorPanel { height: auto; max-height: 60%; border: heavy $error; display: none; }
    ErrorPanel.shown { display: block; }
    """

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.text = ""

    def compose(self):
        yield Static("", id="error-text")

    def show_text(self, title: str, body: str) -> None:
        self.text = f"{title}\n{body}"
        self.border_title = title
        rendered = Text()
        quoted = False  # the line after a header quotes the source: highlighted as .hess
        for line in body.splitlines():
            if ": error:" in line or ": warning:" in line:
                loc, _, msg = line.partition(": ")
                rendered.append(loc, style="bold")
                rendered.append(": " + msg + "\n", style="red")
                quoted = True
                continue
            if line.lstrip().startswith("hint:"):
                rendered.append(line + "\n", style="cyan")
            elif quoted and line.startswith("  "):
                rendered.append_text(rich_text(line))
            else:
                rendered.append(line + "\n")
            quoted = False
        self.query_one("#error-text", Static).update(rendered)
        self.add_class("shown")

    def hide(self) -> None:
        self.text = ""
        self.remove_class("shown")
