"""Results as data: the design table (pandas, Arrow, Parquet) holds exactly the JSON values,
one row per design; time traces as wide or long frames and Parquet files."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import hessdsl
from hessdsl import cli
from hessdsl.diagnostics import HessError

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "models" / "paper_study.hess"
TWO_SWEEPS = REPO / "tests" / "data" / "editor" / "two_sweeps.hess"


@pytest.fixture(scope="module")
def paper_files(tmp_path_factory):
    """`hess run` of the paper study on a small γ grid, with JSON and Parquet files."""
    out = tmp_path_factory.mktemp("paper")
    assert cli.main(["run", str(PAPER), "--gamma", "0.4:0.1:0.6", "--quiet",
                     "--json", str(out / "r.json"), "--parquet", str(out / "r.parquet"),
                     "--traces-parquet", str(out / "traces")]) == 0
    return out


def same(a, b) -> bool:
    if a is None or b is None:
        return (a is None or (isinstance(a, float) and math.isnan(a))) and \
            (b is None or (isinstance(b, float) and math.isnan(b)))
    return a == b


def test_the_paper_study_parquet_file_reads_back_equal_to_the_json_values(paper_files):
    doc = json.loads((paper_files / "r.json").read_text())
    table = pq.read_table(paper_files / "r.parquet")
    rows = table.to_pylist()
    expected = [(entry, point) for entry in doc["pairs"] for point in entry["points"]]
    assert table.num_rows == len(expected) == 9
    for row, (entry, point) in zip(rows, expected, strict=True):
        for key, value in point.items():
            assert same(row[key], value), (key, row[key], value)
        assert (row["he"], row["hp"], row["hp_chemistry"]) == (
            entry["he"], entry["hp"], entry["hp_chemistry"])
        assert row["optimum"] == (point["gamma"] == entry["optimum"]["gamma"])
        if row["optimum"]:
            assert row["eff_em"] == entry["optimum"]["eff_em"]
        assert row["sweep.hess.gamma"] == point["gamma"]
        assert row["cycle.name"] == doc["cycle"]["name"] == "WLTC3b"
    assert table.schema.field("Np_he").type == "int64"
    assert table.schema.field("feasible").type == "bool"


def test_traces_parquet_one_file_per_design(paper_files):
    files = sorted((paper_files / "traces").glob("*.parquet"))
    assert len(files) == 9
    t = pq.read_table(files[0])
    assert t.num_rows == 9000 and t.column_names[0] == "t_s"
    assert np.all(np.diff(t.column("t_s").to_numpy()) > 0)


@pytest.fixture(scope="module")
def two_sweeps():
    return hessdsl.load(TWO_SWEEPS).run(keep_traces=True)


def test_to_pandas_has_a_row_per_design_and_a_column_per_swept_parameter(two_sweeps):
    df = two_sweeps.to_pandas()
    assert len(df) == len(two_sweeps.points) == 4
    assert list(df["sweep.hess.E_tot"]) == [50 * 3.6e6, 50 * 3.6e6, 70 * 3.6e6, 70 * 3.6e6]
    assert list(df["gamma"]) == [0.4, 0.7, 0.4, 0.7]
    assert set(df["sweep"]) == {"E_tot=50 kW*h", "E_tot=70 kW*h"}
    for p, (_, row) in zip(two_sweeps.points, df.iterrows(), strict=True):
        assert row["feasible"] == p.feasible
        for key, value in p.metrics.items():
            assert row[key] == value or not p.feasible
    pivot = df.pivot_table(index="gamma", columns="sweep", values="J_E_kWh")
    assert pivot.shape == (2, 2)
    assert pivot.loc[0.4, "E_tot=70 kW*h"] == df.query(
        "gamma == 0.4 and sweep == 'E_tot=70 kW*h'")["J_E_kWh"].item()
    assert df["optimum"].sum() == 2  # one per combination (cells, energy)


def test_traces_frame_wide_and_long_equal_the_store(two_sweeps):
    p = two_sweeps.points[1]
    wide = two_sweeps.traces_frame(p)
    long = two_sweeps.traces_frame(p, long=True)
    trace = two_sweeps.trace(p)
    assert list(wide.columns) == ["t_s", *trace]
    np.testing.assert_array_equal(wide["t_s"], two_sweeps.time_of(p))
    for name, values in trace.items():
        np.testing.assert_array_equal(wide[name], values)
        np.testing.assert_array_equal(long[long["quantity"] == name]["value"], values)
    assert len(long) == len(wide) * len(trace)


def test_arrow_needs_no_pandas_and_pandas_missing_is_a_user_error(two_sweeps, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)
    assert two_sweeps.to_arrow().num_rows == 4
    with pytest.raises(HessError, match="data frames need pandas"):
        two_sweeps.to_pandas()


def test_the_analysis_example_writes_its_table_and_plot(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("analysis", REPO / "examples" / "analysis.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    example.main(tmp_path, TWO_SWEEPS)
    out = capsys.readouterr().out
    assert "electrochemical energy J_E [kWh]" in out and "the best design" in out
    assert pq.read_table(tmp_path / "designs.parquet").num_rows == 4
    assert (tmp_path / "energy_vs_gamma.png").stat().st_size > 10_000
