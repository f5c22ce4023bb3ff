"""Paper figures: files are valid images and the plotted data are the results' numbers."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import hessdsl
from hessdsl import cli
from hessdsl.views import figures

SHORT = Path(__file__).parent / "data" / "short_study.hess"


@pytest.fixture(scope="module")
def runs():
    study = hessdsl.load(SHORT)
    results = study.run()
    lossless_study = study.lossless()
    return study, results, lossless_study, lossless_study.run()


def feasible(results, pair):
    return sorted((p for p in results.points_of(pair) if p.feasible), key=lambda p: p.gamma)


def test_lossless_twin_has_an_ideal_converter(runs):
    study, results, lossless_study, lossless = runs
    topo = study.compiled.groups[0].roles["topology"]
    assert all(g.params[f"{topo}.dcdc.eta"] == pytest.approx(1.0)
               for g in lossless_study.compiled.groups)
    assert all(np.all(np.asarray(g.params[f"{topo}.dcdc.eta"]) == 0.98)
               for g in study.compiled.groups)
    assert [p.gamma for p in lossless.points] == [p.gamma for p in results.points]
    # no DC-DC losses without losses in the converter
    assert all(p.metrics["E_loss_dc_kWh"] == pytest.approx(0.0, abs=1e-12)
               for p in lossless.points if p.feasible)


def test_fig4_shows_the_breakdown_and_soc_of_the_results(runs):
    _, results, _, _ = runs
    fig, data = figures.fig4(results)
    assert list(data) == results.pairs()
    axes = fig.axes
    n = len(results.pairs())
    for col, pair in enumerate(results.pairs()):
        pts = feasible(results, pair)
        d = data[pair]
        assert d["gamma"].tolist() == [p.gamma for p in pts]
        assert [k for k, _ in d["breakdown"]] == ["E_shaft_kWh", "E_loss_em_kWh",
                                                  "E_loss_dc_kWh", "E_loss_hp_kWh",
                                                  "E_loss_he_kWh"]
        for key, _ in d["breakdown"]:
            assert d[key].tolist() == [p.metrics[key] for p in pts]
        stacked = sum(d[key] for key, _ in d["breakdown"])
        np.testing.assert_allclose(stacked, [p.metrics["J_E_kWh"] for p in pts], rtol=1e-9)
        assert list(d["soc_used"]) == ["hp", "he"]
        assert d["soc_used"]["hp"].tolist() == [-p.metrics["dSoC_hp"] for p in pts]
        assert d["soc_used"]["he"].tolist() == [-p.metrics["dSoC_he"] for p in pts]
        assert d["optimum_gamma"] == results.optimum(pair).gamma
        # γ = 0 fails the design constraint (P_avail < P_design), γ = 0.25 meets it
        assert d["constraint_gamma"] == 0.25
        assert not figures.meets_power_constraint(results.points_of(pair)[0])
        # what is drawn: the first bar container holds E_shaft, the SoC lines hold ΔSoC
        top, bottom = axes[col], axes[n + col]
        assert top.containers[0].datavalues.tolist() == d["E_shaft_kWh"].tolist()
        assert [b.get_x() + b.get_width() / 2 for b in top.containers[0]] == \
            pytest.approx(d["gamma"].tolist())
        assert bottom.lines[0].get_ydata().tolist() == d["soc_used"]["hp"].tolist()
        assert any(line.get_xdata()[0] == 0.25 for line in top.lines)  # constraint line


def test_fig5_densities_and_optima(runs):
    _, results, _, lossless = runs
    fig, data = figures.fig5(results, lossless)
    ax = fig.axes[0]
    for k, pair in enumerate(results.pairs()):
        pts = feasible(results, pair)
        d = data[pair]
        mass = np.array([p.metrics["mass_cells_kg"] for p in pts])
        energy = np.array([p.extra["E_hp_kWh"] + p.extra["E_he_kWh"] for p in pts]) * 1000
        power = np.array([p.extra["P_deliverable_kW"] for p in pts]) * 1000
        np.testing.assert_allclose(d["energy_density_Wh_per_kg"], energy / mass, rtol=1e-12)
        np.testing.assert_allclose(d["power_density_W_per_kg"], power / mass, rtol=1e-12)
        opt = results.optimum(pair)
        assert d["optimum_gamma"] == opt.gamma
        assert d["optimum"] == pytest.approx(figures.densities(opt))
        assert d["lossless_optimum_gamma"] == lossless.optimum(pair).gamma
        line = ax.lines[3 * k]
        np.testing.assert_allclose(line.get_xdata(), d["power_density_W_per_kg"])
        np.testing.assert_allclose(line.get_ydata(), d["energy_density_Wh_per_kg"])
        assert ax.lines[3 * k + 1].get_marker() == "o"
        assert ax.lines[3 * k + 2].get_marker() == "^"


def test_tco_figure(runs):
    _, results, _, _ = runs
    fig, data = figures.fig_tco(results)
    for pair in results.pairs():
        pts = feasible(results, pair)
        d = data[pair]
        assert d["J_TCO_usd"].tolist() == [p.metrics["J_TCO_usd"] for p in pts]
        best = min(pts, key=lambda p: p.metrics["J_TCO_usd"])
        assert d["minimum"] == (best.gamma, best.metrics["J_TCO_usd"])


def test_files_are_valid_png_and_svg(runs, tmp_path):
    _, results, _, lossless = runs
    written = figures.write_figures(results, tmp_path, lossless)
    assert set(written.files) == set(figures.FIGURES)
    for files in written.files.values():
        png, svg = files
        img = matplotlib.image.imread(png)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
        assert img.std() > 0.01  # not blank
        root = ET.parse(svg).getroot()
        assert root.tag.endswith("svg")
    assert written.data["fig4_energy_breakdown"][results.pairs()[0]]["optimum_gamma"] == \
        results.optimum(results.pairs()[0]).gamma
    assert not list(tmp_path.glob(".*"))


def test_hess_figures_command(tmp_path, capsys):
    out = tmp_path / "figs"
    assert cli.main(["figures", str(SHORT), "--out", str(out), "--gamma", "0.25:0.25:1"]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(printed) == sorted(str(p) for p in out.iterdir())
    assert {p.suffix for p in out.iterdir()} == {".png", ".svg"} and len(printed) == 6


def test_a_cycle_sweep_is_drawn_as_a_grid_of_cycles_by_pairs(tmp_path):
    """3 cycles x 2 cell pairs: Fig. 4 has a row of panels per cycle and a column per pair,
    Fig. 5 and J_TCO an axes per cycle; every combination is drawn where panels() says."""
    results = hessdsl.load(Path(__file__).parent / "data" / "solve" / "cycles.hess").run()
    where, rows, cols = figures.panels(results)
    assert (rows, cols) == (3, 2)
    assert where[("NCA_M35A", "LTO32140", "cycle=FastUS06")] == (1, 1)
    fig, data = figures.fig4(results)
    grid = np.array(fig.axes).reshape(2 * rows, cols)
    for pair, d in data.items():
        row, col = d["panel"]
        top, bottom = grid[2 * row][col], grid[2 * row + 1][col]
        assert pair[2] in top.get_title() and pair[2] in bottom.get_title()
        if len(d["gamma"]):
            assert top.containers[0].datavalues.tolist() == d["E_shaft_kWh"].tolist()
            assert bottom.lines[0].get_ydata().tolist() == d["soc_used"]["hp"].tolist()
    for draw in (figures.fig5, figures.fig_tco):
        fig, data = draw(results)
        assert len(fig.axes) == rows
        for pair, d in data.items():
            ax = fig.axes[d["panel"][0]]
            assert ax.get_title() == pair[2]
            label = figures.pair_title(results.points_of(pair))
            assert any(line.get_label() == label for line in ax.lines), (pair, label)
    written = figures.write_figures(results, tmp_path)
    assert all(f.stat().st_size > 0 for files in written.files.values() for f in files)
