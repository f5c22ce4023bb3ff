"""Functions (`function … input … output … algorithm | equation`) inlined into the equations
that call them, and the built-in `time` (the vehicle's clock). User files in
tests/data/lang/functions and tests/data/lang/time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lang_models import compiled, flatten, motor_power, parameters

from hessdsl.lang import printer
from hessdsl.lang.parser import parse

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "lang"
FUNCTIONS = DATA / "functions" / "functions.hess"
ERRORS = DATA / "functions" / "errors.hess"


def test_functions_round_trip():
    tree = parse(FUNCTIONS.read_text(), str(FUNCTIONS))
    assert parse(printer.unparse(tree), str(FUNCTIONS)) == tree
    lerp = tree.classes[0]
    assert lerp.kind == "function" and [a.target.name for a in lerp.algorithm] == [("y",)]


def test_calls_give_the_functions_values():
    flat = flatten(FUNCTIONS, "UsesFunctions")
    p = parameters(flat)
    assert p["V_mid"] == pytest.approx(3.6, rel=1e-15)
    assert p["V_80"] == pytest.approx(3.0 + 0.8 * 1.2, rel=1e-15)
    assert p["n"] == 5.0 and p["s"] == 7.0
    P, clock = compiled(flat, ["P", "clock"])(I=np.array([2.0, -4.0]), time=np.array([1.0, 9.0]))
    assert np.allclose(P, 0.05 * np.array([4.0, 16.0]), rtol=1e-15)
    assert np.array_equal(clock, [1.0, 9.0])


def test_hess_check_checks_each_function(run_cli):
    code, out, _ = run_cli("check", FUNCTIONS)
    assert code == 0
    assert "function Lerp: 3 inputs, 1 outputs" in out and "function Norm2: 1 inputs" in out


def line_of(path: Path, text: str) -> int:
    return next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if text in ln)


@pytest.mark.parametrize("marker, column, message", [
    ("y := Loops(x)", 8, "'Loops' calls itself; recursive functions are not supported"),
    ("function NoOutputSet", 1, "output 'y' of 'NoOutputSet' is never assigned"),
    ("x := 1", 3, "cannot assign to input 'x'"),
    ("a = Half(2 [A])", 12, "the argument 'v' of 'Half' has unit A, but 'v' is declared in V"),
    ("b = Half(1 [V], 2 [V])", 7, "'Half' takes 1 inputs, found 2 arguments"),
    ("c = Half(w = 1 [V])", 16, "'Half' has no input 'w'"),
    ("Half h;", 8, "'Half' is a function; call it, e.g. Half(…)"),
])
def test_misuse_is_a_located_error(run_cli, marker, column, message):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(ERRORS, marker)}:{column}: error: {message}" in err, err


def test_time_is_the_vehicles_clock(run_cli, tmp_path):
    study = DATA / "time" / "study.hess"
    code, _, err = run_cli("run", study, "--name", "Clock", "--quiet", "--traces", tmp_path)
    assert code == 0, err
    (trace,) = tmp_path.glob("*.csv")
    rows = np.genfromtxt(trace, delimiter=",", names=True)
    cells = parameters(flatten(study, "Clock"))["hess.m_cells"]
    expected = motor_power(REPO / "models/HESS/Cycles/data/wltc_low_3.csv", 1380 + cells,
                           239e3, lambda t: np.where(t > 300, 2e3, 0.0))
    assert np.allclose(rows["P_em_W"], expected, rtol=1e-6, atol=1e-2)


def test_time_in_the_storage_is_refused(run_cli):
    study = DATA / "time" / "study.hess"
    code, _, err = run_cli("check", study)
    assert code == 1
    assert (f"study.hess:{line_of(study, 't_h = time')}:3: error: 'time' is known to the "
            "vehicle's equations only") in err


@pytest.mark.parametrize("marker, column, message", [
    ("y := v[4]", 10, "index 4 is out of range 1..3 of 'v'"),
    ("y := v[1.5]", 10, "an index must be a whole number, found 1.5"),
    ("y := v[1, 2]", 8, "'v' has 1 dimension, found 2 subscripts"),
])
def test_subscripts_in_a_function_are_checked_as_in_a_model(run_cli, marker, column, message):
    """The messages of tests/test_lang_arrays.py for a model's arrays, here on an input."""
    path = DATA / "functions" / "subscripts.hess"
    code, _, err = run_cli("check", path)
    assert code == 1
    assert f"subscripts.hess:{line_of(path, marker)}:{column}: error: {message}" in err, err
