"""Rerun recordings of a study run, read from the result store (no physics here).

Layout of a recording (``.rrd``)::

    /study                                   static Markdown: the pair table, infeasible designs
    /summary/<metric>/<pair>                 J_E, J_TCO and dSoC_<store> of every feasible γ on
                                             the ``gamma_permille`` sequence (γ in thousandths)
    /summary/<metric>/<pair>/optimum         the pair's optimum (by the run's objective), a point
    /summary/J_E_above_best/<pair>           static bar chart: J_E − best J_E (Wh) over γ
    /pair/<he>-<hp>/gamma_<γ>/info           static Markdown: pack sizes, feasibility, metrics
    /pair/<he>-<hp>/gamma_<γ>/infeasible     static Markdown, infeasible designs only: the reason
    /pair/<he>-<hp>/gamma_<γ>/speed          time traces on the ``time`` timeline (the start of
    /pair/<he>-<hp>/gamma_<γ>/power          each interval, seconds), in SI units:
    /pair/<he>-<hp>/gamma_<γ>/current        the values of ``Results.trace`` (float32 where its
    /pair/<he>-<hp>/gamma_<γ>/voltage        rounding stays below PRECISION of the plot's range);
    /pair/<he>-<hp>/gamma_<γ>/soc            one series per store (the store's component name),
    /pair/<he>-<hp>/gamma_<γ>/temperature    power also the motor and DC-DC bus
    /pair/<he>-<hp>/gamma_<γ>/degradation
    /pair/<he>-<hp>/gamma_<γ>/dc_limits      (when traced)

Traces are sent in bulk with ``send_columns`` (one chunk per quantity and design). The default
blueprint has tabs: the focus design (the best optimum, or the one design written) over the
whole cycle, the γ-sweep summary plotted on the ``gamma_permille`` timeline, then the other
designs (all of a small recording, else the optima) in the same views. Every store and
quantity has one colour in every design. Nothing spawns a viewer: the recording goes straight
to a file.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.results.export import atomic_path
from hessdsl.results.store import Point, Results, efficiencies, pair_label
from hessdsl.views.tables import gamma_decimals, pair_table

APPLICATION_ID = "hessdsl"
GAMMA_TIMELINE = "gamma_permille"
DESIGN_TABS = 12  # a recording of at most this many designs has a tab for each
PRECISION = 1e-3  # a trace is stored as float32 when that moves no value by more than this
#                   fraction of its plot's range (less than a pixel of a plot 1000 px high)

# Time traces of a design, one entity per quantity: (entity, unit, which series of the whole
# drive train: "speed", the topology's own powers (demand and controls) or the controls'
# admissible limits; trace-name prefix of the one series per store, e.g. "SoC_" for SoC_hp).
QUANTITIES: tuple[tuple[str, str, str | None, str | None], ...] = (
    ("speed", "m/s", "speed", None),
    ("power", "W", "powers", "P_"),
    ("current", "A", None, "I_"),
    ("voltage", "V", None, "V_"),
    ("soc", "1", None, "SoC_"),
    ("temperature", "K", None, "T_"),
    ("degradation", "1", None, "delta_"),
    ("dc_limits", "W", "limits", None),
)
TITLES = {"speed": "speed [m/s]", "power": "power [W]", "current": "current [A]",
          "voltage": "voltage [V]", "soc": "state of charge", "temperature": "temperature [K]",
          "degradation": "degradation δ", "dc_limits": "admissible control [W]"}

# Fixed colours: a store keeps its colour in every quantity, design and viewer; the drive-train
# series have their own. Pairs (summary views) use a palette of their own.
STORE_COLORS = ((31, 119, 180), (255, 127, 14), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (23, 190, 207))
SPEED_COLOR = (188, 189, 34)
# the topology's own series (demand, controls; a control's lower and upper limit), by name order
DRIVE_COLORS = ((44, 160, 44), (190, 190, 190), (23, 190, 207), (188, 189, 34))
LIMIT_COLORS = ((214, 39, 40), (127, 127, 127))
PAIR_COLORS = ((214, 39, 40), (44, 160, 44), (23, 190, 207), (188, 189, 34), (227, 119, 194),
               (140, 86, 75))


@dataclass(frozen=True)
class Series:
    key: str  # trace name in Results.trace
    name: str  # legend name
    color: tuple[int, int, int]


@dataclass
class Recording:
    """What was written: the file, the design entity of each point, and the focus design."""

    path: Path
    designs: dict[tuple[tuple[str, str], float], str] = field(default_factory=dict)
    focus: str | None = None


def quantities(results: Results) -> list[tuple[str, str, list[Series]]]:
    """The quantities traced in this run, each with its series (entity, unit, series)."""
    traced = set(next(iter(results.traces.values()), {}))
    stores = results.stores()
    limits = sorted(k for k in traced if k.endswith(("_min", "_max")) and k[:-4] in traced)
    powers = sorted(k for k in traced if k.startswith("P_") and k[2:] not in stores
                    and k not in limits)
    system_series = {
        "speed": [Series("v", "v", SPEED_COLOR)] if "v" in traced else [],
        "powers": [Series(k, k, DRIVE_COLORS[i % len(DRIVE_COLORS)])
                   for i, k in enumerate(powers)],
        "limits": [Series(k, k, LIMIT_COLORS[k.endswith("_min")]) for k in limits],
    }
    out = []
    for sub, unit, system, prefix in QUANTITIES:
        series = list(system_series.get(system, []))
        if prefix:
            series += [Series(prefix + s, prefix + s if system else s,
                              STORE_COLORS[i % len(STORE_COLORS)])
                       for i, s in enumerate(stores) if prefix + s in traced]
        if series:
            out.append((sub, unit, series))
    return out


def design_entity(point: Point, decimals: int = 2) -> str:
    return f"/pair/{pair_label(point.pair)}/gamma_{point.gamma:.{decimals}f}"


def pair_name(pair: tuple[str, ...]) -> str:
    """'NCA_M35A + NMC_VTC4', then the other swept values."""
    return " ".join([f"{pair[0]} + {pair[1]}", *pair[2:]])


def legend_names(pairs: Sequence[tuple[str, ...]]) -> list[str]:
    """Short legend names: only what differs between the pairs ('NMC_VTC4', 'LTO32140' when
    every pair has the same he cell); the whole name for a single pair."""
    varying = [i for i in range(max(map(len, pairs), default=0))
               if len({p[i] if i < len(p) else "" for p in pairs}) > 1]
    if not varying:
        return [pair_name(p) for p in pairs]
    return [" ".join(p[i] for i in varying if i < len(p)) for p in pairs]


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))


def _fmt(x, spec: str = ".6g") -> str:
    return format(float(x), spec) if _finite(x) else "-"


def design_markdown(point: Point, stores: Sequence[str]) -> str:
    """Static facts of a design: cells, feasibility, pack sizes per store, headline metrics."""
    m, e = point.metrics, point.extra
    verdict = "feasible" if point.feasible else f"**infeasible**: {point.reason}"
    lines = [f"### {pair_name(point.pair)}, γ = {point.gamma:g}", "",
             f"{verdict}  ", f"chemistry {' + '.join(point.chemistry)}, cell mass "
             f"{_fmt(m.get('mass_cells_kg'), '.1f')} kg, bus power "
             f"{_fmt(e.get('P_deliverable_kW'), '.1f')} kW", ""]
    if point.feasible:
        lines += [f"J_E = **{_fmt(m['J_E_kWh'], '.5f')} kWh**, J_TCO = "
                  f"**{_fmt(m['J_TCO_usd'], '.1f')} USD**  ",
                  "efficiency " + ", ".join(f"{k.removeprefix('eff_')} {_fmt(v, '.4f')}"
                                            for k, v in efficiencies(point).items()), ""]
    lines += ["| store | series × strings | E kWh | ΔSoC | T peak K |", "|---|---:|---:|---:|---:|"]
    for s in stores:
        size = f"{int(m[f'Ns_{s}'])} × {int(m[f'Np_{s}'])}" if f"Ns_{s}" in m else "-"
        used = point.feasible
        lines.append(f"| {s} | {size} | {_fmt(e.get(f'E_{s}_kWh'), '.2f')} | "
                     f"{_fmt(m.get(f'dSoC_{s}') if used else None, '.4f')} | "
                     f"{_fmt(m.get(f'T_peak_{s}_K') if used else None, '.2f')} |")
    if len(point.values) > 1:
        lines += ["", "sweep: " + ", ".join(f"{k} = {v:g}" for k, v in point.values.items())]
    return "\n".join(lines) + "\n"


def infeasible_markdown(point: Point) -> str:
    """What an infeasible design shows where a feasible one has its power split."""
    return (f"## Infeasible: {pair_name(point.pair)}, γ = {point.gamma:g}\n\n"
            f"**{point.reason}**\n\n"
            "The design is rejected; the traces below are what the power split did with it.\n")


def study_markdown(results: Results) -> str:
    """The pair table of `hess run` (monospace), then the infeasible γ of each pair with the
    reason of the one next to the feasible range."""
    lines = [f"## {results.study}", "", "```", pair_table(results), "```"]
    runs = []
    for pair in results.pairs():
        pts = results.points_of(pair)
        for k, p in enumerate(pts):
            if p.feasible:
                continue
            if k and not pts[k - 1].feasible:
                runs[-1][2:] = [p.gamma, p.reason, runs[-1][4] + 1]
            else:
                runs.append([pair, p.gamma, p.gamma, p.reason, 1])
    if runs:
        lines += ["", "**Infeasible designs**", ""]
        lines += [f"- {pair_name(pair)}, γ {a:g}{'' if a == b else f'..{b:g}'} ({n}): {why}"
                  for pair, a, b, why, n in runs]
    return "\n".join(lines) + "\n"


def best_point(results: Results) -> Point | None:
    """The best optimum over all pairs (by the run's objective)."""
    key = results.key_metric()
    optima = [p for p in (results.optimum(pair) for pair in results.pairs()) if p is not None]
    return min(optima, key=lambda p: p.metrics[key]) if optima else None


def select_designs(results: Results, which: str | Sequence[float] = "all") -> list[Point]:
    """The designs to record: ``"all"``, ``"optimum"`` (each pair's optimum) or the designs at
    the given γ values (every pair). A γ the sweep does not have is a ValueError."""
    if which == "all":
        return list(results.points)
    if which == "optimum":
        return [p for p in (results.optimum(pair) for pair in results.pairs()) if p is not None]
    grid = sorted({p.gamma for p in results.points})
    missing = [g for g in which if not any(abs(g - x) <= 1e-9 for x in grid)]
    if missing:
        raise ValueError(f"the sweep has no design at γ = {', '.join(f'{g:g}' for g in missing)}"
                         f" (its γ: {', '.join(f'{g:g}' for g in grid)})")
    return [p for p in results.points if any(abs(p.gamma - g) <= 1e-9 for g in which)]


def write_recording(results: Results, path: str | Path, points: Iterable[Point] | None = None,
                    focus: Point | None = None) -> Recording:
    """Write ``points`` (default: every point of the run) with the sweep summary to ``path``.

    Requires a run with ``keep_traces=True``. The file is written under a temporary name and
    renamed when complete."""

    path = Path(path)
    chosen = list(results.points if points is None else points)
    if any(p.gamma is None for p in results.points):
        raise HessError(Diagnostic(
            Span(results.source), "a Rerun recording is laid out along the energy share γ, "
                                  "and this study's topology has none",
            ("record a topology with a γ (e.g. a hybrid of two stores), or export the traces "
             "with --traces / --traces-parquet",)))
    for p in chosen:
        results.trace(p)  # fail early (KeyError) when the run kept no traces
    if focus is None:
        focus = chosen[0] if len(chosen) == 1 else best_point(results)
        if focus not in chosen:
            focus = chosen[0] if chosen else None
    decimals = gamma_decimals(p.gamma for p in results.points)
    rec_info = Recording(path)
    for p in chosen:
        rec_info.designs[(p.pair, p.gamma)] = design_entity(p, decimals)
    rec_info.focus = design_entity(focus, decimals) if focus is not None else None

    groups = quantities(results)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    with atomic_path(path) as tmp:
        try:
            rec.save(str(tmp), default_blueprint=blueprint(results, chosen, focus, decimals))
            rec.log("/study", rr.TextDocument(study_markdown(results),
                                              media_type="text/markdown"), static=True)
            _log_summary(rec, results)
            for p in chosen:
                _log_design(rec, results, p, rec_info.designs[(p.pair, p.gamma)], groups)
            rec.flush()
        finally:
            rec.disconnect()
    return rec_info


def summary_metrics(results: Results) -> list[tuple[str, str, str]]:
    """(entity, metric key, view title) of the γ-sweep summary."""
    return [("J_E", "J_E_kWh", "J_E [kWh] vs γ [‰]"),
            ("J_TCO", "J_TCO_usd", "J_TCO [USD] vs γ [‰]"),
            *[(f"dSoC_{s}", f"dSoC_{s}", f"ΔSoC {s} vs γ [‰]") for s in results.stores()]]


def _gamma_index(gammas) -> list:

    return [rr.TimeColumn(GAMMA_TIMELINE, sequence=np.array([round(g * 1000) for g in gammas],
                                                            dtype=np.int64))]


def _log_summary(rec, results: Results) -> None:

    feasible_je = [p.metrics["J_E_kWh"] for p in results.points
                   if p.feasible and _finite(p.metrics["J_E_kWh"])]
    best = min(feasible_je) if feasible_je else 0.0
    pairs = results.pairs()
    gammas = sorted({p.gamma for p in results.points})
    step = min(np.diff(gammas)) if len(gammas) > 1 else 1.0
    width = step / (len(pairs) + 1)
    for k, (pair, name) in enumerate(zip(pairs, legend_names(pairs), strict=True)):
        label, color = pair_label(pair), PAIR_COLORS[k % len(PAIR_COLORS)]
        pts = [p for p in results.points_of(pair) if p.feasible]
        opt = results.optimum(pair)
        for entity, metric, _ in summary_metrics(results):
            base = f"/summary/{entity}/{label}"
            rec.log(base, rr.SeriesLines(names=name, colors=[color]), static=True)
            if pts:
                rec.send_columns(base, indexes=_gamma_index([p.gamma for p in pts]),
                                 columns=rr.Scalars.columns(
                                     scalars=np.array([p.metrics[metric] for p in pts])))
            if opt is not None:
                rec.log(f"{base}/optimum", rr.SeriesPoints(
                    names=f"{name} γ*", colors=[color], markers="circle",
                    marker_sizes=[5.0]), static=True)
                rec.send_columns(f"{base}/optimum", indexes=_gamma_index([opt.gamma]),
                                 columns=rr.Scalars.columns(
                                     scalars=np.array([opt.metrics[metric]])))
        if pts:
            g = np.array([p.gamma for p in pts], dtype=float)
            above = (np.array([p.metrics["J_E_kWh"] for p in pts]) - best) * 1000.0
            centre = g + (k - (len(pairs) - 1) / 2) * width
            # Rerun draws a bar from its abscissa to abscissa + width: shift by half a bar so
            # the pair's bars sit side by side, centred on their γ
            rec.log(f"/summary/J_E_above_best/{label}",
                    rr.BarChart(above, abscissa=centre - width / 2, color=color,
                                widths=np.full(len(g), width, dtype=np.float32)), static=True)


def compact(values: np.ndarray) -> np.ndarray:
    """``values`` (one column per series of a plot) as float32 when that moves no value by
    more than PRECISION of the plot's range, the span of all its series (a constant plot: not
    at all); else unchanged (float64)."""
    with np.errstate(over="ignore", invalid="ignore"):
        single = values.astype(np.float32)
        back = single.astype(np.float64)
        error = np.where((back == values) | (np.isnan(back) & np.isnan(values)), 0.0,
                         np.abs(back - values))
    finite = values[np.isfinite(values)]
    span = float(finite.max() - finite.min()) if finite.size else 0.0
    return single if np.all(error <= PRECISION * span) else values


def _scalars(values: np.ndarray):
    """A Scalars column of one row per time step, in the dtype of ``values`` (Rerun's own
    ``Scalars.columns`` would widen float32 to float64)."""

    descriptor = rr.Scalars.descriptor_scalars()
    rows, width = values.shape
    return [rr.ComponentColumn(descriptor, rr.AnyBatchValue(descriptor, pa.array(values.ravel())),
                               lengths=np.full(rows, width))]


def _log_design(rec, results: Results, point: Point, entity: str, groups) -> None:

    time = np.asarray(results.time_of(point), dtype=float)
    indexes = [rr.TimeColumn("time", duration=time)]
    rec.log(f"{entity}/info", rr.TextDocument(design_markdown(point, results.stores()),
                                              media_type="text/markdown"), static=True)
    if not point.feasible:
        rec.log(f"{entity}/infeasible", rr.TextDocument(infeasible_markdown(point),
                                                        media_type="text/markdown"),
                static=True)
    traces = results.trace(point)
    for sub, _, series in groups:
        path = f"{entity}/{sub}"
        rec.log(path, rr.SeriesLines(names=[s.name for s in series],
                                     colors=[s.color for s in series]), static=True)
        values = compact(np.column_stack([traces[s.key] for s in series]))
        rec.send_columns(path, indexes=indexes, columns=_scalars(values))


def _whole_timeline():
    """A time axis that spans the whole timeline (the viewer's default is a window of about a
    minute around the cursor)."""

    return rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                end=rrb.TimeRangeBoundary.infinite()))


def _plot(origin: str, name: str):

    return rrb.TimeSeriesView(origin=origin, name=name, axis_x=_whole_timeline(),
                              plot_legend=rrb.PlotLegend("LeftTop"))


def _document(origin: str, name: str):

    return rrb.TextDocumentView(origin=origin, name=name,
                                format_options=rrb.archetypes.TextDocumentFormat(
                                    word_wrap=False))


def _panels(timeline: str) -> tuple:
    """The side panels collapsed (the views get the room), the time panel on ``timeline``."""

    return (rrb.TimePanel(timeline=timeline, state="collapsed"),
            rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def _lines(markdown: str) -> int:
    return markdown.count("\n") + 1


def design_tabs(results: Results, chosen: Sequence[Point], focus: Point | None) -> list[Point]:
    """The designs that get a tab of their own, the focus first: every recorded design when
    there are at most DESIGN_TABS, else the recorded optima."""
    optima = {id(results.optimum(pair)) for pair in results.pairs()}
    tabs = chosen if len(chosen) <= DESIGN_TABS else [p for p in chosen if id(p) in optima]
    return ([focus] if focus is not None else []) + [p for p in tabs if p is not focus]


def blueprint(results: Results, chosen: Sequence[Point], focus: Point | None, decimals: int):
    """Tabs: the focus design over the whole cycle, the γ-sweep summary (on the
    ``gamma_permille`` timeline), then the other designs of ``design_tabs`` in the same views.
    A design tab has the traces and the design's facts; an infeasible one says why above its
    traces."""

    sweep_views = [_plot(f"/summary/{entity}", title) for entity, _, title in
                   summary_metrics(results)]
    bars = rrb.BarChartView(origin="/summary/J_E_above_best",
                            name="J_E − best J_E [Wh] vs γ (colours as J_E)",
                            plot_legend=rrb.PlotLegend(visible=False))
    study = _document("/study", "study")
    sweep = rrb.Vertical(rrb.Horizontal(*sweep_views[:2]),
                         rrb.Horizontal(*sweep_views[2:], bars),
                         study, row_shares=[3, 3, max(2, _lines(study_markdown(results)) // 4)],
                         name=f"γ sweep (timeline {GAMMA_TIMELINE})")
    short = dict(zip(results.pairs(), legend_names(results.pairs()), strict=True))
    cycles = [_design_tab(results, p, design_entity(p, decimals), short[p.pair])
              for p in design_tabs(results, chosen, focus)]
    if not cycles:
        return rrb.Blueprint(rrb.Tabs(sweep), *_panels(GAMMA_TIMELINE))
    return rrb.Blueprint(rrb.Tabs(cycles[0], sweep, *cycles[1:], active_tab=0),
                         *_panels("time"))


def _design_tab(results: Results, point: Point, entity: str, short: str):
    """One design over the whole cycle: power, SoC, temperature (left), its facts, speed,
    current, voltage (right); the tab is named by the pair's legend name and γ."""

    traced = {sub for sub, _, _ in quantities(results)}

    def plot(sub: str):
        return _plot(f"{entity}/{sub}", TITLES[sub])

    main = [(sub, share) for sub, share in (("power", 3), ("soc", 2), ("temperature", 2))
            if sub in traced]
    left, shares = [plot(sub) for sub, _ in main], [share for _, share in main]
    if not point.feasible:
        left = [_document(f"{entity}/infeasible", "why it is infeasible"), *left]
        shares = [1.3, *shares]
    right = [_document(f"{entity}/info", "design"),
             *[plot(s) for s in ("speed", "current", "voltage") if s in traced]]
    facts = max(2.0, _lines(design_markdown(point, results.stores())) / 3.5)  # no scrolling
    best = point is results.optimum(point.pair)
    return rrb.Horizontal(rrb.Vertical(*left, row_shares=shares),
                          rrb.Vertical(*right, row_shares=[facts] + [2] * (len(right) - 1)),
                          column_shares=[3, 2],
                          name=f"{short}, γ = {point.gamma:g}" + (" (optimum)" if best else ""))


def replay_command(path: str | Path) -> list[str] | None:
    """The command that opens a recording in the Rerun viewer, or None without a viewer:
    ``rerun`` on the PATH, else the one installed next to this Python (rerun-sdk ships it)."""
    exe = shutil.which("rerun")
    if exe is None:
        sibling = Path(sys.executable).with_name("rerun")
        exe = str(sibling) if sibling.is_file() else None
    return [exe, str(path)] if exe else None


def replay(path: str | Path) -> int:
    """`hess replay FILE`: open the recording in the viewer (exit code of the viewer)."""
    if not Path(path).is_file():
        print(f"hess replay: no such recording: {path}", file=sys.stderr)
        return 1
    cmd = replay_command(path)
    if cmd is None:
        print(f"no Rerun viewer found. Install it with `pip install rerun-sdk=={rr.__version__}` "
              f"and run:\n  rerun {path}\nor open the file from the viewer's menu (File > Open).",
              file=sys.stderr)
        return 1
    print(" ".join(cmd))
    return subprocess.call(cmd)
