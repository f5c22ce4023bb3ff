"""`hess fit --table` on a grid: a complete Cells.TableCell (OCV and R over SoC and
temperature) from datasheet points (hessdsl/fit/table.py, docs/fit.md).

Independent checks: NCA_M35A's law written out here in numpy (the Tremblay/Song OCV and the
Arrhenius resistance of GenericCell with NCA_M35A's values), the bilinear interpolation
error bound from its second derivatives (SymPy), numpy's own interpolation of the points,
and the written cell in a study against NCA_M35A itself.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from lang_models import flatten
from test_fit_tables import from_fit_file

from hessdsl import cli
from hessdsl.fit import fit_cell
from hessdsl.lang import ast
from hessdsl.model.tables import lookup

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "fit"
POINTS = DATA / "nca_m35a_points.csv"
SOC = np.linspace(0, 1, 21)
TEMP = np.array([273.15, 298.15, 318.15])

# NCA_M35A (models/HESS/Cells/NCA_M35A.hess) and GenericCell's defaults, SI
Q, V0, K, A, B, M = 3.5 * 3600, 3.7111, -0.03386, 0.5227, 2.8571 / 3600, 1.05
DV0DT, ALPHA_K, ALPHA_Q, TREF = 1e-4, 1000.0, 5e-4, 298.15
R25, CR, ALPHA_R = 0.040, 0.5, 2000.0


def nca_law(soc, temp, lib=np):
    """(Voc, R) of NCA_M35A at a state of charge and a temperature (K)."""
    it = (1 - soc) * Q
    qt = Q * (1 + ALPHA_Q * (temp - TREF))
    voc = V0 + DV0DT * (temp - TREF) + K * lib.exp(ALPHA_K * (1 / temp - 1 / TREF)) * M * qt \
        / (M * qt - it) + A * lib.exp(-B * it)
    r = R25 * (1 + CR * (1 - soc) ** 2) * lib.exp(ALPHA_R * (1 / temp - 1 / TREF))
    return voc, r


@pytest.fixture(scope="module")
def nca(tmp_path_factory):
    """Cells.TableCell from the datasheet points (tests/data/fit/nca_table.fit)."""
    folder = tmp_path_factory.mktemp("nca_table")
    fit = from_fit_file("tests/data/fit/nca_table.fit", folder / "NCA_M35A_3T.hess")
    tables = {eq.lhs.name[0]: eq.rhs for eq in flatten(fit.path, "NCA_M35A_3T").equations
              if isinstance(eq.rhs, ast.Table)}
    return fit, tables


def test_the_points_are_the_law():
    rows = np.loadtxt(POINTS, delimiter=",", comments="#", skiprows=6)
    voc, r = nca_law(rows[:, 0], rows[:, 1] + 273.15)
    assert rows[:, 2] == pytest.approx(voc, rel=1e-9)
    assert rows[:, 3] / 1e3 == pytest.approx(r, rel=1e-9)


def test_the_written_tables_are_the_law_at_the_points(nca):
    fit, tables = nca
    assert fit.fitted == () and fit.sets == [] and fit.unset == []
    assert {t.call.values for t in fit.tables} == {"ocv", "r"}
    for name in ("Voc", "R"):
        grid = tables[name].grid
        assert grid[0] == pytest.approx(SOC, abs=1e-15) and grid[1] == pytest.approx(TEMP)
    s, t = np.meshgrid(SOC, TEMP, indexing="ij")
    voc, r = nca_law(s, t)
    assert lookup(tables["Voc"], s, t) == pytest.approx(voc, rel=5e-8)  # 8 digits written
    assert lookup(tables["R"], s, t) == pytest.approx(r, rel=5e-8)
    assert "soc = 0:0.05:1 × temp = {273.15, 298.15, 318.15} [K], 21 × 3 values" in fit.text
    assert cli.main(["check", str(fit.path)]) == 0
    assert cli.main(["fmt", "--check", str(fit.path)]) == 0


def bilinear_bound(which: int) -> np.ndarray:
    """Per grid cell: h_s²/8 max|f_ss| + h_T²/8 max|f_TT| of the law (the error bound of
    bilinear interpolation), the maxima over a 21 × 21 sample of the cell."""
    s, t = sp.symbols("s t")
    f = nca_law(s, t, lib=sp)[which]
    f_ss, f_tt = (sp.lambdify((s, t), sp.diff(f, x, 2), "numpy") for x in (s, t))
    bound = np.empty((len(SOC) - 1, len(TEMP) - 1))
    for i in range(len(SOC) - 1):
        for j in range(len(TEMP) - 1):
            a, b = np.meshgrid(np.linspace(SOC[i], SOC[i + 1], 21),
                               np.linspace(TEMP[j], TEMP[j + 1], 21), indexing="ij")
            bound[i, j] = (np.diff(SOC[i:i + 2])[0] ** 2 / 8 * np.max(np.abs(f_ss(a, b)))
                           + np.diff(TEMP[j:j + 2])[0] ** 2 / 8 * np.max(np.abs(f_tt(a, b))))
    return bound


def test_between_the_points_within_the_bilinear_error_bound(nca):
    _, tables = nca
    rng = np.random.default_rng(7)
    i = rng.integers(0, len(SOC) - 1, 4000)
    j = rng.integers(0, len(TEMP) - 1, 4000)
    s = SOC[i] + rng.random(4000) * 0.05
    t = TEMP[j] + rng.random(4000) * np.diff(TEMP)[j]
    for which, name, digits in ((0, "Voc", 5e-8), (1, "R", 5e-9)):
        error = np.abs(lookup(tables[name], s, t) - nca_law(s, t)[which])
        assert np.all(error <= bilinear_bound(which)[i, j] * 1.02 + digits), name
    # measured (docs/fit.md): where the paper study runs (SoC 0.8-0.9, 25-26 degC) 1.06e-3
    # and 3.5e-3; over the grid above SoC 0.05 8.7e-3 (Voc), 6.2e-2 (R: Arrhenius between
    # 0 and 25 degC)
    near = (s > 0.8) & (s < 0.9) & (t > 298.15) & (t < 299)
    voc_error = np.abs(lookup(tables["Voc"], s, t) / nca_law(s, t)[0] - 1)
    r_error = np.abs(lookup(tables["R"], s, t) / nca_law(s, t)[1] - 1)
    assert voc_error[near].max() < 1.2e-3 and r_error[near].max() < 4e-3
    assert voc_error[s > 0.05].max() < 0.01 and r_error.max() < 0.07


def test_the_written_cell_runs_a_study_like_the_law(nca, run_cli, tmp_path):
    """J_E of the written cell as the high-energy store against NCA_M35A's (WLTC 3b low phase
    from SoC 0.9 at 25 degC, grid points of the table: the difference is rounding), and each
    store's energy balance."""
    fit, _ = nca
    shutil.copy(fit.path, tmp_path / "NCA_M35A_3T.hess")
    study = shutil.copy(DATA / "TableCellStudy.hess", tmp_path / "TableCellStudy.hess")
    code, _, err = run_cli("run", study, "--quiet", "--json", tmp_path / "run.json")
    assert code == 0, err
    runs = {p["he"]: p["points"] for p in
            json.loads((tmp_path / "run.json").read_text(encoding="utf-8"))["pairs"]}
    for table, law in zip(runs["NCA_M35A_3T"], runs["NCA_M35A"], strict=True):
        assert table["feasible"] and law["feasible"]
        assert table["J_E_kWh"] == pytest.approx(law["J_E_kWh"], rel=1e-6)
        for s in ("he", "hp"):
            assert table[f"E_ec_{s}_kWh"] - table[f"E_t_{s}_kWh"] == pytest.approx(
                table[f"E_loss_{s}_kWh"], rel=1e-6, abs=1e-12)


def test_a_discharge_checked_against_the_written_cell(tmp_path):
    """--check with tables only: a 1C discharge at 25 degC made from the law; the model's
    voltage is off by the tables' linear interpolation along SoC (25 degC is on the grid),
    within h²/8 (max|Voc''| + I max|R''|) of each SoC step."""
    time = np.arange(0.0, 3001.0, 10.0)
    current = 3.5
    soc = 0.9 - current * time / Q  # It starts at 0.1 Q; Euler is exact for a constant I
    voc, r = nca_law(soc, TREF)
    data = write(tmp_path / "c1.csv", "time [s],I [A],T [K],V [V]",
                 [(a, current, TREF, v) for a, v in zip(time, voc - r * current, strict=True)])
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(REPO)
        args = cli._parser().parse_args(["fit", "@tests/data/fit/nca_table.fit", "--check",
                                         str(data), "--out", str(tmp_path / "C.hess")])
        fit = fit_cell(**cli.fit_options(args))
    (checked,) = fit.checks
    x = sp.symbols("x")
    curvature = [sp.lambdify(x, sp.diff(f, x, 2), "numpy")
                 for f in nca_law(x, TREF, lib=sp)]
    k = np.minimum((soc / 0.05).astype(int), len(SOC) - 2)
    bound = [0.05**2 / 8 * (np.max(np.abs(curvature[0](w))) + current * np.max(np.abs(
        curvature[1](w)))) for w in (np.linspace(SOC[i], SOC[i + 1], 41) for i in
                                     range(len(SOC) - 1))]
    error = np.abs(checked.model[0] - (voc - r * current))
    assert np.all(error <= np.array(bound)[k] * 1.02 + 1e-7)
    assert 0.001 < checked.rms[0] < 0.003  # V: 2.3 mV, the exponential zone at 5 % steps
    assert "compared with c1 (check): V RMS" in fit.text


def test_points_at_one_temperature_give_a_table_constant_in_temperature(tmp_path, capsys):
    rows = [ln for ln in POINTS.read_text(encoding="utf-8").splitlines()
            if not ln.startswith("#")]
    one = tmp_path / "one.csv"
    one.write_text("\n".join([rows[0], *(r for r in rows[1:] if r.split(",")[1] == "25")])
                   + "\n", encoding="utf-8")
    out = tmp_path / "NCA25.hess"
    assert cli.main(["fit", "--base", "HESS.Cells.TableCell", "--like",
                     "HESS.Cells.NCA_M35A_Table", "--table", f"ocv={one}", "--table",
                     f"r={one}", "--name", "NCA25", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "temp = {298.15} [K], 21 × 1 values" in printed
    assert "one T only: the table is the same at every T" in printed
    assert "copied from HESS.Cells.NCA_M35A_Table: chemistry" in printed
    assert "ocv = {" not in printed.split("\n")[0]  # the like cell's tables are replaced
    assert cli.main(["check", str(out)]) == 0
    tables = {eq.lhs.name[0]: eq.rhs for eq in flatten(out, "NCA25").equations
              if isinstance(eq.rhs, ast.Table)}
    assert len(tables["Voc"].grid) == 1  # constant along T: the language drops the axis
    voc, r = nca_law(SOC, 298.15)
    assert lookup(tables["Voc"], SOC) == pytest.approx(voc, rel=5e-8)
    assert lookup(tables["R"], SOC) == pytest.approx(r, rel=5e-8)


def test_a_table_cell_from_pybamm_hppc_points(tmp_path):
    """PyBaMM's HPPC of the LG M50 at 0, 25, 45 degC (tests/data/fit/make_table_points.py)
    as OCV and 10 s DCIR tables, against PyBaMM's 1C discharges at 0, 10 (between the
    tables' temperatures) and 45 degC: the Rint cell with a 10 s resistance misses the
    DFN's diffusion polarisation at the end of an hour at 1C, alike at every temperature."""
    fit = from_fit_file("tests/data/fit/lgm50_tablecell.fit", tmp_path / "LGM50TableCell.hess")
    ocv, r = fit.tables
    assert ocv.grid[0] == pytest.approx(np.linspace(0, 1, 11))
    assert ocv.grid[1] == pytest.approx(TEMP) and r.grid[1] == pytest.approx(TEMP)
    assert ocv.rms < 0.007 and r.rms < 0.0005  # V, Ohm: the points are 0.103 apart, the grid 0.1
    checks = {c.data.name: c for c in fit.checks}
    for name in ("lgm50_1C_0degC", "lgm50_1C_10degC", "lgm50_1C_45degC"):
        assert checks[name].rms[0] < 0.115, name  # V
        assert 0 < checks[name].energy_error < 0.03, name
    assert cli.main(["check", str(fit.path)]) == 0


def write(path: Path, header: str, rows) -> Path:
    path.write_text(header + "\n" + "\n".join(",".join(repr(float(v)) for v in row)
                                              for row in rows) + "\n", encoding="utf-8")
    return path


def test_curves_of_different_spacing_and_order_on_one_grid(tmp_path):
    """Two temperatures in degC, one curve descending every 0.1, one ascending every 0.05,
    and R in another file in mOhm at other SoC: one grid (the finer step), each curve
    numpy's interpolation of its points."""
    def v(s, c):
        return 3.0 + 1.1 * s - 0.3 * s**2 + 0.01 * c
    coarse = np.linspace(1, 0, 11)
    fine = np.linspace(0, 1, 21)
    ocv = write(tmp_path / "ocv.csv", "SoC,T [degC],Voc [V]",
                [*((float(s), 10, v(s, 10)) for s in coarse),
                 *((float(s), 40, v(s, 40)) for s in fine)])
    r_soc = np.array([0.0, 0.3, 0.7, 1.0])
    r = write(tmp_path / "r.csv", "T [K],SoC,R [mOhm]",
              [*((313.15, float(s), 50 - 10 * float(s)) for s in r_soc),
               *((283.15, float(s), 80 - 20 * float(s)) for s in r_soc)])
    fit = fit_cell([], "Synthetic", base="HESS.Cells.TableCell",
                   settings=[("Q", "2", "--set Q")],
                   tables=[("ocv", str(ocv), "--table ocv"), ("r", str(r), "--table r")],
                   out=tmp_path / "Synthetic.hess")
    t_ocv, t_r = fit.tables
    assert t_ocv.grid[0] == pytest.approx(fine) and t_r.grid[0] == pytest.approx(fine)
    assert t_ocv.grid[1] == pytest.approx([283.15, 313.15])
    assert t_ocv.table[:, 0] == pytest.approx(np.interp(fine, coarse[::-1],
                                                        v(coarse[::-1], 10)), abs=1e-7)
    assert t_ocv.table[:, 1] == pytest.approx(v(fine, 40), abs=1e-7)
    assert t_r.table[:, 0] == pytest.approx(np.interp(fine, r_soc, 0.08 - 0.02 * r_soc))
    assert t_r.table[:, 1] == pytest.approx(np.interp(fine, r_soc, 0.05 - 0.01 * r_soc))
    assert t_ocv.rms < 1e-7 and t_r.rms < 1e-9


GOOD = ["SoC,T,Voc,R", "0,298.15,3.0,0.05", "0.5,298.15,3.6,0.045", "1,298.15,4.1,0.04",
        "0,318.15,3.1,0.04", "0.5,318.15,3.7,0.035", "1,318.15,4.2,0.03"]
BAD_POINTS = [
    ({3: "0.5,298.15,3.61,0.045"}, [],
     "pts.csv:4:1: error: a second point of the table 'ocv' at SoC = 0.5, T = 298.15 K (the "
     "first is at line 3)"),
    ({3: "0.2,298.15,3.4,0.045"}, [],
     "pts.csv:4:1: error: SoC = 0.2 is out of order among the points of the table 'ocv' at "
     "T = 298.15 K: after 0.5 (line 3) they increase"),
    ({1: "0.3,298.15,3.3,0.05"}, [],
     "pts.csv:2:1: error: the points of the table 'ocv' at T = 298.15 K end at SoC = 0.3, "
     "more than a step (0.2) from the end of the grid 0:0.2:1 that other points reach"),
    ({7: "0.5,308.15,3.3,0.05"}, [],
     "pts.csv:8:1: error: the points of the table 'ocv' at T = 308.15 K have one SoC only"),
    ({0: "SoC,Voc,R"} | {i: GOOD[i].replace(",298.15", "").replace(",318.15", "")
                         for i in (1, 2, 3)} | {4: None, 5: None, 6: None}, [],
     "pts.csv:1:1: error: the points of the table 'ocv' give no T: a column is needed"),
    ({0: "SoC,T [V],Voc,R"}, [], "pts.csv:1:2: error: column 'T' is in V, but 'T' needs a "
                                 "unit of K"),
    ({0: "SoC,T,V,R"}, [], "pts.csv:1:1: error: the points of the table 'ocv' need a column "
                           "'Voc' (the variable it defines)"),
    ({}, ["--r-file", "short.csv"],
     "short.csv:1:1: error: the points of the table 'r' have no curve at T = 318.15 K, "
     "where those of 'ocv' (pts.csv) have one"),
    ({}, ["d.csv"], "d.csv: error: a data file to fit to, but no parameter to fit"),
]


@pytest.mark.parametrize("edits,extra,expected", BAD_POINTS)
def test_bad_points_are_located_errors(tmp_path, capsys, monkeypatch, edits, extra, expected):
    monkeypatch.chdir(tmp_path)
    rows = [edits.get(i, row) for i, row in enumerate(GOOD)] + [edits.get(len(GOOD))]
    Path("pts.csv").write_text("\n".join(r for r in rows if r is not None) + "\n",
                               encoding="utf-8")
    Path("short.csv").write_text("\n".join(GOOD[:4]) + "\n", encoding="utf-8")
    Path("d.csv").write_text("It,V,I\n0,4.1,1\n1,3.8,1\n", encoding="utf-8")
    r_file = extra[1] if extra[:1] == ["--r-file"] else "pts.csv"
    data = [] if extra[:1] == ["--r-file"] else extra
    rc = cli.main(["fit", *data, "--base", "HESS.Cells.TableCell", "--name", "X", "--set",
                   "Q=4", "--table", "ocv=pts.csv", "--table", f"r={r_file}"])
    out, err = capsys.readouterr()
    assert rc == 1, out
    assert expected in err, err
    assert "Traceback" not in err and not Path("X.hess").exists()


def test_nothing_to_do_is_refused(run_cli, tmp_path):
    code, _, err = run_cli("fit", "--base", "HESS.Cells.TableCell", "--name", "X",
                           "--out", tmp_path / "X.hess")
    assert code == 1
    assert "--fit: error: nothing to do: no parameter to fit and no table to write" in err
    code, _, err = run_cli("fit", "--base", "HESS.Cells.GenericCell", "--fit", "V0", "--name",
                           "X", "--out", tmp_path / "X.hess")
    assert code == 1 and "--fit: error: no data to fit V0 to" in err
