"""Numeric guards through the public API: cycles that overdrive the packs, absurd speeds,
zero-length steps, γ outside [0, 1] and random small cycles. A design is feasible with
finite numbers or infeasible with a reason; the JSON never holds NaN or inf.

The studies live in tests/data/fuzz/studies.hess (one file and one cell pair, so a cold
cache compiles once for all of them)."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hessdsl
from hessdsl.compile.cycle import DriveCycle, intervals, read_cycle_csv
from hessdsl.diagnostics import HessError, render
from hessdsl.results import export

STUDIES = Path(__file__).resolve().parent / "data" / "fuzz" / "studies.hess"
STEP_REASON = re.compile(r"at step \d+ \(t = [-+0-9.e]+ s")
SCALE = float(os.environ.get("HESS_FUZZ_SCALE", "1"))
RANDOM = bool(os.environ.get("HESS_FUZZ_RANDOM"))


def check_results(results) -> dict:
    """Feasible points are finite, infeasible ones say why; the JSON is strict."""
    assert results.points
    standstill = results.cycle["distance_km"] == 0
    for p in results.points:
        if p.feasible:
            assert p.reason is None
            bad = {k: v for k, v in {**p.metrics, **p.extra}.items() if not math.isfinite(v)
                   # the TCO per distance is undefined on a cycle that never moves (NaN in
                   # the point, null in the JSON): the solver's documented choice
                   and not (standstill and k == "J_TCO_usd" and math.isnan(v))}
            assert not bad, (p.gamma, bad)
            assert -1 <= p.metrics["dSoC_hp"] <= 1 and -1 <= p.metrics["dSoC_he"] <= 1, p
        else:
            assert isinstance(p.reason, str) and p.reason.strip(), p
            if " step " in p.reason:  # an infeasible step names the time
                assert STEP_REASON.search(p.reason), p.reason
    data = results.to_json(hessdsl.__version__)
    json.dumps(data, allow_nan=False)
    json.loads(export.json_text(results, hessdsl.__version__))
    return data


def test_a_cycle_that_overdrives_the_packs():
    results = hessdsl.load(STUDIES, study_name="OverdriveStudy").run()
    check_results(results)
    assert not any(p.feasible for p in results.points)
    for p in results.points:
        # a design constraint names the parameter and its limit; a step names time and limits
        # (the packs' limits, or the motor's: the cycle asks for more than its 239 kW)
        assert p.reason.startswith("design constraint: ") or (
            STEP_REASON.search(p.reason) and ("limits of" in p.reason or
                                              p.reason.startswith("motor power limit: "))), \
            p.reason


def test_huge_speeds_give_reasons_not_nan():
    results = hessdsl.load(STUDIES, study_name="HugeSpeedStudy").run()
    check_results(results)
    assert not any(p.feasible for p in results.points)


def test_gamma_outside_zero_one_is_an_error_at_the_sweep():
    """γ's bounds are constants (validity bounds): a sweep past them is the user's mistake,
    located at the sweep with the declaration as a note, not a row of infeasible designs."""
    with pytest.raises(HessError) as info:
        hessdsl.load(STUDIES, study_name="GammaOutsideStudy")
    below, above = info.value.diagnostics
    assert (below.span.path, below.span.line) == (str(STUDIES), 42)
    assert below.message == "the sweep of 'hess.gamma' goes below its minimum 0: -1, -0.01"
    assert above.message == "the sweep of 'hess.gamma' goes above its maximum 1: 1.01, 2"
    assert below.notes[0].message == "'gamma' is declared with min = 0 here"


@pytest.mark.parametrize("objective", ["energy", "tco", "energy_cs"])
def test_gamma_given_outside_zero_one_on_the_command_line_is_refused(objective):
    with pytest.raises(HessError) as info:
        hessdsl.load(STUDIES, study_name="DriveStudy", objective=objective,
                     gamma=[0.5, 1.2])
    (d,) = info.value.diagnostics
    assert d.message == "the values given for 'hess.gamma' go above its maximum 1: 1.2"


def test_zero_length_steps_are_refused_by_the_reader():
    with pytest.raises(HessError) as info:
        hessdsl.load(STUDIES, study_name="ZeroStepStudy")
    (d,) = info.value.diagnostics
    assert d.span.path.endswith("zero_step.csv") and d.span.line == 4
    assert "time not strictly increasing (duplicated time)" in d.message
    render(d)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_cycle_whose_distance_overflows():
    try:
        study = hessdsl.load(STUDIES, study_name="OverflowStudy")
    except HessError as err:  # refusing the cycle is a fix too
        assert err.diagnostics[0].span.path.endswith("overflow_distance.csv")
        return
    check_results(study.run())


@pytest.mark.parametrize("gamma", [math.nan, math.inf])
def test_a_non_finite_gamma_override(gamma):
    try:
        study = hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[gamma, 0.5])
    except HessError:  # refusing the override is a fix too
        return
    check_results(study.run())


@pytest.mark.parametrize(("name", "value", "shown"), [
    ("hess.P_design", -1000.0, "-1 kW"),
    ("hess.V_design", -400.0, "-400 V"),
    ("hess.J_Q", -1e-7, "-0.36 USD/(kW*h)"),
])
def test_negative_design_parameters_are_refused(name, value, shown):
    """Given on the command line (or from Python) below their constant minimum 0, these
    values are refused before any design is solved."""
    with pytest.raises(HessError) as info:
        hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.0, 0.5, 1.0],
                     overrides={name: [value]})
    (d,) = info.value.diagnostics
    assert d.message == f"the values given for '{name}' go below its minimum 0 " \
        f"{shown.split(' ', 1)[1] if ' ' in shown else ''}".rstrip() + f": {shown}"


def test_a_value_that_leaves_no_cell_in_series_is_blamed_on_the_user():
    """V_design = 1e-300 V sizes packs of 0 cells in series: the pack's `Ns(min = 1)` fails
    for every design, reported at the user's value with the library's formula as a note."""
    with pytest.raises(HessError) as info:
        hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.5],
                     overrides={"hess.V_design": [1e-300]})
    (d,) = info.value.diagnostics
    assert d.message == ("'hess.he.Ns' = 0 is below its minimum 1: it follows from "
                         "'hess.V_design' = 1e-300 V")
    assert d.span.path == str(STUDIES)
    assert [n.message for n in d.notes] == ["'Ns' is computed here",
                                            "'Ns' is declared with min = 1 here"]


@pytest.mark.parametrize(("name", "value"), [("cycle.time_scale", 1e300)])
def test_a_numerical_failure_names_its_step_and_state(name, value):
    study = hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.5], overrides={name: [value]})
    data = check_results(study.run())
    reason = data["pairs"][0]["points"][0]["reason"]
    m = re.fullmatch(r"numerical failure at step (\d+) \(t = (\S+) s\): (hess\.\w+\.cell\.\w+) "
                     r"is not finite after the step", reason)
    assert m, reason
    step, t = int(m.group(1)), float(m.group(2))
    assert t == pytest.approx(float(study.cycle.intervals.t0[step]), rel=1e-5)
    assert m.group(3) in study.compiled.groups[0].split["states"]


# ---- absurd parameter values through load(overrides=...) --------------------------------

PARAMETERS = ["cycle.repeat", "cycle.time_scale", "cycle.grade", "hess.E_tot", "hess.V_design",
              "hess.dcdc.eta", "hess.P_design", "hess.J_Q", "hess.d_l", "car.motor.P_max"]
NASTY = st.one_of(st.sampled_from([0.0, -1.0, 2.5, 1e-300, 1e300, -1e300, 1e9, 1e308, 5e-324]),
                  st.floats(allow_nan=False, allow_infinity=False))


@settings(max_examples=max(1, int(30 * SCALE)), deadline=None, derandomize=not RANDOM,
          database=None, suppress_health_check=list(HealthCheck))
@given(name=st.sampled_from(PARAMETERS), value=NASTY,
       objective=st.sampled_from(["energy", "tco", "energy_cs"]))
@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_absurd_parameter_values(name, value, objective):
    try:
        study = hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.0, 0.5, 1.0],
                             overrides={name: [value]})
        results = study.run(objective=objective)
    except HessError as err:  # refused: located in the study file or a file it names
        for d in err.diagnostics:
            assert d.span.path and d.message, d
            render(d)
        return
    check_results(results)


def test_an_overflowing_tco_on_a_feasible_design():
    study = hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.5],
                         overrides={"hess.J_Q": [1e300]})
    check_results(study.run())


# ---- random small cycles through a loaded study -----------------------------------------


@pytest.fixture(scope="module")
def drive_study():
    return hessdsl.load(STUDIES, study_name="DriveStudy", gamma=[0.0, 0.2, 0.5, 1.0])


SPEEDS = st.one_of(st.floats(0, 60), st.sampled_from([0.0, 0.0, 1e-300, 100.0, 1e3, 1e6,
                                                      1e150, 1e300]))


@st.composite
def cycle_csv(draw) -> str:
    n = draw(st.integers(2, 25))
    dts = draw(st.lists(st.sampled_from([1e-6, 0.01, 0.5, 1.0, 1.0, 1.0, 10.0, 3600.0, 1e9]),
                        min_size=n - 1, max_size=n - 1))
    t = [float(x) for x in np.concatenate([[0.0], np.cumsum(dts)])]
    v = draw(st.lists(SPEEDS, min_size=n, max_size=n))
    grade = draw(st.lists(st.sampled_from([0.0, 0.0, 0.05, -0.1, 0.5, -2.0, 10.0]), min_size=n,
                          max_size=n))
    rows = "".join(f"{a!r},{b!r},{c!r}\n" for a, b, c in zip(t, v, grade, strict=True))
    return "cycSecs,cycMps,cycGrade\n" + rows


@settings(max_examples=max(1, int(100 * SCALE)), deadline=None, derandomize=not RANDOM,
          database=None, suppress_health_check=list(HealthCheck))
@given(text=cycle_csv(), objective=st.sampled_from(["energy", "energy", "tco", "energy_cs"]))
@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_random_cycles(drive_study, tmp_path_factory, text, objective):
    path = tmp_path_factory.mktemp("cyc") / "random.csv"
    path.write_text(text, encoding="utf-8")
    samples = read_cycle_csv(path)
    drive_study.cycles[0] = DriveCycle("random", 1, samples, intervals(samples))
    try:
        results = drive_study.run(objective=objective)
    except HessError as err:  # a clear refusal is fine
        assert err.diagnostics and all(d.message for d in err.diagnostics)
        return
    check_results(results)
