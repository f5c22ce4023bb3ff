"""The terminal tables: columns stay aligned when a value is missing."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import hessdsl
from hessdsl.results.store import efficiencies
from hessdsl.views.tables import pair_table

SHORT = Path(__file__).parent / "data" / "short_study.hess"


def test_missing_efficiencies_keep_the_columns_aligned():
    results = hessdsl.load(SHORT, gamma=[0.25, 0.5]).run()
    # the first pair's designs as if the he pack carried nothing (eff_he, eff_dc undefined)
    first = results.pairs()[0]
    results.points = [replace(p, metrics={**p.metrics, "E_ec_he_kWh": 0.0},
                              extra={**p.extra, "E_he_abs_kWh": 0.0})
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
    assert rows[0].split()[-4:-2] == ["-", "-"]
