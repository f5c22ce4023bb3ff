"""`hess fit` (hessdsl/fit/, docs/fit.md): cells identified from data, judged honestly.

Independent checks: the Tremblay/Song law of tests/reference/paper_reference.py (written from
the paper, not from the .hess), the closed-form step response of an RC pair, and PyBaMM's
DFN simulations of a real cell (tests/data/fit/*.csv, made by benchmarks/make_fit_data.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

from hessdsl import cli
from hessdsl.diagnostics import HessError
from hessdsl.fit import fit_cell, package_of, read_fit_data
from hessdsl.lang import ast
from hessdsl.lang.parser import parse
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.library import Library, library_roots
from hessdsl.resources import stdlib_root

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "fit"
DATA = REPO / "tests" / "data" / "fit"  # PyBaMM lab data and MyCells.Thevenin, a user's cell
GENERIC = "HESS.Cells.GenericCell"
THEVENIN = ["--lib", str(DATA), "--base", "MyCells.Thevenin"]
THEVENIN_START = [("Q", "5 [A*h]", "--set Q"), ("V0", "3.7", "--set V0"), ("K", "0", "--set K"),
                  ("A", "0.3", "--set A"), ("B", "1", "--set B"), ("R0", "0.03", "--set R0"),
                  ("R1", "0.02", "--set R1"), ("C1", "5000", "--set C1")]


def write_csv(path: Path, header: str, *columns) -> Path:
    rows = [",".join(repr(float(x)) for x in row) for row in zip(*columns, strict=True)]
    path.write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def modifiers_of(path: Path) -> dict:
    (cls,) = parse(path.read_text(encoding="utf-8"), str(path)).classes
    return {".".join(m.path): m.value for m in cls.extends[0].mods}, cls


def value_of(e):
    return -value_of(e.operand) if isinstance(e, ast.Unary) else e.value


def thevenin_fit(tmp_path, data, fit, check=(), settings=THEVENIN_START, name="LGM50"):
    return fit_cell([DATA / d for d in data], name, base="MyCells.Thevenin", fit=fit,
                    settings=settings, lib_paths=[DATA], out=tmp_path / f"{name}.hess",
                    check=[DATA / d for d in check])


# ---- the law is the class's: recovery of known parameters ---------------------------------


@pytest.mark.parametrize("cell", ["NCA_M35A", "LFP_ANR26650M1B"])
def test_noise_free_datasheet_points_are_recovered(tmp_path, cell):
    """Points of the paper's law (the reference, not the .hess) at 0.5C: V0, K, A, m, B and
    R25 come back from a start at the shipped cell's values."""
    c = pr.CELLS[cell]
    truth = {"V0": c["V0"] * 0.99, "K": c["K"] * 1.3, "A": c["A"] * 0.8, "m": 1.07,
             "B": c["B"] * 1.25, "R25": c["R25"] * 1.5}
    ref = {**c, **truth}
    It = np.linspace(0.0, c["Q"], 40)
    rows = []
    for rate in (0.2, 2.0):  # two rates: the resistance is told apart from the OCV
        current = np.full(It.size, rate * c["Q"])
        rows.append((It, pr.terminal_voltage(ref, It, np.full(It.size, pr.T_REF), current),
                     current))
    It, V, current = (np.concatenate(x) for x in zip(*rows, strict=True))
    data = write_csv(tmp_path / "points.csv", "It [A*h],V [V],I [A]", It, V, current)
    fit = fit_cell([data], "Fitted", base=GENERIC, fit=list(truth), like=f"HESS.Cells.{cell}",
                   out=tmp_path / "Fitted.hess")
    for p, v in truth.items():
        assert fit.display(p) == pytest.approx(v, rel=1e-6), p
    assert fit.sets[0].rms[0] < 1e-6 and fit.condition < 1e4
    assert "mass" not in fit.unset  # copied from the like cell


def test_rc_pair_from_its_closed_form_step_response(tmp_path):
    """Current steps on a Thevenin cell: V1 relaxes as R1*I*(1 - exp(-t/τ)) between steps
    (exact); the fit integrates by Euler on 1 s steps, so R0, R1, C1 come back to ~1 %."""
    R0, R1, C1, Q = 0.02, 0.03, 4000.0, 5.0
    t = np.arange(0.0, 3000.0, 1.0)
    current = np.where((t // 500) % 2 == 0, 10.0, 0.0)
    V1 = np.zeros_like(t)
    tau = R1 * C1
    for k in range(1, t.size):  # exact over each step with the current held
        a = np.exp(-(t[k] - t[k - 1]) / tau)
        V1[k] = V1[k - 1] * a + R1 * current[k - 1] * (1 - a)
    It = np.concatenate([[0.0], np.cumsum(current[:-1] * np.diff(t))]) / 3600
    V0, K, A, B, m = 3.6, -0.03, 0.4, 1.5, 1.1
    voc = V0 + K * m * Q / (m * Q - It) + A * np.exp(-B * It)
    V = voc - R0 * current - V1
    data = write_csv(tmp_path / "steps.csv", "time [s],I [A],It [A*h],V [V]", t, current, It, V)
    settings = [("Q", "5", "--set"), ("V0", "3.6", "--set"), ("K", "-0.03", "--set"),
                ("A", "0.4", "--set"), ("B", "1.5", "--set"), ("m", "1.1", "--set"),
                ("R0", "0.01", "--set"), ("R1", "0.01", "--set"), ("C1", "10000", "--set")]
    fit = fit_cell([data], "Steps", base="MyCells.Thevenin", fit=["R0", "R1", "C1"],
                   settings=settings, lib_paths=[DATA], out=tmp_path / "Steps.hess")
    assert fit.law.integrated == ("V1",)
    assert fit.display("R0") == pytest.approx(R0, rel=0.01)
    assert fit.display("R1") == pytest.approx(R1, rel=0.01)
    assert fit.display("C1") == pytest.approx(C1, rel=0.02)
    assert fit.sets[0].rms[0] < 2e-4


# ---- PyBaMM lab data: the numbers of docs/fit.md ------------------------------------------


@pytest.fixture(scope="module")
def lgm50(tmp_path_factory):
    """MyCells.Thevenin (Tremblay OCV, R0, one RC pair) fitted to the 0.1C and 2C discharges
    and the pulses of the LG M50, compared with the drive profile and 0.5C, 1C."""
    return thevenin_fit(tmp_path_factory.mktemp("lgm50"),
                        ["lgm50_0.1C.csv", "lgm50_2C.csv", "lgm50_pulses.csv"],
                        ["V0", "K", "A", "B", "m", "R0", "R1", "C1"],
                        ["lgm50_drive.csv", "lgm50_0.5C.csv", "lgm50_1C.csv"])


def test_thevenin_cell_on_the_drive_profile_and_all_rates(lgm50, capsys):
    every = {r.data.name: r for r in lgm50.sets + lgm50.checks}
    drive = every["lgm50_drive"]
    assert drive.rms[0] <= 0.035  # V
    for name in ("lgm50_0.1C", "lgm50_0.5C", "lgm50_1C", "lgm50_2C", "lgm50_drive"):
        assert abs(every[name].energy_error) <= 0.01, name
    assert lgm50.condition < 1e5
    for p in ("R0", "R1", "C1"):
        assert lgm50.stderr[p] < 0.1 * lgm50.values[p]
    # the energy error is the data's own ∫V·I dt against the model's
    d = drive.data
    dt = np.diff(d.time)
    measured = np.sum(d.columns["V"][:-1] * d.columns["I"][:-1] * dt)
    modelled = np.sum(drive.model[0, :-1] * d.columns["I"][:-1] * dt)
    assert drive.energy_error == pytest.approx((modelled - measured) / measured)
    # written, checked, and the residual summary in its description
    assert cli.main(["check", "--lib", str(DATA), str(lgm50.path)]) == 0
    mods, cls = modifiers_of(lgm50.path)
    assert "lgm50_drive (check): V RMS" in cls.description and "energy" in cls.description
    assert value_of(mods["R1"]) == pytest.approx(lgm50.display("R1"), rel=1e-7)
    assert mods["C1"].unit == "F"
    capsys.readouterr()


def test_the_rint_cell_has_no_relaxation_and_says_which_parameter_limits_it(tmp_path):
    """GenericCell with m and B given (here from the --like cell): the note names the fixed
    parameters whose freeing would lower the residual; R25 is fittable."""
    fit = fit_cell([DATA / "lgm50_0.1C.csv"], "G3", base=GENERIC, fit=["V0", "K", "A"],
                   like="HESS.Cells.NMC_VTC4", settings=[("Q", "5", "--set Q")],
                   out=tmp_path / "G3.hess")
    assert fit.sets[0].rms[0] > 0.1
    (first, *_) = fit.notes
    assert "R25 = 0.02 Ohm" in first and "limit the fit" in first and "to about 44" in first
    assert "B = 4.7619 [1/(A*h)]" in fit.copied and "kappa = 0.05 [W/K]" in fit.copied
    rint = fit_cell([DATA / "lgm50_0.1C.csv", DATA / "lgm50_2C.csv"], "G6", base=GENERIC,
                    fit=["V0", "K", "A", "m", "B", "R25"], like="HESS.Cells.NMC_VTC4",
                    settings=[("Q", "5", "--set Q")], out=tmp_path / "G6.hess",
                    check=[DATA / "lgm50_drive.csv"])
    assert 0.03 < rint.values["R25"] < 0.05 and rint.stderr["R25"] < 1e-3
    assert rint.checks[0].rms[0] > 0.07  # no RC pair: the drive profile is missed


# ---- refusals --------------------------------------------------------------------------------


def test_one_constant_current_cannot_tell_the_ocv_from_the_resistance(tmp_path):
    with pytest.raises(HessError) as err:
        thevenin_fit(tmp_path, ["lgm50_1C.csv"], ["V0", "K", "A", "B", "m", "R0"])
    (first, *_) = err.value.diagnostics
    assert "the data do not determine V0, R0 together" in first.message
    assert "condition number" in first.message
    assert first.span.path.endswith("Thevenin.hess") and first.span.line == 7
    assert "no model was written" in err.value.diagnostics[-1].hints
    assert not (tmp_path / "LGM50.hess").exists()


def test_lfp_runs_a_parameter_to_its_bound_and_is_refused(tmp_path, capsys):
    out = tmp_path / "LFP.hess"
    rc = cli.main(["fit", str(DATA / "lfp_0.1C.csv"), str(DATA / "lfp_2C.csv"), *THEVENIN,
                   "--fit", "V0,K,A,B,m,R0,R1", "--name", "LFP", "--out", str(out),
                   "--set", "Q=2.3", "--set", "V0=3.3", "--set", "K=0", "--set", "A=0.2",
                   "--set", "B=10", "--set", "R0=0.02", "--set", "R1=0.01",
                   "--set", "C1=20000", "--plot", str(tmp_path / "plots")])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert "Thevenin.hess:10:27: error: B ran to its max 100 1/(A*h)" in err
    assert "the data do not determine B" in err
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "LFP_lfp_0.1C.png", "LFP_lfp_2C.png"]  # the plots show why, though nothing is written


def test_a_trade_off_between_parameters_is_refused(tmp_path):
    """PyBaMM's OCV points (a Voc column: no current needed) and the Tremblay law of
    GenericCell: V0 and A trade off (B small, the exponential nearly a line), V0 ± 38 %."""
    with pytest.raises(HessError) as err:
        fit_cell([DATA / "lgm50_ocv.csv"], "G", base=GENERIC, fit=["V0", "K", "A", "m", "B"],
                 like="HESS.Cells.NMC_VTC4", settings=[("Q", "5", "--set Q")],
                 out=tmp_path / "G.hess")
    messages = [d.message for d in err.value.diagnostics]
    assert messages[0].startswith("the data do not determine V0: ")
    assert any(m.startswith("the data do not determine A: ") for m in messages)
    assert err.value.diagnostics[0].span.path.endswith("GenericCell.hess")
    assert not (tmp_path / "G.hess").exists()


def test_a_parameter_the_data_do_not_see(tmp_path):
    data = write_csv(tmp_path / "ocv.csv", "It [A*h],Voc [V]", [0, 1, 2, 3], [4.1, 3.9, 3.7, 3.5])
    with pytest.raises(HessError, match="do not depend on R25"):
        fit_cell([data], "X", base=GENERIC, fit=["V0", "R25"], like="HESS.Cells.NCA_M35A",
                 out=tmp_path / "X.hess")


def test_time_series_and_points_are_not_mixed(tmp_path):
    points = write_csv(tmp_path / "p.csv", "It [A*h],I [A],V [V]", [0, 1], [5, 5], [4.1, 3.9])
    with pytest.raises(HessError) as err:
        thevenin_fit(tmp_path, ["lgm50_1C.csv", points], ["R0"])
    (d,) = err.value.diagnostics
    assert d.span.path == str(points) and d.span.line == 1
    assert d.message.startswith("this file has no time column, but ")


def test_unstable_euler_steps_are_explained(tmp_path):
    settings = [*THEVENIN_START[:-1], ("C1", "100", "--set C1")]  # τ = 2 s on 5 s steps
    with pytest.raises(HessError) as err:
        thevenin_fit(tmp_path, ["lgm50_pulses.csv"], ["R0", "R1"], settings=settings)
    (d,) = err.value.diagnostics
    assert d.span.path.endswith("lgm50_pulses.csv") and "not finite" in d.message
    assert any("unstable for a time constant shorter than half a step" in h for h in d.hints)


# ---- the data file --------------------------------------------------------------------------


def _variables(cell=GENERIC):
    lib = Library(library_roots())
    return Elaborator(lib).flatten(lib.find(tuple(cell.split("."))),
                                   check_values=False).variables


def test_columns_are_the_cells_variables_with_units(tmp_path):
    data = tmp_path / "p.csv"
    data.write_text("# digitised\n\ntime [min],It [mA*h],V [mV],T [degC],note\n"
                    '0,0,4100,25,"full"\n1,1750,3650,26,""\n', encoding="utf-8")
    d = read_fit_data(data, GENERIC, _variables())
    assert list(d.lines) == [4, 5] and d.ignored == ("note",)
    np.testing.assert_allclose(d.time, [0, 60])
    np.testing.assert_allclose(d.columns["It"], [0, 1.75 * 3600])
    np.testing.assert_allclose(d.columns["V"], [4.1, 3.65])
    np.testing.assert_allclose(d.columns["T"], [298.15, 299.15])


BAD_FILES = [
    ("", "d.csv: error: fit data file is empty"),
    ("0,4.1\n1,3.8\n", "d.csv:1:1: error: no header row"),
    ("It,V\n0,4.1\n1,3.9\n", "d.csv:1:1: error: no column for the input 'I'"),
    ("It,Vx\n0,4.1\n1,3.9\n", "'Vx' names nothing of 'HESS.Cells.GenericCell': did you mean 'V'?"),
    ("Itt,Vv\n0,4.1\n", "d.csv:1:1: error: no column of the header names a variable"),
    ("It,V,I\n0,4.1,1\n1,abc,1\n", "d.csv:3:2: error: not a number: 'abc' in column 'V'"),
    ("It,V,I\n0,4.1,1\n1,nan,1\n", "d.csv:3:2: error: non-finite value nan in column 'V'"),
    ("It,V,I\n0,4.1,1\n1,3.9,7,1\n", "d.csv:3:4: error: ragged row: 4 cells"),
    ("It [V],V,I\n0,4.1,1\n", "d.csv:1:1: error: column 'It' is in V, but 'It' needs a unit of"),
    ("It [Ahh],V,I\n0,4.1,1\n", "d.csv:1:1: error: unknown unit"),
    ("It,V,V0\n0,4.1,1\n", "d.csv:1:3: error: 'V0' is a parameter of 'HESS.Cells.GenericCell'"),
    ("time,It,V,I\n0,0,4.1,1\n0,1,3.9,1\n", "d.csv:3:1: error: time not strictly increasing"),
    ("It,V,I\n0,4.1,1\n", "d.csv:1:1: error: fewer than 2 samples"),
    ("It;V;I\n0;4.1;1\n", "only ',' is supported"),
]


@pytest.mark.parametrize("content,expected", BAD_FILES)
def test_bad_data_files_give_located_errors(tmp_path, capsys, monkeypatch, content, expected):
    monkeypatch.chdir(tmp_path)
    Path("d.csv").write_text(content, encoding="utf-8")
    rc = cli.main(["fit", "d.csv", "--base", GENERIC, "--fit", "V0,K,A", "--name", "X",
                   "--like", "HESS.Cells.NCA_M35A"])
    out, err = capsys.readouterr()
    assert rc == 1, (out, err)
    assert expected in err, err
    assert "Traceback" not in err and not Path("X.hess").exists()


BAD_OPTIONS = [
    ([], "hess fit: error: parameter 'R25' has no value"),
    (["--like", "HESS.Cells.NCA_M53A"], "--like: error: 'HESS.Cells' has no class 'NCA_M53A'"),
    (["--like", "HESS.Converters.DCDC"], "--like: error: 'HESS.Converters.DCDC' does not extend"),
    (["--set", "mas=3 [kg]"], "--set mas: error: 'HESS.Cells.GenericCell' has no parameter "
                              "'mas'\n  hint: did you mean 'mass'?"),
    (["--set", "B=2.8 [1/A]"], "--set B: error: '2.8 [1/A]' has unit 1/A, but 'B' is in"),
    (["--set", "mass"], "cannot read '--set mass'"),
    (["--name", "model"], "'model' is not a valid class name"),
    (["--out", "x.txt"], "--out: error: 'x.txt' does not end"),
    (["--out", "no/such/X.hess"], "folder 'no/such' does not"),
]


@pytest.mark.parametrize("options,expected", BAD_OPTIONS)
def test_bad_options(tmp_path, capsys, monkeypatch, options, expected):
    monkeypatch.chdir(tmp_path)
    Path("d.csv").write_text("It,V,I\n0,4.1,1\n1,3.8,1\n2,3.6,1\n3,3.3,1\n", encoding="utf-8")
    base = [] if options and options[0] == "--like" else ["--like", "HESS.Cells.NCA_M35A"]
    if not options:
        base = ["--set", "Q=3.5", "--set", "B=2.8571"]  # no --like: R25 is missing
    rc = cli.main(["fit", "d.csv", "--base", GENERIC, "--fit", "V0,K,A", "--name", "X", *base,
                   *options])
    out, err = capsys.readouterr()
    assert rc == 1, out
    assert expected in err, err
    assert "Traceback" not in err
    if not options:  # the hint names no cell and no number
        assert "--set R25=VALUE" in err and "--like CELL" in err


def test_bad_bytes_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "latin1.csv"
    bad.write_bytes(b"It,V,I\n0,4.1,1\n1,3.9 \xb0,1\n")
    args = ["--base", GENERIC, "--fit", "V0", "--name", "X", "--out", str(tmp_path / "X.hess")]
    assert cli.main(["fit", str(bad), *args]) == 1
    assert f"{bad}:3:2: error: not valid UTF-8: byte 0xb0" in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "none.csv"), *args]) == 1
    assert f"{tmp_path / 'none.csv'}: error: fit data file not found" in capsys.readouterr().err


# ---- the written model and the command line -------------------------------------------------


def test_example_end_to_end(tmp_path, capsys):
    """The sample datasheet of examples/fit gives the committed ExampleNCA.hess."""
    out = tmp_path / "ExampleNCA.hess"
    rc = cli.main(["fit", str(EXAMPLE / "nca_0.2C.csv"), "--base", GENERIC,
                   "--fit", "V0,K,A,m,B", "--name", "ExampleNCA", "--like",
                   "HESS.Cells.NCA_M35A", "--description",
                   "Fictitious 18650 NCA cell (synthetic datasheet example)", "--out", str(out),
                   "--plot", str(tmp_path)])
    stdout, stderr = capsys.readouterr()
    assert rc == 0 and stderr == ""
    for text in ("28 samples", "copied from HESS.Cells.NCA_M35A: chemistry = \"NCA\"",
                 "V0 = 3.69", "condition number", "nca_0.2C: V RMS 0.246", f"wrote {out}"):
        assert text in stdout, text
    assert (tmp_path / "ExampleNCA_nca_0.2C.png").stat().st_size > 10_000
    assert out.read_text(encoding="utf-8") == (EXAMPLE / "ExampleNCA.hess").read_text(
        encoding="utf-8")
    new, cls = modifiers_of(out)
    # the sample was made from V0 = 3.70, K = -0.04, A = 0.52, m = 1.06, B = 3.0, to 1 mV
    for k, v in {"V0": 3.70, "K": -0.04, "A": 0.52, "m": 1.06, "B": 3.0}.items():
        assert value_of(new[k]) == pytest.approx(v, rel=2e-3), k
    assert cli.main(["check", str(EXAMPLE / "ExampleNCA.hess")]) == 0


def test_within_follows_the_folder(tmp_path, capsys):
    assert package_of(stdlib_root() / "HESS" / "Cells" / "X.hess") == ("HESS", "Cells")
    assert package_of(tmp_path / "X.hess") == ()
    lib = tmp_path / "lib"
    (lib / "MyCells").mkdir(parents=True)
    (lib / "MyCells" / "package.hess").write_text('package MyCells "mine"\nend MyCells;\n')
    It = np.linspace(0, 3.5, 12)
    data = write_csv(tmp_path / "d.csv", "It [A*h],Voc [V]", It,
                     pr.ocv("NCA_M35A", It, pr.T_REF))
    out = lib / "MyCells" / "Refit.hess"
    fit = fit_cell([data], "Refit", base=GENERIC, fit=["V0", "K", "A"],
                   like="HESS.Cells.NCA_M35A", out=out, lib_paths=[lib])
    assert fit.text.startswith("within MyCells;\n\nimport HESS.Cells;\n")
    assert cli.main(["check", "--lib", str(lib), str(out)]) == 0
    capsys.readouterr()
    assert fit.display("V0") == pytest.approx(pr.CELLS["NCA_M35A"]["V0"], rel=1e-8)
    with pytest.raises(HessError, match="must be named Other.hess"):
        fit_cell([data], "Other", base=GENERIC, fit=["V0"], like="HESS.Cells.NCA_M35A",
                 out=out)


def test_a_fit_file_holds_the_options(monkeypatch):
    """`hess fit @FILE`: the options of tests/data/fit/lgm50_thevenin.fit (shell words,
    comments) are those the PyBaMM fixture above passes."""
    monkeypatch.chdir(REPO)
    args = cli._parser().parse_args(["fit", "@tests/data/fit/lgm50_thevenin.fit"])
    assert args.data == [f"tests/data/fit/lgm50_{d}.csv" for d in ("0.1C", "2C", "pulses")]
    assert args.check == [f"tests/data/fit/lgm50_{d}.csv" for d in ("drive", "0.5C", "1C")]
    assert args.fit == ["V0", "K", "A", "B", "m", "R0", "R1", "C1"]
    assert args.base == "MyCells.Thevenin" and args.lib == ["tests/data/fit"]
    assert args.set[0] == "Q = 5 [A*h]"
    settings = [(s.partition("=")[0].strip(), s.partition("=")[2].strip()) for s in args.set]
    assert settings == [(p, t) for p, t, _ in THEVENIN_START]
