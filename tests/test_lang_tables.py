"""Data tables: interpolate() in 1-D and 2-D with the extrapolation rule of the model, points
inline or from a CSV column, compiled into the generated code (numpy and numba) with
derivatives for the solver; the stdlib's table classes against the laws they were sampled
from. User files in tests/data/lang/tables."""

from __future__ import annotations

import importlib
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from lang_models import compiled, flatten, parameters

from hessdsl.compile.codegen import _table_source
from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.lang import ast
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate, evaluate_parameters
from hessdsl.model.library import Library, library_roots
from hessdsl.model.tables import lookup

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "lang" / "tables"
TABLES = DATA / "Tables.hess"
ERRORS = DATA / "errors.hess"
CSV = np.genfromtxt(DATA / "ocv.csv", delimiter=",", names=True)


def test_a_curve_from_a_csv_file_holds_or_refuses_beyond_its_points():
    flat = flatten(TABLES, "Curve")
    s = np.array([-0.1, 0.0, 0.05, 0.3, 0.99, 1.0, 1.2])
    V, R = compiled(flat, ["V", "R"])(s=s)
    assert np.allclose(V, np.interp(s, CSV["soc"], CSV["ocv_V"]), rtol=1e-15)
    inside = (s >= 0) & (s <= 1)
    assert np.allclose(R[inside], np.interp(s[inside], CSV["soc"], CSV["r_mOhm"] / 1e3),
                       rtol=1e-14)
    assert np.isnan(R[~inside]).all()


def bilinear(x, y, z, u, v):
    """Independent bilinear interpolation, held at the edges."""
    u, v = np.clip(u, x[0], x[-1]), np.clip(v, y[0], y[-1])
    out = []
    for a, b in zip(u, v, strict=True):
        i = min(np.searchsorted(x, a, side="right") - 1, len(x) - 2)
        j = min(np.searchsorted(y, b, side="right") - 1, len(y) - 2)
        t, w = (a - x[i]) / (x[i + 1] - x[i]), (b - y[j]) / (y[j + 1] - y[j])
        out.append((1 - t) * (1 - w) * z[i][j] + t * (1 - w) * z[i + 1][j]
                   + (1 - t) * w * z[i][j + 1] + t * w * z[i + 1][j + 1])
    return np.array(out)


def test_a_2d_map_is_bilinear():
    flat = flatten(TABLES, "Map")
    omega = np.array([250.0, 1000.0, 2000.0, 0.0, 730.0])
    tau = np.array([100.0, -200.0, 50.0, -300.0, 13.0])
    (P,) = compiled(flat, ["P_loss"])(omega=omega, tau=tau)
    z = [[400, 300, 400], [2400, 300, 2400], [5400, 300, 5400]]
    assert np.allclose(P, bilinear([0, 500, 1000], [-200, 0, 200], z, omega, tau), rtol=1e-14)


def test_along_an_axis_of_one_point_a_table_is_constant():
    """As Modelica's tables of one row or column: the map of one torque is the 1-D curve over
    speed at any torque, and a table of one point is its value."""
    flat = flatten(TABLES, "OneColumn")
    omega = np.array([-10.0, 250.0, 1000.0, 730.0, 2000.0])
    tau = np.array([100.0, -200.0, 50.0, 13.0, 0.0])
    P, k = compiled(flat, ["P_loss", "k"])(omega=omega, tau=tau)
    assert np.allclose(P, np.interp(omega, [0, 500, 1000], [400, 2400, 5400]), rtol=1e-14)
    assert np.all(k == 0.7)


@pytest.fixture(scope="module")
def kernel_lookup(tmp_path_factory):
    """The scalar (numba) source written for a table and its derivatives, imported as a
    module the way the kernel is."""
    table = flatten(TABLES, "Map").equations[0].rhs
    args = (symbol("w"), symbol("t"))
    value = to_sympy(table).xreplace(dict(zip(
        [symbol(a.name[0]) for a in table.args], args, strict=True)))
    functions = [value, sp.diff(value, args[0]), sp.diff(value, args[1]),
                 sp.diff(value, args[0], args[1])]
    folder = tmp_path_factory.mktemp("lookup")
    lines = ["import numba", "import numpy"]
    for f in functions:
        lines += _table_source(f, scalar=True)
    (folder / "tables_under_test.py").write_text("\n".join(lines) + "\n")
    sys.path.insert(0, str(folder))
    module = importlib.import_module("tables_under_test")
    return table, [getattr(module, type(f).__name__) for f in functions], functions


def test_the_kernel_lookup_and_its_derivatives(kernel_lookup):
    table, (value, d_w, d_t, d_wt), _ = kernel_lookup
    rng = np.random.default_rng(3)
    for w, t in zip(rng.uniform(-100, 1100, 200), rng.uniform(-250, 250, 200), strict=True):
        assert value(w, t) == pytest.approx(float(lookup(table, w, t)), rel=1e-14)
        h = 1e-3
        inside_w, inside_t = 0 < w < 1000, -200 < t < 200
        fd_w = (lookup(table, w + h, t) - lookup(table, w - h, t)) / (2 * h)
        fd_t = (lookup(table, w, t + h) - lookup(table, w, t - h)) / (2 * h)
        assert d_w(w, t) == pytest.approx(float(fd_w) if inside_w else 0.0, rel=1e-6, abs=1e-9)
        assert d_t(w, t) == pytest.approx(float(fd_t) if inside_t else 0.0, rel=1e-6, abs=1e-9)
        assert d_wt(w, t) == pytest.approx(float(lookup(table, w, t, by="01")), rel=1e-12)


def line_of(path: Path, text: str) -> int:
    return next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if text in ln)


@pytest.mark.parametrize("marker, column, message", [
    ("{2, 3}, s);", 7, "interpolate() needs its extrapolation rule: extrapolation = \"hold\""),
    ("{0, 0.5, 0.4}", 19, "the points along x must increase: point 3 (0.4) is not above "
                          "point 2 (0.5)"),
    ("{0, 1}, {1, 2, 3}", 27, "size mismatch: the table's points are {2}, its "
                                        "values {3}"),
    ("{0.5}, {1}", 19, "one point along x with extrapolation = \"refuse\": every other "
                       "value is outside the table"),
    ("{1, 2}, u,", 35, "a table's argument has the unit of its points, 1 (dimensionless); "
                       "found V"),
    ("{0, x}", 19, "the points of a table must be known when the model is built, but 'x' is "
                   "a variable"),
    ('"SOC"', 38, "'ocv.csv' has no column 'SOC'"),
    ("nowhere.csv", 38, "cannot read table file"),
])
def test_misuse_is_a_located_error(run_cli, marker, column, message):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(ERRORS, marker)}:{column}: error: {message}" in err, err


def test_a_bad_csv_cell_is_reported_in_the_csv_file(run_cli):
    code, _, err = run_cli("check", ERRORS)
    assert "bad.csv:3:2: error: not a finite number: 'three' in column 'v'" in err


def test_a_table_point_cannot_be_swept(run_cli):
    code, _, err = run_cli("check", DATA / "sweep.hess")
    assert code == 1 and "sweep: 'sh.top' is fixed when the model is built" in err


def test_a_row_of_a_large_table_that_is_short_is_one_error_found_at_once(run_cli, tmp_path):
    """Fuzzing found it: a line of points deleted from the shipped 2-D table cell (1,600
    points) made `hess check` read the whole literal again for each point (13 s)."""
    lib = tmp_path / "models"
    shutil.copytree(REPO / "models" / "HESS", lib / "HESS")
    cell = lib / "HESS" / "Cells" / "NCA_M35A_Table.hess"
    lines = cell.read_text(encoding="utf-8").split("\n")
    row = next(i for i, line in enumerate(lines) if line.strip() == "{") + 1
    cell.write_text("\n".join(lines[:row] + lines[row + 1:]), encoding="utf-8")
    t = time.process_time()
    code, _, err = run_cli("check", cell, f"--lib={lib}")
    seconds = time.process_time() - t
    assert code == 1
    assert err.count("the rows of an array literal differ in size") == 1, err
    assert seconds < 4.0, f"{seconds:.1f} s CPU"


# ---- the stdlib table classes ------------------------------------------------------------


def stdlib(qname: str):
    lib = Library(library_roots())
    return Elaborator(lib).flatten(lib.find(tuple(qname.split("."))))


def test_the_motor_map_is_the_analytic_law_at_its_points():
    law, mapped = stdlib("HESS.Vehicles.Motor"), stdlib("HESS.Vehicles.Model3MotorMap")
    (eq,) = law.equations
    env = {k: v for k, v in evaluate_parameters(law, {}, 1).items()}
    table = mapped.equations[0].rhs
    w, t = np.meshgrid(table.grid[0], table.grid[1], indexing="ij")
    env.update(omega=w, tau=t)
    assert np.allclose(lookup(table, w, t), evaluate(eq.rhs, env), rtol=1e-8)
    # between the points: bilinear error of a law quadratic in torque, cubic in speed
    wm, tm = w[:-1, :-1] + 25, t[:-1, :-1] + 12.5
    env.update(omega=wm, tau=tm)
    err = np.abs(lookup(table, wm, tm) - evaluate(eq.rhs, env))
    assert err.max() <= 0.05 * 25**2 / 4 + 3e-6 * 1200 * 50**2 / 4 + 1e-6


def test_the_table_cell_reproduces_the_law_it_was_sampled_from(run_cli, tmp_path):
    """J_E of a short study with the NCA table cell as the he cell against NCA_M35A itself:
    within the tables' Voc error (9.5e-4 for SoC 0.05..1, benchmarks/tables.py)."""
    text = (REPO / "tests" / "data" / "short_study.hess").read_text()
    runs = {}
    for cell in ("NCA_M35A", "NCA_M35A_Table"):
        study = tmp_path / f"{cell}.hess"
        study.write_text(text.replace("he.cell = Cells.NCA_M35A", f"he.cell = Cells.{cell}"))
        code, _, err = run_cli("run", study, "--quiet", "--json", tmp_path / f"{cell}.json")
        assert code == 0, err
        data = json.loads((tmp_path / f"{cell}.json").read_text())
        runs[cell] = {(p["hp"], q["gamma"]): q["J_E_kWh"] for p in data["pairs"]
                      for q in p["points"] if q["feasible"]}
    assert runs["NCA_M35A"].keys() == runs["NCA_M35A_Table"].keys()
    for key, j_e in runs["NCA_M35A"].items():
        assert runs["NCA_M35A_Table"][key] == pytest.approx(j_e, rel=9.5e-4), key


def test_the_table_cell_points_come_from_parameters_fixed_at_build_time():
    flat = stdlib("HESS.Cells.NCA_M35A_Table")
    assert {"soc[1]", "temp[16]", "ocv[101,16]", "r[1,1]"} <= flat.structural
    p = parameters(flat)
    assert p["soc[101]"] == 1.0 and p["temp[1]"] == 263.15
    assert isinstance(next(e.rhs for e in flat.equations if e.lhs == ast.Ref(("Voc",))),
                      ast.Table)


def test_solving_for_a_tables_argument_is_refused_at_the_equation():
    from hessdsl.diagnostics import HessError

    with pytest.raises(HessError) as err:
        compiled(flatten(TABLES, "Inverse"), ["u"])
    (d,) = err.value.diagnostics
    assert (d.span.line, d.span.column) == (line_of(TABLES, "y = interpolate"), 3)
    assert d.message.startswith("cannot solve for u in closed form")
