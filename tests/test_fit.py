"""`hess fit`: OCV parameters from datasheet points.

Synthetic points come from the independent numpy reference of paper-study §4
(tests/reference/paper_reference.py), never from the compiler; the fit compiles the voltage
law from the .hess cell class. Noise-free points are recovered to 1e-8 relative in both
modes; noisy points within a few standard errors; the written .hess model checks clean and,
compiled again, reproduces the points; bad files give located errors."""

# ruff: noqa: E741  (I is a current)

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from reference import paper_reference as pr

from hessdsl import cli
from hessdsl.compile.solve import causalize, inline, prune
from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.compile.system import build_system
from hessdsl.diagnostics import HessError
from hessdsl.lang import ast
from hessdsl.lang.parser import parse
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.library import Library, library_roots
from hessdsl.resources import stdlib_root
from hessdsl.solve.fit import compile_voltage, fit_cell, package_of, read_points

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "fit"
AH = 3600.0
FIVE = ("V0", "K", "A", "m", "B")
CELLS = ["NCA_M35A", "NMC_VTC4", "LFP_ANR26650M1B", "LTO32140"]


def truth_of(cell: str) -> dict:
    """Known parameters, away from the shipped cell's (so the start is not the answer)."""
    c = pr.CELLS[cell]
    return {"V0": c["V0"] * 0.99, "K": c["K"] * 1.3, "A": c["A"] * 0.8, "m": 1.07,
            "B": c["B"] * 1.25}


def reference_cell(cell: str, truth: dict) -> dict:
    return {**pr.CELLS[cell], **truth}


def write_csv(path: Path, header: str, *columns) -> Path:
    rows = [",".join(repr(float(x)) for x in row) for row in zip(*columns, strict=True)]
    path.write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def settings_for(mode: int, truth: dict) -> list:
    if mode == 5:
        return []
    return [("m", repr(truth["m"]), "--m"), ("B", repr(truth["B"]), "--B")]


def recovered(fit) -> dict:
    """Fitted values in the reference's units (B in 1/(A*h))."""
    return {p: fit.display(p) for p in fit.result.values}


def assert_recovered(fit, truth, rtol):
    got = recovered(fit)
    for p, value in got.items():
        assert abs(value - truth[p]) <= rtol * abs(truth[p]), (p, value, truth[p])


# ---- the voltage law comes from the .hess class ------------------------------------------


@pytest.mark.parametrize("cell", CELLS)
def test_compiled_voltage_law_is_the_reference(cell):
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", cell)))
    params = {k: float(v[0]) for k, v in evaluate_parameters(flat, {}, 1).items()
              if not isinstance(v, str)}
    It = np.linspace(0, 0.95 * pr.CELLS[cell]["Q"], 13)
    T = np.linspace(278.15, 318.15, 13)
    for target, I in (("Voc", np.zeros(13)), ("V", np.linspace(-2, 5, 13))):
        model = compile_voltage(flat, target)
        assert {"It", "T", "I"} <= set(model.args)
        assert model.linear_in(("V0", "K", "A")) and not model.linear_in(FIVE)
        value, _, jac = model({**params, "It": It * AH, "T": T, "I": I})
        expected = pr.terminal_voltage(cell, It, T, I)
        np.testing.assert_allclose(value, expected, rtol=1e-12)
        assert jac.shape == (13, 5)
        np.testing.assert_allclose(jac[:, 0], 1.0)  # d/dV0


# ---- recovery -----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [3, 5])
@pytest.mark.parametrize("cell", CELLS)
def test_noise_free_points_are_recovered(tmp_path, cell, mode):
    truth = truth_of(cell)
    Q = pr.CELLS[cell]["Q"]
    It = np.linspace(0.0, Q, 40)
    V = pr.ocv(reference_cell(cell, truth), It, pr.T_REF)
    data = write_csv(tmp_path / "points.csv", "capacity,voltage", It, V)
    fit = fit_cell(data, "Fitted", mode=mode, like=f"HESS.Cells.{cell}",
                   settings=settings_for(mode, truth), out=tmp_path / "Fitted.hess")
    assert fit.result.mode == mode
    assert_recovered(fit, truth, 1e-8)
    assert fit.result.rms < 1e-9 and fit.result.max_error < 1e-9


def test_current_and_temperature_columns(tmp_path):
    """V = Voc - R*I with the cell's R(SoC, T), at two temperatures, SI or other units."""
    cell, truth = "NCA_M35A", truth_of("NCA_M35A")
    It = np.r_[np.linspace(0, 3.5, 25), np.linspace(0.07, 3.43, 25)]
    T = np.r_[np.full(25, 288.15), np.full(25, 308.15)]
    I = np.r_[np.full(25, 0.7), np.full(25, 1.75)]
    V = pr.terminal_voltage(reference_cell(cell, truth), It, T, I)
    plain = write_csv(tmp_path / "a.csv", "capacity,voltage,current,temperature", It, V, I, T)
    scaled = write_csv(tmp_path / "b.csv", "SoC [%],V [mV],I [mA],T [degC]",
                       (1 - It / 3.5) * 100, V * 1e3, I * 1e3, T - 273.15)
    for mode in (3, 5):
        for data in (plain, scaled):
            fit = fit_cell(data, "Hot", mode=mode, like="HESS.Cells.NCA_M35A",
                           settings=settings_for(mode, truth), out=tmp_path / "Hot.hess")
            assert fit.model.target == "V"
            assert_recovered(fit, truth, 1e-8)


def test_noisy_points_within_a_few_standard_errors(tmp_path):
    cell, truth = "NMC_VTC4", truth_of("NMC_VTC4")
    rng = np.random.default_rng(20240)
    sigma = 1e-3
    It = np.linspace(0, pr.CELLS[cell]["Q"], 60)
    V = pr.ocv(reference_cell(cell, truth), It, pr.T_REF) + rng.normal(0, sigma, It.size)
    data = write_csv(tmp_path / "noisy.csv", "capacity,voltage", It, V)
    for mode, rtol in ((3, 1e-2), (5, 3e-2)):
        fit = fit_cell(data, "Noisy", mode=mode, like=f"HESS.Cells.{cell}",
                       settings=settings_for(mode, truth), out=tmp_path / "Noisy.hess")
        assert 0.7 * sigma < fit.result.rms < 1.3 * sigma
        assert fit.rms == pytest.approx(fit.result.rms, rel=1e-3)  # rounding to 8 digits
        got = recovered(fit)
        for p, value in got.items():
            se = fit.result.stderr[p] / (1 / AH if p == "B" else 1)
            assert abs(value - truth[p]) < 4 * se, (mode, p, value, truth[p], se)
            assert abs(value - truth[p]) < rtol * abs(truth[p]), (mode, p)


def test_fit5_needs_no_start_for_B(tmp_path):
    """Without --like or --B, B starts from a scan around 10/Q."""
    truth = truth_of("LTO32140")
    It = np.linspace(0, 15.0, 30)
    V = pr.ocv(reference_cell("LTO32140", truth), It, pr.T_REF)
    data = write_csv(tmp_path / "lto.csv", "It,voltage", It, V)
    fit = fit_cell(data, "LTO", mode=5, settings=[("Q", "15", "--Q")], out=tmp_path / "LTO.hess")
    assert_recovered(fit, truth, 1e-8)
    assert "mass" in fit.unset and "V0" not in fit.unset


# ---- the written model --------------------------------------------------------------------


def recompiled_voc(path: Path, It_ah, T):
    """Voc of the written cell, through the project compiler (not hessdsl.solve.fit)."""
    lib = Library(library_roots(path))
    entry = lib.entries_of_file(lib.load_file(path))[0]
    flat = Elaborator(lib).flatten(entry, check_values=False)
    system = build_system(flat)
    env = {k: v for k, v in evaluate_parameters(flat, {}, 1).items() if not isinstance(v, str)}
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    assigns = causalize(residuals, [e.span for e in system.equations], list(system.unknowns),
                        dict(env), {}, system.name)
    voc = inline(symbol("Voc"), prune(assigns, ["Voc"]), set())
    values = {**{k: float(v[0]) for k, v in env.items()}, "It": np.asarray(It_ah) * AH,
              "T": np.asarray(T, dtype=float)}
    free = sorted(voc.free_symbols, key=str)
    return sp.lambdify(free, voc, modules="numpy")(*[values[str(s)] for s in free])


def extends_modifiers(path: Path) -> dict:
    tree = parse(path.read_text(encoding="utf-8"), str(path))
    (cls,) = tree.classes
    return {".".join(m.path): m.value for m in cls.extends[0].mods}, tree, cls


def value_of(e):
    if isinstance(e, ast.Unary):
        return -value_of(e.operand)
    return e.value


@pytest.mark.parametrize("mode", [3, 5])
def test_written_cell_checks_clean_and_reproduces_the_points(tmp_path, capsys, mode):
    truth = truth_of("NCA_M35A")
    It = np.linspace(0, 3.5, 15)
    V = pr.ocv(reference_cell("NCA_M35A", truth), It, pr.T_REF)
    data = write_csv(tmp_path / "nca.csv", "capacity,voltage", It, V)
    out = tmp_path / "cells" / "MyNCA.hess"
    out.parent.mkdir()
    fit = fit_cell(data, "MyNCA", mode=mode, like="HESS.Cells.NCA_M35A",
                   settings=settings_for(mode, truth), out=out)
    assert out.read_text(encoding="utf-8") == fit.text
    assert cli.main(["check", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "model MyNCA: 9 equations, 9 unknowns" in captured.out
    mods, tree, cls = extends_modifiers(out)
    assert tree.within is None and [".".join(i.path) for i in tree.imports] == ["HESS.Cells"]
    assert cls.extends[0].base == ("Cells", "GenericCell")
    assert "RMS residual" in cls.description and f"{mode}-parameter fit" in cls.description
    # the fitted values, with units; the rest copied from the like cell
    assert mods["V0"].unit == "V" and mods["K"].operand.unit == "V"
    assert mods["B"].unit == "1/(A*h)"
    assert mods["chemistry"].value == "NCA" and mods["R25"].text == "0.040"
    for p in FIVE if mode == 5 else ("V0", "K", "A"):
        assert value_of(mods[p]) == pytest.approx(truth[p], rel=1e-7)
    np.testing.assert_allclose(recompiled_voc(out, It, np.full(It.size, pr.T_REF)), V,
                               rtol=0, atol=2e-6)


def test_within_follows_the_folder(tmp_path, capsys):
    assert package_of(stdlib_root() / "HESS" / "Cells" / "X.hess") == ("HESS", "Cells")
    assert package_of(tmp_path / "X.hess") == ()
    lib = tmp_path / "lib"
    (lib / "MyCells").mkdir(parents=True)
    (lib / "MyCells" / "package.hess").write_text('package MyCells "mine"\nend MyCells;\n')
    It = np.linspace(0, 3.5, 12)
    data = write_csv(tmp_path / "d.csv", "capacity,voltage", It,
                     pr.ocv("NCA_M35A", It, pr.T_REF))
    out = lib / "MyCells" / "Refit.hess"
    for lib_paths in ([lib], []):  # a --lib root, or the chain of package.hess folders
        fit = fit_cell(data, "Refit", like="HESS.Cells.NCA_M35A", out=out, lib_paths=lib_paths)
        assert fit.within == ("MyCells",)
        assert fit.text.startswith("within MyCells;\n\nimport HESS.Cells;\n")
        assert cli.main(["check", "--lib", str(lib), str(out)]) == 0
    capsys.readouterr()
    with pytest.raises(HessError, match="must be named Other.hess"):
        fit_cell(data, "Other", like="HESS.Cells.NCA_M35A", out=out)
    assert_recovered(fit, pr.CELLS["NCA_M35A"], 1e-8)


# ---- the command line and the example -----------------------------------------------------


def test_example_end_to_end(tmp_path, capsys):
    """The sample datasheet of examples/fit gives the committed ExampleNCA.hess."""
    out = tmp_path / "ExampleNCA.hess"
    rc = cli.main(["fit", str(EXAMPLE / "nca_0.2C.csv"), "--name", "ExampleNCA", "--fit5",
                   "--like", "HESS.Cells.NCA_M35A", "--description",
                   "Fictitious 18650 NCA cell (synthetic datasheet example)", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert rc == 0 and stderr == ""
    for text in ("28 points", "5-parameter fit", "V0 = 3.69", "B  = 2.99", "RMS residual",
                 "max error", f"wrote {out}"):
        assert text in stdout, text
    new, _, new_cls = extends_modifiers(out)
    old, _, old_cls = extends_modifiers(EXAMPLE / "ExampleNCA.hess")
    assert new.keys() == old.keys()
    for k in new:
        if isinstance(old[k], ast.Str):
            assert new[k] == old[k]
        else:
            assert value_of(new[k]) == pytest.approx(value_of(old[k]), rel=1e-6), k
    # the sample was made from V0 = 3.70, K = -0.04, A = 0.52, m = 1.06, B = 3.0, to 1 mV
    got = {k: value_of(new[k]) for k in FIVE}
    for k, v in {"V0": 3.70, "K": -0.04, "A": 0.52, "m": 1.06, "B": 3.0}.items():
        assert got[k] == pytest.approx(v, rel=2e-3), k
    assert cli.main(["check", str(EXAMPLE / "ExampleNCA.hess")]) == 0


def test_cli_defaults_to_three_parameters_and_name_dot_hess(tmp_path, capsys, monkeypatch):
    It = np.linspace(0, 3.5, 10)
    V = pr.ocv("NCA_M35A", It, pr.T_REF)
    write_csv(tmp_path / "d.csv", "capacity,voltage", It, V)
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["fit", "d.csv", "--name", "C3", "--Q", "3.5", "[A*h]", "--B", "2.8571",
                   "--set", "chemistry=NCA", "--set", "mass=48.5 [g]"])
    stdout, stderr = capsys.readouterr()
    assert rc == 0, stderr
    assert "3-parameter fit of V0, K, A (m, B given)" in stdout and "wrote C3.hess" in stdout
    mods, _, _ = extends_modifiers(tmp_path / "C3.hess")
    assert mods["mass"].unit == "g" and mods["Q"].unit == "A*h" and mods["B"].unit == "1/(A*h)"
    assert "m" not in mods  # the default 1.05 of GenericCell was used
    assert value_of(mods["V0"]) == pytest.approx(3.7111, rel=1e-7)


# ---- bad input ----------------------------------------------------------------------------

GOOD = "capacity,voltage\n0,4.1\n1,3.8\n2,3.6\n3,3.3\n"
BAD_FILES = [
    ("", "d.csv: error: datasheet file is empty"),
    ("# only a comment\n\n", "d.csv: error: datasheet file is empty"),
    ("capacity,voltage\n", "d.csv:1:1: error: no data rows after the header"),
    ("0,4.1\n1,3.8\n", "d.csv:1:1: error: no header row"),
    ("capacity,voltge\n0,4.1\n", "d.csv:1:1: error: no 'voltage' column in the header"),
    ("capacty,voltage\n0,4.1\n", "hint: 'capacty' is not a column name hess fit knows: "
                                  "did you mean 'capacity'?"),
    ("capacity;voltage\n0;4.1\n", "only ',' is supported"),
    ("capacity,voltage\n0,4.1\n1,abc\n", "d.csv:3:3: error: not a finite number: 'abc' in "
                                          "column 'voltage'"),
    ("capacity,voltage\n0,4.1\n1,\n", "d.csv:3:3: error: empty cell in column 'voltage'"),
    ("capacity,voltage\n0,4.1\n1,nan\n", "d.csv:3:3: error: not a finite number: 'nan'"),
    ("capacity,voltage\n0,4.1\n1,3.9,7\n", "d.csv:3:1: error: ragged row: 3 cells"),
    ("capacity,voltage\n0,4.1\n-1,3.9\n", "d.csv:3:1: error: negative discharged capacity"),
    ("soc,voltage\n1.2,4.1\n", "d.csv:2:1: error: state of charge above 1"),
    ("capacity,soc,voltage\n0,1,4.1\n", "d.csv:1:10: error: give either a capacity or a soc"),
    ("capacity,voltage,capacity\n", "d.csv:1:18: error: column 'capacity' (discharged "
                                    "capacity since full) appears twice"),
    ("capacity [V],voltage\n0,4.1\n", "d.csv:1:1: error: column 'capacity' (discharged "
                                      "capacity since full) is in V, but it needs a unit of "
                                      "C = A*s"),
    ("capacity [Ahh],voltage\n0,4.1\n", "d.csv:1:1: error: unknown unit"),
    ("capacity,voltage\n0,4.1\n1,3.9\n", "error: a 3-parameter fit needs at least 3 points, "
                                         "found 2"),
    ("capacity,voltage\n0,4.1\n3.7,3.9\n3.8,3.0\n", "d.csv:3:1: error: discharged capacity "
                                                    "3.7 A*h reaches m*Q(T) = 3.675 A*h"),
    ("capacity,voltage\n0,4.1\n1,3.9\n1,3.9\n1,3.9\n", "do not determine V0, K and A"),
    ("capacity,voltage\n0,4.1\n1,0\n2,3\n", "d.csv:3:1: error: voltage <= 0"),
]


@pytest.mark.parametrize("content,expected", BAD_FILES)
def test_bad_datasheet_files_give_located_errors(tmp_path, capsys, monkeypatch, content,
                                                 expected):
    monkeypatch.chdir(tmp_path)
    Path("d.csv").write_text(content, encoding="utf-8")
    rc = cli.main(["fit", "d.csv", "--name", "X", "--like", "HESS.Cells.NCA_M35A"])
    out, err = capsys.readouterr()
    assert rc == 1, (out, err)
    assert expected in err, err
    assert "Traceback" not in err and not Path("X.hess").exists()


def test_bad_bytes_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "latin1.csv"
    bad.write_bytes(b"capacity,voltage\n0,4.1\n1,3.9 \xb0\n")
    assert cli.main(["fit", str(bad), "--name", "X", "--like", "HESS.Cells.NCA_M35A",
                     "--out", str(tmp_path / "X.hess")]) == 1
    err = capsys.readouterr().err
    assert f"{bad}:3:7: error: not valid UTF-8: byte 0xb0" in err
    assert cli.main(["fit", str(tmp_path / "none.csv"), "--name", "X"]) == 1
    assert f"{tmp_path / 'none.csv'}: error: datasheet file not found" in capsys.readouterr().err


BAD_OPTIONS = [
    (["--fit3"], "hess fit: error: parameter 'B' has no value"),
    (["--fit3"], "hess fit: error: parameter 'Q' has no value"),
    (["--B", "2.8 [1/A]", "--Q", "3.5"], "--B: error: '2.8 [1/A]' has unit 1/A, but 'B' is in "
                                         "1/(A*h)"),
    (["--B", "abc", "--Q", "3.5"], "--B: error: cannot read 'abc' as a value of 'B'"),
    (["--like", "HESS.Cells.NCA_M53A"], "--like: error: 'HESS.Cells' has no class 'NCA_M53A'"),
    (["--like", "HESS.Converters.DCDC"], "--like: error: 'HESS.Converters.DCDC' does not extend"),
    (["--base", "HESS.Converters.DCDC"], "--base: error: 'HESS.Converters.DCDC' has no "
                                         "parameter 'V0'"),
    (["--like", "HESS.Cells.NCA_M35A", "--set", "mas=3 [kg]"], "--set mas: error: "
     "'HESS.Cells.GenericCell' has no parameter 'mas'\n  hint: did you mean 'mass'?"),
    (["--like", "HESS.Cells.NCA_M35A", "--set", "V0=3 [V]"], "'V0' is fitted"),
    (["--like", "HESS.Cells.NCA_M35A", "--set", "mass"], "cannot read '--set mass'"),
    (["--like", "HESS.Cells.NCA_M35A", "--R25", "0.1"], None),  # fine: no current column
    (["--like", "HESS.Cells.NCA_M35A", "--name", "model"], "'model' is not a valid class name"),
    (["--like", "HESS.Cells.NCA_M35A", "--out", "x.txt"], "--out: error: 'x.txt' does not end"),
    (["--like", "HESS.Cells.NCA_M35A", "--out", "no/such/X.hess"], "folder 'no/such' does not"),
]


@pytest.mark.parametrize("options,expected", BAD_OPTIONS)
def test_bad_options(tmp_path, capsys, monkeypatch, options, expected):
    monkeypatch.chdir(tmp_path)
    Path("d.csv").write_text(GOOD, encoding="utf-8")
    rc = cli.main(["fit", "d.csv", "--name", "X", *options])
    out, err = capsys.readouterr()
    if expected is None:
        assert rc == 0, err
        return
    assert rc == 1, out
    assert expected in err, err
    assert "Traceback" not in err


def test_current_column_needs_the_resistance(tmp_path):
    data = tmp_path / "d.csv"
    data.write_text("capacity,voltage,current\n0,4.1,1\n1,3.8,1\n2,3.6,1\n3,3.3,1\n")
    with pytest.raises(HessError) as err:
        fit_cell(data, "X", settings=[("Q", "3.5", "--Q"), ("B", "2.8571", "--B")],
                 out=tmp_path / "X.hess")
    messages = [d.message for d in err.value.diagnostics]
    assert any("'R25' has no value, but the terminal voltage V = Voc - R*I" in m
               for m in messages), messages


def test_read_points_units_and_comments(tmp_path):
    data = tmp_path / "p.csv"
    data.write_text("# digitised from a datasheet\n\nCapacity [mA*h],Voltage [mV],note\n"
                    '0,4100,"full"\n1750,3650,""\n', encoding="utf-8")
    p = read_points(data)
    assert list(p.lines) == [4, 5]
    np.testing.assert_allclose(p.capacity, [0, 1.75 * AH])
    np.testing.assert_allclose(p.voltage, [4.1, 3.65])
    assert p.current is None and p.temperature is None and p.soc is None
    assert math.isclose(p.capacity[1] / AH, 1.75)
