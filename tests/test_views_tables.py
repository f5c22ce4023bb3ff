"""The terminal tables: columns stay aligned when a value is missing."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import hessdsl
from hessdsl.results.store import efficiencies
from hessdsl.views.tables import optimum_matrix, pair_table

SHORT = Path(__file__).parent / "data" / "short_study.hess"


def test_missing_efficiencies_keep_the_columns_aligned():
    results = hessdsl.load(SHORT, gamma=[0.25, 0.5]).run()
    # the first pair's designs as if the he pack carried nothing (eff_he, its throughput
    # efficiency and eff_dc undefined)
    first = results.pairs()[0]
    results.points = [replace(p, metrics={**p.metrics, "E_ec_he_kWh": 0.0},
                              extra={**p.extra, "E_conv_abs_kWh": 0.0, "E_abs_he_kWh": 0.0})
                      if p.pair == first else p for p in results.points]
    best = results.optimum(first)
    assert efficiencies(best)["eff_he"] is None and efficiencies(best)["eff_dc"] is None
    lines = pair_table(results).splitlines()
    header = next(ln for ln in lines if ln.startswith("combination"))
    rows = [ln for ln in lines if ln.startswith("NCA_M35A + ")]
    assert len(rows) == 2
    assert {len(r) for r in rows} == {len(header)}
    for column in ("eff he", "eff dc", "eff em", "feasible γ"):
        end = header.index(column) + len(column)
        for r in rows:
            assert r[end - 1] != " ", (column, r)  # right-aligned under its header
            assert end == len(r) or r[end] == " ", (column, r)
    cells = rows[0].split()  # … eff he, eff hp, eff dc, eff em, feasible γ
    assert (cells[-5], cells[-3]) == ("-", "-")


def test_optimum_matrix_of_a_cycle_sweep():
    """A row per cycle, a column per cell pair; each cell is that combination's optimum."""
    results = hessdsl.load(Path(__file__).parent / "data" / "solve" / "cycles.hess").run()
    text = optimum_matrix(results)
    lines = text.splitlines()
    assert lines[0] == "optimum by cycle"
    assert lines[1].split("  ")[-1].strip() == "NCA_M35A + LTO32140"
    rows = {ln.split()[0]: ln for ln in lines[2:]}
    assert list(rows) == ["cycle=Low300", "cycle=FastUS06", "cycle=Low300(repeat=2)"]
    for label, line in rows.items():
        shown = [line.find(f"γ* {best.gamma:.2f}  {best.metrics['J_E_kWh']:.4f} kWh")
                 for best in (results.optimum(("NCA_M35A", hp, label))
                              for hp in ("NMC_VTC4", "LTO32140"))]
        assert 0 < shown[0] < shown[1], (label, line)  # NMC's column, then LTO's
    assert text in pair_table(results)
    # nothing else swept: no matrix
    assert optimum_matrix(hessdsl.load(SHORT, gamma=[0.5]).run()) == ""
