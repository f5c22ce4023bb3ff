"""`hess fit --table`: a cell's table written from measured points, the rest fitted
(hessdsl/fit/table.py, docs/fit.md).

Independent checks: numpy's own linear interpolation of the points read with numpy, a
closed-form voltage (table minus R0·I) recovered exactly, PyBaMM's DFN of the LG M50
(tests/data/fit/*.csv), and the written cell run in a study with its energy balance.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_fit import modifiers_of, value_of

from hessdsl import cli
from hessdsl.fit import fit_cell
from hessdsl.lang import ast
from hessdsl.model.tables import uniform_step

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "fit"
RATES = ("lgm50_0.1C", "lgm50_0.5C", "lgm50_1C", "lgm50_2C")


def from_fit_file(fit_file: str, out: Path, *more: str):
    """fit_cell with the options of a fit file, as `hess fit @FILE` runs it."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(REPO)
        args = cli._parser().parse_args(["fit", f"@{fit_file}", "--out", str(out), *more])
        return fit_cell(**cli.fit_options(args))


@pytest.fixture(scope="module")
def thevenin(tmp_path_factory):
    """HESS.Cells.TheveninCell: the OCV table from PyBaMM's open-circuit points, R0, R1, C1
    fitted on the pulses (tests/data/fit/lgm50_table.fit)."""
    folder = tmp_path_factory.mktemp("lgm50_table")
    return from_fit_file("tests/data/fit/lgm50_table.fit", folder / "LGM50Table.hess")


def test_the_ocv_table_is_the_points_on_an_even_grid(thevenin):
    (table,) = thevenin.tables
    assert thevenin.fitted == ("R0", "R1", "C1")  # the table is data, not least squares
    text = np.loadtxt(DATA / "lgm50_ocv.csv", delimiter=",", comments="#", skiprows=2)
    mods, _ = modifiers_of(thevenin.path)
    soc = 1 - text[:, 0] / value_of(mods["Q"])  # the cell's SoC = 1 - It/Q at the points
    ocv = text[:, 1]
    assert isinstance(mods["soc"], ast.Range)  # written start:step:stop
    (grid,) = table.grid
    h = uniform_step(tuple(grid))
    assert h == pytest.approx(0.01)  # the round step below the points' mean spacing
    assert grid[0] <= soc.min() < grid[0] + h
    assert grid[-1] - h < soc.max() <= grid[-1]
    inside = (grid >= soc.min()) & (grid <= soc.max())
    order = np.argsort(soc)
    assert table.table[inside] == pytest.approx(np.interp(grid[inside], soc[order],
                                                          ocv[order]), abs=1e-7)
    written = np.array([value_of(v) for v in mods["ocv"].items])
    assert written == pytest.approx(table.table, abs=1e-12)
    follow = np.interp(soc, grid, table.table) - ocv
    assert table.rms == pytest.approx(np.sqrt(np.mean(follow**2)))
    assert table.rms < 0.003  # V
    assert "ocv from 60 points of lgm50_ocv on soc = " in thevenin.text


def test_thevenin_with_the_table_on_the_drive_profile_and_every_rate(thevenin, capsys):
    every = {r.data.name: r for r in thevenin.sets + thevenin.checks}
    assert every["lgm50_drive"].rms[0] <= 0.035  # V
    for name in (*RATES, "lgm50_drive"):
        assert abs(every[name].energy_error) <= 0.01, name
    for p in ("R0", "R1", "C1"):
        assert 0 < thevenin.stderr[p] < 0.05 * thevenin.values[p]
    assert thevenin.unset == []
    path = str(thevenin.path)
    assert cli.main(["check", path]) == 0
    assert cli.main(["fmt", "--check", path]) == 0
    capsys.readouterr()


def test_the_table_alone_beats_the_tremblay_law_at_low_rate(tmp_path):
    """0.1C: a Rint cell with the OCV table (R0 fitted) against GenericCell's five-parameter
    Tremblay law fitted to the same curve."""
    table = from_fit_file("tests/data/fit/lgm50_table_rint.fit", tmp_path / "LGM50Rint.hess")
    law = fit_cell([DATA / "lgm50_0.1C.csv"], "G5", base="HESS.Cells.GenericCell",
                   fit=["V0", "K", "A", "m", "B"], like="HESS.Cells.NMC_VTC4",
                   settings=[("Q", "5", "--set Q")], out=tmp_path / "G5.hess", write=False)
    assert table.sets[0].rms[0] < 0.5 * law.sets[0].rms[0]
    assert table.sets[0].rms[0] < 0.008  # V
    assert cli.main(["check", "--lib", str(DATA), str(table.path)]) == 0


def test_the_written_cell_runs_in_a_study(thevenin, run_cli, tmp_path):
    """The fitted cell as the high-energy store of the paper's topology (WLTC 3b low phase):
    feasible, used, and each store's energy balance closes."""
    shutil.copy(thevenin.path, tmp_path / "LGM50Table.hess")
    study = shutil.copy(DATA / "TableStudy.hess", tmp_path / "TableStudy.hess")
    out = tmp_path / "run.json"
    code, _, err = run_cli("run", study, "--quiet", "--json", out)
    assert code == 0, err
    (pair,) = json.loads(out.read_text(encoding="utf-8"))["pairs"]
    assert pair["he"] == "LGM50Table"
    points = pair["points"]
    assert all(p["feasible"] for p in points)
    assert any(p["E_t_he_kWh"] > 0 for p in points)
    for p in points:
        for s in ("he", "hp"):
            assert p[f"E_ec_{s}_kWh"] - p[f"E_t_{s}_kWh"] == pytest.approx(
                p[f"E_loss_{s}_kWh"], rel=1e-6, abs=1e-12)


def test_a_table_from_points_in_the_cells_own_argument(tmp_path):
    """Points given at SoC itself, uneven; a voltage made from the table they resample to
    (numpy's interpolation onto 0:0.1:1) minus R0·I: R0 comes back exactly."""
    soc = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0])
    ocv = 3.0 + 1.1 * soc - 0.3 * soc**2 + 0.15 * np.exp(-30 * soc)
    points = tmp_path / "ocv.csv"
    rows = (f"{float(a)!r},{float(b)!r}" for a, b in zip(soc, ocv, strict=True))
    points.write_text("SoC,Voc [V]\n" + "\n".join(rows) + "\n", encoding="utf-8")
    grid = np.linspace(0, 1, 11)  # the round step (0.1) at or below the mean spacing (0.125)
    It = np.linspace(0.0, 1.9, 40)  # A*h of Q = 2 A*h
    voltage = np.interp(1 - It / 2, grid, np.interp(grid, soc, ocv)) - 0.04 * 2.0
    data = tmp_path / "c.csv"
    rows = (f"{float(a)!r},2,{float(v)!r}" for a, v in zip(It, voltage, strict=True))
    data.write_text("It [A*h],I [A],V [V]\n" + "\n".join(rows) + "\n", encoding="utf-8")
    fit = fit_cell([data], "Synthetic", base="MyCells.TableRint", fit=["R0"],
                   settings=[("Q", "2 [A*h]", "--set Q"), ("R0", "0.01", "--set R0")],
                   lib_paths=[DATA], out=tmp_path / "Synthetic.hess",
                   tables=[("ocv", str(points), "--table ocv")])
    (table,) = fit.tables
    assert table.grid[0] == pytest.approx(grid)
    assert table.table == pytest.approx(np.interp(grid, soc, ocv), abs=1e-7)  # 8 digits
    assert fit.values["R0"] == pytest.approx(0.04, rel=1e-5)
    assert fit.sets[0].rms[0] < 1e-7


BAD_TABLES = [
    (["--table", "R0=ocv.csv"],
     "--table R0: error: 'HESS.Cells.TheveninCell' has no table whose values are 'R0'"),
    (["--table", "ocv"], "cannot read '--table ocv'"),
    (["--table", "ocv=ocv.csv", "--table", "ocv=d.csv"],
     "--table ocv: error: this table is given twice"),
    (["--table", "ocv=novoc.csv"], "novoc.csv:1:1: error: the points of the table 'ocv' need a "
                                   "column 'Voc' (the variable it defines)"),
    (["--base", "HESS.Cells.TableCell", "--fit", "Q", "--table", "ocv=ocv.csv"],
     "TableCell.hess:13:7: error: the table 'r' is on the points soc, temp of 'ocv' too: hess "
     "fit writes them on one grid, so it needs the points of both"),
]


@pytest.mark.parametrize("options,expected", BAD_TABLES)
def test_bad_tables(tmp_path, capsys, monkeypatch, options, expected):
    monkeypatch.chdir(tmp_path)
    Path("d.csv").write_text("It,V,I\n0,4.1,1\n1,3.8,1\n2,3.6,1\n3,3.3,1\n", encoding="utf-8")
    Path("ocv.csv").write_text("It,Voc\n0,4.1\n1,3.8\n2,3.6\n3,3.3\n", encoding="utf-8")
    Path("novoc.csv").write_text("It,V\n0,4.1\n1,3.8\n2,3.6\n3,3.3\n", encoding="utf-8")
    thevenin = ["--base", "HESS.Cells.TheveninCell", "--fit", "R0", "--set", "R1=0.01",
                "--set", "C1=100"]
    rc = cli.main(["fit", "d.csv", "--name", "X", "--set", "Q=4",
                   *([] if "--base" in options else thevenin), *options])
    out, err = capsys.readouterr()
    assert rc == 1, out
    assert expected in err, err
    assert "Traceback" not in err
