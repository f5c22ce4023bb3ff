"""ThreeStoreHESS: two controls, and charge-sustaining on two stores (topologies.md).

- a user's study of it (tests/data/threestore) passes `hess check` and `hess run`;
- the energy balance closes on every feasible point;
- the nested 2-D minimiser equals a per-step brute force over the admissible set;
- a store that does not exist carries no power: with the third store empty (beta = 0) it is
  the SemiActiveHESS it reduces to, and with hp empty too (gamma = 0) the he pack alone;
- energy_cs brings both hp and sc back to their start SoC (a co-state each, shot together);
- the DP refuses two controls at the topology's declaration (`hess run --method dp` too).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from balance import assert_energy_balance
from nested import nested_brute_force

import hessdsl
from hessdsl.diagnostics import HessError
from hessdsl.solve.sustaining import CS_TOLERANCE

STUDY = Path(__file__).parent / "data" / "threestore" / "three.hess"
STORES = ("he", "hp", "sc")


@pytest.fixture(scope="module")
def three():
    return hessdsl.load(STUDY, study_name="Three")


@pytest.fixture(scope="module")
def runs(three):
    return {"energy": three.run("energy"), "energy_cs": three.run("energy_cs"),
            "semi": hessdsl.load(STUDY, study_name="Semi").run("energy")}


def _key(p):
    return round(p.gamma, 9), round(p.values["hess.beta"], 9)


def test_a_users_study_checks_and_runs(run_cli, tmp_path):
    code, out, err = run_cli("check", STUDY)
    assert code == 0, err
    assert "study Three" in out and "3 inputs" in out and "8 design points" in out
    path = tmp_path / "three.json"
    code, out, err = run_cli("run", STUDY, "--name", "Three", "--json", path)
    assert code == 0, err
    assert "optimum by beta" in out
    pair = json.loads(path.read_text())["pairs"][0]
    assert pair["topology"] == "HESS.Topologies.ThreeStoreHESS"
    assert [s["name"] for s in pair["stores"]] == list(STORES)
    assert pair["stores"][2]["cell"] == "LTO32140"  # the library's default third store
    assert all(f"dSoC_{s}" in pair["points"][0] for s in STORES)


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_energy_balance_closes_on_every_feasible_point(runs, objective):
    feasible = [p for p in runs[objective].points if p.feasible]
    assert len(feasible) >= 6
    for p in feasible:
        assert p.store_names == list(STORES)
        assert_energy_balance(p)


def test_without_the_third_store_it_is_the_semi_active_wiring(runs):
    """beta = 0: sc does not exist, DC-DC 2 carries nothing, and the rest is SemiActiveHESS
    (he behind DC-DC 1, hp on the bus) at the same gamma; gamma = 0 leaves the he pack alone
    behind its converter (two stores fixed at rest at once). J_E agrees to 1e-9; the split
    between the stores to the golden-section search's resolution of the outer control (about
    1e-3 W a step, where the rate is flat to rounding: 1e-6 of a store's energy)."""
    semi = {round(p.gamma, 9): p for p in runs["semi"].points}
    empty = [p for p in runs["energy"].points if p.values["hess.beta"] == 0]
    assert len(empty) == 4
    for p in empty:
        q = semi[round(p.gamma, 9)]
        assert p.feasible and q.feasible, (p.reason, q.reason)
        assert p.metrics["Np_sc"] == 0 and p.metrics["E_ec_sc_kWh"] == 0
        assert p.metrics["J_E_kWh"] == pytest.approx(q.metrics["J_E_kWh"], rel=1e-9)
        for key in ("E_ec_{}_kWh", "E_loss_{}_kWh", "dSoC_{}", "T_peak_{}_K"):
            for s in ("he", "hp"):
                assert p.metrics[key.format(s)] == pytest.approx(q.metrics[key.format(s)],
                                                                 rel=1e-6, abs=1e-12), key
        assert p.metrics["E_loss_dc_kWh"] == pytest.approx(q.metrics["E_loss_dc_kWh"],
                                                           rel=1e-6)


def test_a_store_that_does_not_exist_carries_no_power(three):
    study = hessdsl.load(STUDY, study_name="Three", gamma=[0.0, 0.9],
                         overrides={"hess.beta": [0.0, 0.1]})
    results = study.run("energy", keep_traces=True)
    by = {_key(p): p for p in results.points}
    for key, gone in (((0.0, 0.0), ("hp", "sc")), ((0.0, 0.1), ("hp",)), ((0.9, 0.0), ("sc",)),
                      ((0.9, 0.1), ("he",))):
        p = by[key]
        assert p.feasible, p.reason
        tr = results.trace(p)
        for s in gone:
            assert p.metrics[f"Np_{s}"] == 0
            assert np.all(tr[f"P_{s}"] == 0) and np.all(tr[f"I_{s}"] == 0)
        np.testing.assert_allclose(sum(tr[f"P_{s}"] for s in STORES if s not in gone),
                                   tr["P_em"] + tr["P_he"] - tr["P_he_bus"] +
                                   tr["P_sc"] - tr["P_sc_bus"], rtol=1e-9, atol=1e-6)


def test_shares_above_one_are_a_design_constraint():
    """gamma + beta <= 1 is the topology's assert: designs that break it are infeasible with
    its message, and a study whose every design breaks it is an error at the user's value."""
    study = hessdsl.load(STUDY, study_name="Three", gamma=[0.5, 0.95],
                         overrides={"hess.beta": [0.1]})
    ok, over = study.run("energy").points
    assert ok.feasible and not over.feasible
    assert "gamma + beta of hp and sc exceed 1" in over.reason
    with pytest.raises(HessError) as err:
        hessdsl.load(STUDY, study_name="Three", gamma=[0.95], overrides={"hess.beta": [0.1]})
    assert "exceed 1: it fails with 'hess.beta' = 0.1" in str(err.value)


def test_the_nested_minimiser_equals_a_brute_force_over_both_controls(three):
    """Replay the kernel's controls step by step (gamma 0.2, beta 0.1: all three stores) and
    search the admissible set densely at every step: every limit checked at every grid point
    by the compiled values; no admissible point has a lower rate than the kernel's choice."""
    worse, moved, _, _ = nested_brute_force(three, {"hess.gamma": 0.2, "hess.beta": 0.1},
                                            steps=150, inner_span=120e3)
    assert worse == 0
    assert moved > 10  # the third store takes part: the search is over both controls


def test_charge_sustaining_holds_both_sustained_stores(runs):
    """energy_cs with sustained hp and sc: a co-state each, shot together; both end at their
    start SoC where a third store carries the cycle, and a design whose only remaining store
    is the he-less pair is refused with the reason."""
    points = {_key(p): p for p in runs["energy_cs"].points}
    for key, p in points.items():
        if key == (0.9, 0.1):  # he does not exist: hp and sc alone cannot be sustained
            assert not p.feasible and "no store other than hp, sc" in p.reason
            continue
        assert p.feasible, (key, p.reason)
        for s in ("hp", "sc"):
            assert abs(p.metrics[f"dSoC_{s}"]) <= CS_TOLERANCE, (key, s)
    both = points[(0.2, 0.1)]
    assert both.extra["lam_hp_V"] > 0 and both.extra["lam_sc_V"] > 0
    free = {_key(p): p for p in runs["energy"].points}
    # holding the stores costs energy against the free end, and the he pack supplies it
    assert both.metrics["J_E_kWh"] >= free[(0.2, 0.1)].metrics["J_E_kWh"] - 1e-9
    assert both.metrics["dSoC_he"] < free[(0.2, 0.1)].metrics["dSoC_he"]


def test_sustain_written_in_the_study_holds_both_stores_like_energy_cs(runs):
    """`objective energy; sustain hess.hp, hess.sc;` with no store flagged is energy_cs with
    both flagged: the same co-states and the same optimum."""
    (held,) = hessdsl.load(STUDY, study_name="HeldByName").run().points
    cs = {_key(p): p for p in runs["energy_cs"].points}[(0.2, 0.1)]
    assert held.feasible
    assert held.metrics["J_E_kWh"] == pytest.approx(cs.metrics["J_E_kWh"], rel=1e-9)
    for s in ("hp", "sc"):
        assert held.extra[f"lam_{s}_V"] == pytest.approx(cs.extra[f"lam_{s}_V"], rel=1e-6)


def test_dp_refuses_two_controls_at_the_topology(three):
    from hessdsl.solve.dp import solve_dp

    with pytest.raises(HessError) as err:
        solve_dp(three, [0.2], "energy_cs")
    (d,) = err.value.diagnostics
    assert (Path(d.span.path).name, d.span.line, d.span.column) == ("three.hess", 10, 29)
    assert "dynamic programming handles one control" in d.message
    assert "(P_he_bus, P_sc_bus)" in d.message


def test_dp_holds_any_one_store_of_a_one_control_topology():
    """The semi-active wiring with the he pack held instead of hp (the hp pack is small:
    the he pack must help at the peaks and be recharged): the DP grids the he SoC, ends it
    at its start like PMP's shot co-state, and agrees with PMP within 0.5 %."""
    from hessdsl.solve.dp import solve_dp

    study = hessdsl.load(STUDY, study_name="HeldHe")
    (free,) = study.run("energy").points
    (pmp,) = study.run("energy_cs").points
    (dp,) = solve_dp(study, None, "energy_cs").points
    assert free.feasible and pmp.feasible and dp.feasible, (pmp.reason, dp.reason)
    assert abs(free.metrics["dSoC_he"]) > 10 * CS_TOLERANCE  # held, it has to move
    for p in (pmp, dp):
        assert abs(p.metrics["dSoC_he"]) <= CS_TOLERANCE
    assert pmp.metrics["J_E_kWh"] == pytest.approx(dp.metrics["J_E_kWh"], rel=5e-3)


def test_more_sustained_stores_than_controls_are_refused_at_the_topology(run_cli, tmp_path):
    """Each sustained store needs a control to move its end SoC: all three is refused by
    `hess check`, at the topology's declaration, not shot in vain."""
    path = tmp_path / "held.hess"
    path.write_text(
        "import HESS.*;\n\nstudy T \"three held stores\"\n  Vehicles.Model3Glider car;\n"
        "  Cycles.WLTC3bLow cycle;\n  Topologies.ThreeStoreHESS hess(he.cell = Cells.NCA_M35A, "
        "hp.cell = Cells.NMC_VTC4,\n    he.sustained = true, P_design = 50 [kW]);\n"
        "  objective energy_cs;\nend T;\n", encoding="utf-8")
    code, _, err = run_cli("check", path)
    assert code == 1
    assert f"{path}:6:29: error: charge-sustaining holds at most 2 stores in " \
        "HESS.Topologies.ThreeStoreHESS (one per control); sustained = true on 'he', 'hp', " \
        "'sc'" in err, err


def test_the_recording_carries_both_controls(tmp_path):
    """`--rrd` of a two-control study: every design's series, both controls and their
    intervals among them, read back with Rerun's own reader equal the traces."""
    from test_views_rerun import check_design, chunks_by_entity

    from hessdsl.views import rerun_log

    results = hessdsl.load(STUDY, study_name="Three", gamma=[0.2],
                           overrides={"hess.beta": [0.1]}).run("energy", keep_traces=True)
    (p,) = results.points
    trace = results.trace(p)
    for control in ("P_he_bus", "P_sc_bus"):
        assert np.all(trace[f"{control}_min"] <= trace[control] + 1e-6)
        assert np.all(trace[control] <= trace[f"{control}_max"] + 1e-6)
    assert {"P_he_bus", "P_sc_bus"} <= {s.key for _, _, series in rerun_log.quantities(results)
                                         for s in series}
    path = tmp_path / "three.rrd"
    rec = rerun_log.write_recording(results, path)
    check_design(chunks_by_entity(path), rec.designs[(p.pair, p.gamma)], results, p)


def test_the_tui_shows_three_stores_and_two_controls(three, runs, tmp_path):
    """The TUI's pilot: the sweep of the two-control study fills the table, and a row's
    power traces are the demand, both controls and the three stores, as the API gives them."""
    from test_views_tui import SIZE, sync, wait_done

    from hessdsl.views.tui.app import HessApp
    from hessdsl.views.tui.widgets import SweepTable, TracePlot

    @sync
    async def drive():
        app = HessApp(str(STUDY), study_name="Three", out_dir=tmp_path)
        async with app.run_test(size=SIZE) as pilot:
            await wait_done(pilot)
            assert app.query_one(SweepTable).row_count == len(runs["energy"].points)
            await pilot.press("down")
            await pilot.pause(0.1)
            plot = app.query_one("#trace-power", TracePlot)
            # the bus's own traces first (the demand, then the controls), then the stores
            assert plot.keys[:3] == ("P_em", "P_he_bus", "P_sc_bus")
            assert sorted(plot.keys[3:]) == ["P_he", "P_hp", "P_sc"]
            assert sorted(app.query_one("#trace-soc", TracePlot).keys) == \
                ["SoC_he", "SoC_hp", "SoC_sc"]
            point = app.query_one("PointInfo").point
            np.testing.assert_allclose(plot.data["P_sc_bus"],
                                       app.point_traces(point)["P_sc_bus"] * 1e-3, rtol=1e-9,
                                       atol=1e-12)

    drive()


def test_hess_run_method_dp_refuses_two_controls_before_solving(run_cli):
    """At run start, with the topology's declaration in the study and the two controls."""
    code, _, err = run_cli("run", STUDY, "--name", "Three", "--method", "dp", "--quiet")
    assert code == 1 and f"{STUDY}:10:29: " in err, err
    assert "dynamic programming handles one control: topology 'hess'" in err, err
    assert "has 2 (P_he_bus, P_sc_bus)" in err and "hess run without --method dp" in err, err
