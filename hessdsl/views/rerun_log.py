"""Rerun recordings of a study run, read from the result store (no physics here).

Layout of a recording (``.rrd``)::

    /study                                   static text: pair table, cycle, objective
    /summary/J_E/<pair>                      J_E of every feasible γ on the ``gamma_permille``
    /summary/J_TCO/<pair>                    sequence (γ in thousandths), one series per pair
    /summary/optimum/<pair>                  the pair's optimum, one point
    /summary/J_E_above_best/<pair>           static bar chart: J_E − best J_E (Wh) over γ;
                                             shown next to the traces whatever the timeline
    /pair/<he>-<hp>/gamma_<γ>/info           static text: pack sizes, cells, feasibility, metrics
    /pair/<he>-<hp>/gamma_<γ>/speed          time traces on the ``time`` timeline (interval start,
    /pair/<he>-<hp>/gamma_<γ>/power          seconds) and the ``step`` sequence, in SI units,
    /pair/<he>-<hp>/gamma_<γ>/current        exactly the values of ``Results.trace``; power has
    /pair/<he>-<hp>/gamma_<γ>/voltage        four series (P_em, P_dc, P_hp, P_he), the others
    /pair/<he>-<hp>/gamma_<γ>/soc            one per pack (hp, he)
    /pair/<he>-<hp>/gamma_<γ>/temperature
    /pair/<he>-<hp>/gamma_<γ>/degradation

Traces are sent in bulk with ``send_columns`` (one chunk per quantity and design). The default
blueprint opens on the sweep summary next to the traces of the best design (or of the one
design written). Nothing spawns a viewer: the recording goes straight to a file.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hessdsl.results.export import atomic_path
from hessdsl.results.store import Point, Results, efficiencies, pair_label
from hessdsl.views.tables import gamma_decimals, pair_table

APPLICATION_ID = "hessdsl"
GAMMA_TIMELINE = "gamma_permille"

# Time traces of a design: one entity per quantity, one series per element (the packs side by
# side), so a whole sweep stays as small as the data allows: (entity, unit, [(trace key, name)]).
QUANTITIES: tuple[tuple[str, str, tuple[tuple[str, str], ...]], ...] = (
    ("speed", "m/s", (("v", "speed"),)),
    ("power", "W", (("P_em", "P_em motor bus"), ("P_dc", "P_dc DC-DC bus side"),
                    ("P_hp", "P_hp hp pack"), ("P_he", "P_he he pack"))),
    ("current", "A", (("I_hp", "hp"), ("I_he", "he"))),
    ("voltage", "V", (("V_hp", "hp"), ("V_he", "he"))),
    ("soc", "1", (("SoC_hp", "hp"), ("SoC_he", "he"))),
    ("temperature", "K", (("T_hp", "hp"), ("T_he", "he"))),
    ("degradation", "1", (("delta_hp", "hp"), ("delta_he", "he"))),
    ("dc_limits", "W", (("P_dc_min", "P_dc min"), ("P_dc_max", "P_dc max"))),  # if traced
)
OPTIONAL = {"dc_limits"}

PAIR_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
               (140, 86, 75))


@dataclass
class Recording:
    """What was written: the file, the design entity of each point, and the focus design."""

    path: Path
    designs: dict[tuple[tuple[str, str], float], str] = field(default_factory=dict)
    focus: str | None = None


def design_entity(point: Point, decimals: int = 2) -> str:
    return f"/pair/{pair_label(point.pair)}/gamma_{point.gamma:.{decimals}f}"


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))


def _fmt(x, spec: str = ".6g") -> str:
    return format(float(x), spec) if _finite(x) else "-"


def design_markdown(point: Point) -> str:
    """Static metadata of a design: cells, pack sizes, feasibility, headline metrics."""
    m, e = point.metrics, point.extra
    lines = [f"# {point.pair[0]} + {point.pair[1]}, γ = {point.gamma:g}", "",
             f"- chemistry: he {point.chemistry[0]}, hp {point.chemistry[1]}",
             f"- feasible: {'yes' if point.feasible else 'no'}"
             + ("" if point.feasible else f" ({point.reason})"),
             f"- hp pack: {int(m['Ns_hp'])} s × {int(m['Np_hp'])} p of {point.pair[1]}, "
             f"{_fmt(e.get('E_hp_kWh'), '.2f')} kWh",
             f"- he pack: {int(m['Ns_he'])} s × {int(m['Np_he'])} p of {point.pair[0]}, "
             f"{_fmt(e.get('E_he_kWh'), '.2f')} kWh",
             f"- cell mass: {_fmt(m['mass_cells_kg'], '.1f')} kg, "
             f"P_avail {_fmt(e.get('P_avail_kW'), '.1f')} kW"]
    if point.feasible:
        eff = efficiencies(point)
        lines += [f"- J_E = {_fmt(m['J_E_kWh'], '.5f')} kWh, J_TCO = {_fmt(m['J_TCO_usd'], '.1f')}"
                  " USD",
                  f"- ΔSoC hp {_fmt(m['dSoC_hp'], '.4f')}, he {_fmt(m['dSoC_he'], '.4f')}; "
                  f"peak T hp {_fmt(m['T_peak_hp_K'], '.2f')} K, he "
                  f"{_fmt(m['T_peak_he_K'], '.2f')} K",
                  "- efficiencies: " + ", ".join(f"{k} {_fmt(v, '.4f')}" for k, v in eff.items())]
    if len(point.values) > 1:
        lines.append("- sweep: " + ", ".join(f"{k} = {v:g}" for k, v in point.values.items()))
    return "\n".join(lines) + "\n"


def best_point(results: Results) -> Point | None:
    """The best optimum over all pairs (by the run's objective)."""
    key = results.key_metric()
    optima = [p for p in (results.optimum(pair) for pair in results.pairs()) if p is not None]
    return min(optima, key=lambda p: p.metrics[key]) if optima else None


def write_recording(results: Results, path: str | Path, points: Iterable[Point] | None = None,
                    focus: Point | None = None) -> Recording:
    """Write ``points`` (default: every point of the run) with the sweep summary to ``path``.

    Requires a run with ``keep_traces=True``. The file is written under a temporary name and
    renamed when complete."""
    import rerun as rr

    path = Path(path)
    chosen = list(results.points if points is None else points)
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

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    with atomic_path(path) as tmp:
        try:
            rec.save(str(tmp), default_blueprint=blueprint(results, rec_info.focus))
            _log_study(rec, results)
            _log_summary(rec, results)
            for p in chosen:
                _log_design(rec, results, p, rec_info.designs[(p.pair, p.gamma)])
            rec.flush()
        finally:
            rec.disconnect()
    return rec_info


def _log_study(rec, results: Results) -> None:
    import rerun as rr

    rec.log("/study", rr.TextDocument(pair_table(results), media_type="text/plain"),
            static=True)


def _log_summary(rec, results: Results) -> None:
    import rerun as rr

    key_best = [p.metrics["J_E_kWh"] for p in results.points
                if p.feasible and _finite(p.metrics["J_E_kWh"])]
    best = min(key_best) if key_best else 0.0
    pairs = results.pairs()
    gammas = sorted({p.gamma for p in results.points})
    step = min(np.diff(gammas)) if len(gammas) > 1 else 1.0
    width = step / (len(pairs) + 1)
    for k, pair in enumerate(pairs):
        label, color = pair_label(pair), PAIR_COLORS[k % len(PAIR_COLORS)]
        pts = [p for p in results.points_of(pair) if p.feasible]
        g = np.array([p.gamma for p in pts], dtype=float)
        seq = np.array([round(x * 1000) for x in g], dtype=np.int64)
        for metric, name in (("J_E_kWh", "J_E"), ("J_TCO_usd", "J_TCO")):
            entity = f"/summary/{name}/{label}"
            rec.log(entity, rr.SeriesLines(names=f"{label} {name}", colors=[color]),
                    static=True)
            if len(pts):
                rec.send_columns(entity, indexes=[rr.TimeColumn(GAMMA_TIMELINE, sequence=seq)],
                                 columns=rr.Scalars.columns(
                                     scalars=np.array([p.metrics[metric] for p in pts])))
        opt = results.optimum(pair)
        if opt is not None:
            entity = f"/summary/optimum/{label}"
            rec.log(entity, rr.SeriesPoints(names=f"{label} optimum", colors=[color],
                                            markers="circle", marker_sizes=[6.0]), static=True)
            rec.send_columns(entity, indexes=[rr.TimeColumn(
                GAMMA_TIMELINE, sequence=np.array([round(opt.gamma * 1000)], dtype=np.int64))],
                columns=rr.Scalars.columns(scalars=np.array([opt.metrics["J_E_kWh"]])))
        if len(pts):
            above = (np.array([p.metrics["J_E_kWh"] for p in pts]) - best) * 1000.0
            offset = (k - (len(pairs) - 1) / 2) * width
            rec.log(f"/summary/J_E_above_best/{label}",
                    rr.BarChart(above, abscissa=g + offset, color=color,
                                widths=np.full(len(g), width, dtype=np.float32)), static=True)


def _log_design(rec, results: Results, point: Point, entity: str) -> None:
    import rerun as rr

    time = np.asarray(results.time_of(point), dtype=float)
    indexes = [rr.TimeColumn("time", duration=time),
               rr.TimeColumn("step", sequence=np.arange(len(time), dtype=np.int64))]
    rec.log(f"{entity}/info", rr.TextDocument(design_markdown(point), media_type="text/markdown"),
            static=True)
    traces = results.trace(point)
    for sub, unit, series in QUANTITIES:
        if sub in OPTIONAL and any(key not in traces for key, _ in series):
            continue
        path = f"{entity}/{sub}"
        rec.log(path, rr.SeriesLines(names=[f"{name} [{unit}]" for _, name in series]),
                static=True)
        values = np.column_stack([np.asarray(traces[key], dtype=float) for key, _ in series])
        rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))


def blueprint(results: Results, focus: str | None):
    """Sweep summary (left) next to the focus design's traces (right)."""
    import rerun.blueprint as rrb

    left = rrb.Vertical(
        rrb.BarChartView(origin="/summary/J_E_above_best", name="J_E above the best design [Wh]"
                                                                 " vs γ"),
        rrb.TextDocumentView(origin="/study", name="study"),
        row_shares=[2, 1])
    if focus is None:
        return rrb.Blueprint(rrb.Horizontal(left), rrb.TimePanel(timeline=GAMMA_TIMELINE),
                             collapse_panels=False)
    right = rrb.Vertical(
        rrb.TimeSeriesView(origin=f"{focus}/power", name="power split [W]"),
        rrb.Horizontal(rrb.TimeSeriesView(origin=f"{focus}/soc", name="SoC per pack"),
                       rrb.TimeSeriesView(origin=f"{focus}/temperature",
                                          name="cell temperature per pack [K]")),
        rrb.Horizontal(rrb.TimeSeriesView(origin=f"{focus}/speed", name="speed [m/s]"),
                       rrb.TextDocumentView(origin=f"{focus}/info", name="design")),
        row_shares=[2, 2, 1], name=focus)
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 2]),
                         rrb.TimePanel(timeline="time"), collapse_panels=False)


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
        print(f"no Rerun viewer found. Install it with `pip install rerun-sdk=={_sdk_version()}` "
              f"and run:\n  rerun {path}\nor open the file from the viewer's menu (File > Open).",
              file=sys.stderr)
        return 1
    print(" ".join(cmd))
    return subprocess.call(cmd)


def _sdk_version() -> str:
    try:
        import rerun

        return rerun.__version__
    except ImportError:
        return "0.41.0"
