"""The paper's result figures, drawn with matplotlib from the result store (no physics here).

- ``fig4``: per cell pair, the energy breakdown (paper Table I elements, stacked; they add up to
  J_E) over the feasible γ with the power-constraint line, and the SoC each pack used over γ.
- ``fig5``: energy density against power density of every feasible design, the optimum of each
  pair circled and the optimum with a lossless DC-DC converter as a triangle.
- ``fig_tco``: J_TCO over γ per pair with its minimum.

Every function returns ``(figure, data)``: ``data`` holds exactly the numbers drawn, so tests
and users can check a figure against the results. Figures are built with
``matplotlib.figure.Figure`` (Agg canvas, no pyplot state), which is safe in worker threads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hessdsl.results.export import atomic_path
from hessdsl.results.store import Point, Results

COMMON_BREAKDOWN = (("E_shaft_kWh", "$E_\\mathrm{s,em}$ motor shaft"),
                    ("E_loss_em_kWh", "$E_\\mathrm{l,em}$ motor loss"),
                    ("E_loss_dc_kWh", "$E_\\mathrm{l,dc}$ DC-DC loss"))


def breakdown(stores: list[str]) -> tuple[tuple[str, str], ...]:
    """The stacked elements of Fig. 4 (they add up to J_E): shaft, motor and converter
    losses, then each store's internal loss ((stores in reverse: the paper's hp, he order)."""
    return COMMON_BREAKDOWN + tuple(
        (f"E_loss_{s}_kWh", f"$E_\\mathrm{{l,{s}}}$ {s} battery loss") for s in reversed(stores))
COLORS = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860")


@dataclass
class FigureSet:
    """Files written per figure and the data each one shows."""

    files: dict[str, list[Path]] = field(default_factory=dict)
    data: dict[str, dict] = field(default_factory=dict)


def pair_title(points: list[Point], sep: str = " ") -> str:
    """'NCA-NMC (NCA_M35A + NMC_VTC4)' from the pair's points, then (after ``sep``) the labels
    of the other swept values."""
    p = points[0]
    n = len(p.stores)
    cells = f"{'-'.join(p.chemistry)} ({' + '.join(p.pair[:n])})"
    return sep.join([cells, " ".join(p.pair[n:])]) if len(p.pair) > n else cells


def meets_power_constraint(p: Point) -> bool:
    """Whether the sizing (design) constraints hold; other failures do not count here."""
    return bool(p.extra.get("design_constraints_ok", p.feasible))


def power_constraint_gamma(points: list[Point]) -> float | None:
    """The smallest γ of the sweep whose sizing meets the power constraint."""
    ok = [p.gamma for p in points if meets_power_constraint(p) and p.gamma is not None]
    return min(ok) if ok else None


def _feasible(results: Results, pair) -> list[Point]:
    return sorted((p for p in results.points_of(pair) if p.feasible),
                  key=lambda p: (p.gamma is None, p.gamma or 0.0))


def panels(results: Results) -> tuple[dict[tuple, tuple[int, int]], int, int]:
    """Where each combination is drawn, (row, column) by pair, and the rows and columns: a
    column per cell pair, a row per combination of the other swept values (cycle, E_tot, …),
    in the order of the results."""
    cells, rests = results.grid()
    where = {p: (rests.index(p[results.cells_in(p):]), cells.index(p[:results.cells_in(p)]))
             for p in results.pairs()}
    return where, max(len(rests), 1), max(len(cells), 1)


def _color(pair, where: dict) -> str:
    """One colour per cell pair, the same in every panel."""
    return COLORS[where[pair][1] % len(COLORS)]


def _grid_step(results: Results) -> float:
    g = sorted({p.gamma for p in results.points})
    return float(min(np.diff(g))) if len(g) > 1 else 0.1


# -- Fig. 4 ---------------------------------------------------------------------------------

def fig4_data(results: Results) -> dict:
    out = {}
    for pair in results.pairs():
        pts = _feasible(results, pair)
        opt = results.optimum(pair)
        stores = results.points_of(pair)[0].store_names
        out[pair] = {
            "title": pair_title(results.points_of(pair)),
            "gamma": np.array([p.gamma for p in pts]),
            "breakdown": breakdown(stores),
            **{k: np.array([p.metrics[k] for p in pts]) for k, _ in breakdown(stores)},
            "J_E_kWh": np.array([p.metrics["J_E_kWh"] for p in pts]),
            # the SoC each store used (stores in reverse: the paper's hp, he order)
            "soc_used": {s: np.array([-p.metrics[f"dSoC_{s}"] for p in pts])
                         for s in reversed(stores)},
            "constraint_gamma": power_constraint_gamma(results.points_of(pair)),
            "optimum_gamma": None if opt is None else opt.gamma,
        }
    return out


def fig4(results: Results) -> tuple[Figure, dict]:
    """Two panels (breakdown above, SoC used below) per combination, on a grid of
    cell pairs (columns) by other swept values (rows)."""
    data = fig4_data(results)
    where, rows, cols = panels(results)
    fig = Figure(figsize=(4.6 * cols, 7.2 * rows), layout="constrained")
    axes = fig.subplots(2 * rows, cols, squeeze=False, sharex="col")
    for ax in axes.flat:
        ax.set_visible(False)  # shown when a combination is drawn there
    width = 0.8 * _grid_step(results)
    for pair, d in data.items():
        row, col = where[pair]
        d["panel"] = (row, col)
        top, bottom = axes[2 * row][col], axes[2 * row + 1][col]
        top.set_visible(True)
        bottom.set_visible(True)
        base = np.zeros(len(d["gamma"]))
        for (key, label), color in zip(d["breakdown"], COLORS, strict=False):
            top.bar(d["gamma"], d[key], width, bottom=base, label=label, color=color)
            base = base + d[key]
        if len(d["gamma"]):
            lo = 0.97 * float(np.min(d["E_shaft_kWh"]))
            top.set_ylim(lo, lo + 1.15 * (float(np.max(base)) - lo))
        for k, (store, used) in enumerate(d["soc_used"].items()):
            bottom.plot(d["gamma"], used, "os^vD"[k % 5] + "-", ms=3, label=f"{store} pack",
                        color=(COLORS[3], COLORS[0], *COLORS)[k % (len(COLORS) + 2)])
        for ax in (top, bottom):
            if d["constraint_gamma"] is not None:
                ax.axvline(d["constraint_gamma"], color="k", ls="--", lw=1,
                           label="power constraint")
            ax.grid(True, alpha=0.3)
        if d["optimum_gamma"] is not None:
            i = int(np.flatnonzero(d["gamma"] == d["optimum_gamma"])[0])
            star, = top.plot([d["gamma"][i]], [base[i]], marker="*", ms=12, color="gold",
                             mec="k", ls="none", label=f"optimum γ = {d['optimum_gamma']:g}")
            top.legend(handles=[star], fontsize=7, loc="upper left")
        title = pair_title(results.points_of(pair), sep="\n")
        top.set_title(f"{title}: energy breakdown", fontsize=9)
        bottom.set_title(f"{title}: SoC used", fontsize=9)
        top.set_ylabel("energy [kWh] (axis not from 0)")
        bottom.set_ylabel("SoC used  −ΔSoC [-]")
        bottom.set_xlabel("γ  (the topology's energy share)")
        bottom.legend(fontsize=7)
    row, col = where[results.pairs()[0]] if data else (0, 0)
    handles, labels = axes[2 * row][col].get_legend_handles_labels()
    keep = [i for i, lab in enumerate(labels) if not lab.startswith("optimum")]
    fig.legend([handles[i] for i in keep], [labels[i] for i in keep], loc="outside lower center",
               ncols=6, fontsize=8)
    fig.suptitle(f"{results.study}: energy breakdown and ΔSoC over γ "
                 f"(objective {results.objective}, "
                 f"cycle {', '.join(c['name'] for c in results.cycles)})")
    return fig, data


# -- Fig. 5 ---------------------------------------------------------------------------------

def densities(p: Point) -> tuple[float, float]:
    """(power density W/kg, energy density Wh/kg) of a design's cells: the power available on
    the bus (the design constraint on P_design) and the stores' rated energy over the cell
    mass."""
    mass = p.metrics["mass_cells_kg"]
    energy = sum(p.extra[f"E_{s}_kWh"] for s in p.store_names) * 1000.0
    return p.extra["P_deliverable_kW"] * 1000.0 / mass, energy / mass


def fig5_data(results: Results, lossless: Results | None = None) -> dict:
    out = {}
    for pair in results.pairs():
        pts = _feasible(results, pair)
        dens = np.array([densities(p) for p in pts]).reshape(-1, 2)
        opt = results.optimum(pair)
        ideal = lossless.optimum(pair) if lossless is not None else None
        if ideal is not None:  # drawn on the curve: the same design with the real converter
            ideal = next((p for p in pts if p.gamma == ideal.gamma), ideal)
        out[pair] = {
            "title": pair_title(results.points_of(pair)),
            "gamma": np.array([p.gamma for p in pts]),
            "power_density_W_per_kg": dens[:, 0], "energy_density_Wh_per_kg": dens[:, 1],
            "optimum": None if opt is None else densities(opt),
            "optimum_gamma": None if opt is None else opt.gamma,
            "lossless_optimum": None if ideal is None else densities(ideal),
            "lossless_optimum_gamma": None if ideal is None else ideal.gamma,
        }
    return out


def _rows_of_axes(results: Results, height: float):
    """A figure with one axes per combination of the other swept values (one for the paper),
    the panel of each pair, and the axes list."""
    where, rows, _ = panels(results)
    fig = Figure(figsize=(7.5, height * rows), layout="constrained")
    return fig, where, list(fig.subplots(rows, 1, squeeze=False)[:, 0])


def _finish_rows(fig: Figure, axes: list, rests: list[tuple], title: str, xlabel: str,
                 ylabel: str) -> None:
    """The figure's title above all, each row's swept values (cycle=…, E_tot=…) above it,
    axis labels, grid and legend on every axes."""
    fig.suptitle(title, fontsize=10)
    for row, ax in enumerate(axes):
        rest = rests[row] if row < len(rests) else ()
        if rest:
            ax.set_title(" ".join(rest), fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)


def fig5(results: Results, lossless: Results | None = None) -> tuple[Figure, dict]:
    data = fig5_data(results, lossless)
    fig, where, axes = _rows_of_axes(results, 5.6)
    for pair, d in data.items():
        d["panel"] = where[pair]
        ax, color = axes[where[pair][0]], _color(pair, where)
        ax.plot(d["power_density_W_per_kg"], d["energy_density_Wh_per_kg"], ".-", ms=4, lw=0.8,
                color=color, label=d["title"])
        if d["optimum"] is not None:
            ax.plot(*d["optimum"], "o", ms=13, mfc="none", mec=color, mew=2,
                    label=f"optimum γ = {d['optimum_gamma']:g}")
        if d["lossless_optimum"] is not None:
            ax.plot(*d["lossless_optimum"], "^", ms=10, color=color, mec="k",
                    label=f"optimum, lossless DC-DC γ = {d['lossless_optimum_gamma']:g}")
    _finish_rows(fig, axes, results.grid()[1],
                 f"{results.study}: energy vs power density of the feasible designs",
                 "power density  bus power / cell mass [W/kg]",
                 "energy density  rated energy / cell mass [Wh/kg]")
    return fig, data


# -- J_TCO ----------------------------------------------------------------------------------

def tco_data(results: Results) -> dict:
    out = {}
    for pair in results.pairs():
        pts = _feasible(results, pair)
        cost = np.array([p.metrics["J_TCO_usd"] for p in pts])
        i = int(np.argmin(cost)) if len(cost) else None
        out[pair] = {"title": pair_title(results.points_of(pair)),
                     "gamma": np.array([p.gamma for p in pts]), "J_TCO_usd": cost,
                     "minimum": None if i is None else (pts[i].gamma, float(cost[i])),
                     "constraint_gamma": power_constraint_gamma(results.points_of(pair))}
    return out


def fig_tco(results: Results) -> tuple[Figure, dict]:
    data = tco_data(results)
    fig, where, axes = _rows_of_axes(results, 4.8)
    for pair, d in data.items():
        d["panel"] = where[pair]
        ax, color = axes[where[pair][0]], _color(pair, where)
        ax.plot(d["gamma"], d["J_TCO_usd"], ".-", ms=4, color=color, label=d["title"])
        if d["minimum"] is not None:
            ax.plot(*d["minimum"], "o", ms=11, mfc="none", mec=color, mew=2,
                    label=f"minimum γ = {d['minimum'][0]:g}")
        if d["constraint_gamma"] is not None:
            ax.axvline(d["constraint_gamma"], color=color, ls=":", lw=1)
    _finish_rows(fig, axes, results.grid()[1],
                 f"{results.study}: total cost of ownership over γ\n(control objective "
                 f"{results.objective}; dotted: power constraint)",
                 "γ  (the topology's energy share)", "J_TCO [USD]")
    return fig, data


# -- writing --------------------------------------------------------------------------------

FIGURES: dict[str, Callable] = {"fig4_energy_breakdown": fig4, "fig5_density": fig5,
                                "fig_tco": fig_tco}


def write_figures(results: Results, out_dir: str | Path, lossless: Results | None = None,
                  formats=("png", "svg"), dpi: int = 150) -> FigureSet:
    """Write every figure as PNG and SVG into ``out_dir``; return the files and the data."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = FigureSet()
    for name, draw in FIGURES.items():
        fig, data = draw(results, lossless) if draw is fig5 else draw(results)
        written.data[name] = data
        written.files[name] = []
        for fmt in formats:
            target = out_dir / f"{name}.{fmt}"
            with atomic_path(target) as tmp:
                fig.savefig(tmp, format=fmt, dpi=dpi)
            written.files[name].append(target)
    return written
