"""`initial equation`: a state's value at the start of the cycle (it replaces the start
attribute, the solver starts from it); anything the solver could not start from is refused
at its line (files in tests/data/lang/initial)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lang_models import flatten, parameters

from hessdsl.model.evaluate import evaluate

DATA = Path(__file__).resolve().parent / "data" / "lang" / "initial"
ERRORS = DATA / "errors.hess"


def test_an_initial_equation_sets_the_start_value():
    flat = flatten(DATA / "HalfFull.hess", "HalfFull")
    start = flat.variables["It"].start
    p = parameters(flat)
    assert float(evaluate(start, p)) == pytest.approx(0.5 * 3.5 * 3600, rel=1e-15)


def test_the_trace_starts_where_the_initial_equation_says(run_cli, tmp_path):
    code, _, err = run_cli("run", DATA / "study.hess", "--quiet", "--traces", tmp_path)
    assert code == 0, err
    (trace,) = tmp_path.glob("*.csv")
    rows = np.genfromtxt(trace, delimiter=",", names=True)
    assert rows["SoC_he_1"][0] == 0.5 and rows["SoC_hp_1"][0] == 0.9


def line_of(text: str) -> int:
    return [i for i, ln in enumerate(ERRORS.read_text().splitlines(), 1) if text in ln][-1]


@pytest.mark.parametrize("marker, column, message, hint", [
    ("SoC = 0.6", 3, "an initial equation gives a state its value: 'x = …' with x a variable "
                     "under der()", "the states of 'NotAState': T, delta, It"),
    ("It = V*1", 3, "the initial value of 'It' may use parameters only, not 'V'", None),
    ("It = 0.4*Q", 3, "'It' has two initial equations", "the first is at"),
    ("fixed = false", 29, "only 'fixed = true' is supported: every state starts from its start "
                          "value", None),
    ("nominal = 10", 20, "'nominal' is not supported: the solver does not scale variables",
     None),
])
def test_what_cannot_start_the_solver_is_refused(run_cli, marker, column, message, hint):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(marker)}:{column}: error: {message}" in err, err
    if hint:
        assert f"hint: {hint}" in err
