"""Wirings a user may write that the solver handles less obviously (topologies.md, issue 10
"nothing silently wrong"): each is solved correctly (checked against a per-step brute force
and the energy balance) or refused by `hess check` at the user's line, never an internal
error or a result that ignores part of the model."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.diagnostics import HessError
from hessdsl.solve.pmp import drive_for, simulate
from hessdsl.solve.verify import balance_residual, brute_force_excess

HERE = Path(__file__).parent
SMOOTH = HERE / "data" / "wirings" / "smooth_converter.hess"


@pytest.fixture(scope="module")
def smooth():
    return hessdsl.load(SMOOTH)


def test_a_converter_with_a_smooth_loss_is_minimised_numerically(smooth):
    """P_bat = P_bus + k·P_bus²: the stationarity condition is a cubic whose closed roots
    need complex numbers (once compiled into the kernel: an internal error), so the rate is
    minimised numerically, and no grid point of the admissible interval beats it."""
    study = smooth
    assert "energy" not in study.batches()[0].group.split["closed_form"]
    excess, steps = brute_force_excess(study, steps=60, designs_per_group=2)
    assert steps == 2 * 59 and excess <= 1e-9  # 60 samples: 59 steps
    results = study.run()
    assert all(p.feasible for p in results.points)
    assert max(balance_residual(p) for p in results.points) <= 1e-9
    assert results.points[0].metrics["E_loss_dc_kWh"] > 0


def test_a_state_of_the_topology_outside_the_stores_is_integrated(smooth):
    """der(E_bus) = P_em in the topology (once: an internal error): the state is integrated
    with the stores' (explicit Euler), so it ends at the demand's energy."""
    study = smooth
    group = study.batches()[0].group
    drive = drive_for(group, study.cycle.intervals, study.cycle.samples.distance_m)
    sim = simulate(group, drive, study.objective)
    np.testing.assert_allclose(sim.final["hess.E_bus"], sim.totals["E_em"], rtol=1e-12)


def test_a_converter_no_bound_makes_lossless_is_refused_at_its_loss(smooth):
    with pytest.raises(HessError) as err:
        smooth.lossless()  # its loss k*P_bus^2, with k unbounded
    (d,) = err.value.diagnostics
    assert "converter 'hess.dcdc'" in d.message and "P_loss" in d.message
    # at the user's equation of the loss
    assert (Path(d.span.path).name, d.span.line) == (SMOOTH.name, 14)


HEAD = "import HESS.*;\nimport HESS.Units.*;\n\n"
STUDY = ("\nstudy S \"a wiring\"\n  Vehicles.Model3Glider car;\n  Cycles.WLTC3bLow cycle;\n"
         "  {cls} hess(he.cell = Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4, P_design = 50 [kW]);\n"
         "  objective energy;\nend S;\n")
REFUSED = {
    "a control in no rate": (
        "model Idle \"the passive wiring and an input nothing uses\"\n"
        "  extends HESS.Topologies.PassiveHESS;\n"
        "  input Power u \"a control\";\nend Idle;\n", "Idle",
        "input Power u", "the control 'u' changes none of the objective rates"),
    "an if on the control": (
        "model Stepped \"more loss above 10 kW\"\n  extends HESS.Topologies.TwoPacks;\n"
        "  HESS.Converters.DCDC dcdc(eta = 0.98);\n  input Power P_dc \"control\";\n"
        "  Power P_extra \"extra loss\";\nequation\n  hp.P = P_em - P_dc;\n"
        "  dcdc.P_bus = P_dc;\n"
        "  P_extra = if P_dc > 10 [kW] then 0.02*(P_dc - 10 [kW]) else 0 [W];\n"
        "  he.P = dcdc.P_bat + P_extra;\nend Stepped;\n", "Stepped",
        "P_dc > 10 [kW]", "an `if` on the control 'P_dc' that is not a converter's sign test"),
    "a table of the control": (
        "model Mapped \"a converter loss from a table of its power\"\n"
        "  extends HESS.Topologies.TwoPacks;\n  HESS.Converters.DCDC dcdc(eta = 0.98);\n"
        "  input Power P_dc \"control\";\n  parameter Power p[:] = {-50, 0, 50} [kW];\n"
        "  parameter Power loss[:] = {1, 0, 1} [kW];\n  Power P_extra \"extra loss\";\n"
        "equation\n  hp.P = P_em - P_dc;\n  dcdc.P_bus = P_dc;\n"
        "  P_extra = interpolate(p, loss, P_dc, extrapolation = \"hold\");\n"
        "  he.P = dcdc.P_bat + P_extra;\nend Mapped;\n", "Mapped",
        "interpolate(p, loss, P_dc, extrapolation",
        "a table lookup that depends on the control 'P_dc'"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_what_the_minimiser_cannot_handle_is_refused_by_check(run_cli, tmp_path, case):
    model, cls, marker, words = REFUSED[case]
    text = HEAD + model + STUDY.format(cls=cls)
    path = tmp_path / "study.hess"
    path.write_text(text, encoding="utf-8")
    line = text[: text.index(marker)].count("\n") + 1
    for command in ("check", "run"):
        code, _, err = run_cli(command, path)
        assert code == 1 and f"{path}:{line}:" in err and words in err, err


def test_a_wiring_that_cannot_do_without_a_pack_says_so_at_the_ends():
    """A fixed split (hp.P = 0.3·P_em, he.P = 0.7·P_em) has no solution with a pack left out:
    γ = 0 and 1 are infeasible with that reason and the equation that has nothing left to
    solve; γ = 0.5 is solved."""
    path = HERE / "data" / "wirings" / "fixed_split.hess"
    by = {p.gamma: p for p in hessdsl.load(path).run().points}
    assert by[0.5].feasible, by[0.5].reason
    for gamma, store, line in ((0.0, "hp", 10), (1.0, "he", 11)):
        reason = by[gamma].reason
        assert not by[gamma].feasible
        assert reason.startswith(f"store '{store}' does not exist (strings = 0) and the wiring "
                                 "has no solution without it: "), reason
        assert f"{path}:{line}:" in reason and "over-determined" in reason, reason


def test_a_reason_from_cached_code_names_the_file_and_line_that_is_run(tmp_path):
    """The code is cached by structure, so a copy of the wiring elsewhere, two lines lower,
    runs the code compiled for the original: its reason names the copy and its own line."""
    here = HERE / "data" / "wirings"
    hessdsl.load(here / "fixed_split.hess").run()
    copy = tmp_path / "fixed_split.hess"
    copy.write_text("\n\n" + (here / "fixed_split.hess").read_text(encoding="utf-8"),
                    encoding="utf-8")
    shutil.copy(here / "wltc_low_60.csv", tmp_path)
    reason = next(p.reason for p in hessdsl.load(copy).run().points if p.gamma == 0.0)
    assert f"({copy}:12:3)" in reason and str(here) not in reason, reason
