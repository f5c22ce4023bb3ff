"""Loops without a closed form (compile/implicit): a user's Butler-Volmer cell
(tests/data/newton, V = Voc - R0·I - a·asinh(I/I0)) solved per step by the generated damped
Newton iteration, passively (no control), behind a converter (inside the numeric minimiser)
and as the third store of two controls (inside the nested minimiser), checked against scipy's
brentq, a per-step brute force and the energy balance;
a loop without a root within its limits is an infeasible design named at its step."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from nested import nested_brute_force
from scipy.optimize import brentq

import hessdsl
from hessdsl.compile.codegen import load_functions
from hessdsl.compile.implicit import Implicit
from hessdsl.solve.pmp import drive_for, simulate, store_exists
from hessdsl.solve.verify import balance_residual, brute_force_excess

HERE = Path(__file__).parent
DATA = HERE / "data" / "newton"
STUDIES = DATA / "studies.hess"
# the cells of tests/data/newton/Echem (BVCell, LinearCell), written out again
BV = {"V0": 3.75, "k_soc": 0.6, "R0": 0.02, "a": 0.05, "I0": 0.5}
LINEAR = {"V0": 3.7, "k_soc": 0.5, "R0": 0.02}


def _bv_current(voc: float, v: float) -> float:
    """The cell current at terminal voltage v: Voc - R0·I - a·asinh(I/I0) = v (decreasing)."""
    return brentq(lambda i: voc - BV["R0"] * i - BV["a"] * np.arcsinh(i / BV["I0"]) - v,
                  -1e4, 1e4, xtol=1e-14, rtol=1e-15)


def _parallel_bus(power: float, soc_bulk: float, soc_boost: float, packs: dict) -> tuple:
    """(bus voltage, bulk pack current) of both packs on the bus delivering ``power``: the
    root of V·(I_bulk(V) + I_boost(V)) = power on the high-voltage side (where the packs
    work), by brentq; ``packs``: Ns and Np of each pack (Np = 0: the pack does not exist)."""
    voc_bulk = BV["V0"] + BV["k_soc"] * (soc_bulk - 0.5)
    voc_boost = LINEAR["V0"] + LINEAR["k_soc"] * (soc_boost - 0.5)

    def currents(v_bus):
        bulk = packs["Np_bulk"] * _bv_current(voc_bulk, v_bus / packs["Ns_bulk"]) \
            if packs["Np_bulk"] else 0.0
        boost = packs["Np_boost"] * (voc_boost - v_bus / packs["Ns_boost"]) / LINEAR["R0"] \
            if packs["Np_boost"] else 0.0
        return bulk, boost

    ends = [packs[f"Ns_{s}"] * voc for s, voc in (("bulk", voc_bulk), ("boost", voc_boost))
            if packs[f"Np_{s}"]]
    v_bus = brentq(lambda v: v * sum(currents(v)) - power, 0.8 * min(ends), 1.2 * max(ends),
                   xtol=1e-13, rtol=1e-15)
    return v_bus, currents(v_bus)[0]


@pytest.fixture(scope="module")
def passive():
    return hessdsl.load(STUDIES, study_name="Passive")


def test_check_accepts_the_wirings_and_their_compile_stage(run_cli):
    code, out, err = run_cli("check", "--compile", STUDIES)
    assert code == 0, err
    for study in ("Passive", "Active", "Overloaded", "FromZero", "FromStart", "OnTheBus",
                  "ThreeStores"):
        assert f"study {study}: " in out


def test_the_passive_loop_is_the_root_brentq_finds_at_every_step(passive):
    """Per step the kernel's bus voltage and bulk current (Newton on the cell's overpotential
    inside the circuit's loop, from the SoCs at the step's start) equal brentq's, on both
    ends (one pack alone) and inside (both packs: the loop)."""
    group = passive.batches()[0].group
    drive = drive_for(group, passive.cycle.intervals, passive.cycle.samples.distance_m)
    sim = simulate(group, drive, passive.objective, keep_traces=True)
    assert sim.feasible.all()
    tr, params = sim.traces, group.kernel_params
    exists = dict(zip((s.name for s in group.contract.stores), store_exists(group).T,
                      strict=True))
    for d in range(group.n):
        packs = {f"{n}_{s}": int(np.broadcast_to(params[f"hess.{s}.{n}"], (group.n,))[d])
                 * (n == "Ns" or bool(exists[s][d])) for n in ("Ns", "Np")
                 for s in ("bulk", "boost")}
        for k in range(0, len(drive.dt), 7):
            v_bus, i_bulk = _parallel_bus(tr["P_em"][k, d], tr["SoC_bulk"][k, d],
                                          tr["SoC_boost"][k, d], packs)
            if packs["Np_bulk"]:
                assert tr["V_bulk"][k, d] == pytest.approx(v_bus, rel=1e-10)
                assert tr["I_bulk"][k, d] == pytest.approx(i_bulk, rel=1e-8, abs=1e-8)
            if packs["Np_boost"]:
                assert tr["V_boost"][k, d] == pytest.approx(v_bus, rel=1e-10)


def test_hess_run_closes_the_energy_balance(run_cli, tmp_path):
    out = tmp_path / "passive.json"
    code, _, err = run_cli("run", STUDIES, "--name", "Passive", "--quiet", "--json", out)
    assert code == 0, err
    (pair,) = json.loads(out.read_text())["pairs"]
    assert [p["gamma"] for p in pair["points"]] == [0, 0.3, 0.6, 1]
    for p in pair["points"]:
        assert p["feasible"], p["reason"]
        for s in ("bulk", "boost"):
            assert p[f"E_ec_{s}_kWh"] == pytest.approx(
                p[f"E_t_{s}_kWh"] + p[f"E_loss_{s}_kWh"], rel=1e-9, abs=1e-12)
        # no converter: what the packs deliver at their terminals is the motor's demand
        assert p["E_t_bulk_kWh"] + p["E_t_boost_kWh"] == pytest.approx(p["E_em_kWh"],
                                                                      rel=1e-6)
    # on the bus together the fresher bulk pack charges the boost pack
    inside = pair["points"][1]
    assert inside["E_ec_boost_kWh"] < 0 < inside["E_ec_bulk_kWh"]


def test_newton_inside_the_minimiser_of_one_control():
    """The bulk pack behind the converter: the rate of the control goes through the Newton
    block (its slope by the implicit function theorem); no grid point of the admissible
    interval beats the kernel's choice, the currents satisfy the cell's equation, and the
    energy balance closes."""
    study = hessdsl.load(STUDIES, study_name="Active")
    group = study.batches()[0].group
    assert "energy" not in group.split["closed_form"]
    excess, steps = brute_force_excess(study, steps=60, designs_per_group=2)
    assert steps == 2 * 60 and excess <= 1e-9
    drive = drive_for(group, study.cycle.intervals, study.cycle.samples.distance_m)
    sim = simulate(group, drive, study.objective, keep_traces=True)
    tr, params = sim.traces, group.kernel_params
    for d in (1, 2):  # both packs exist
        ns = float(np.broadcast_to(params["hess.bulk.Ns"], (group.n,))[d])
        np_ = float(np.broadcast_to(params["hess.bulk.Np"], (group.n,))[d])
        voc = BV["V0"] + BV["k_soc"] * (tr["SoC_bulk"][:, d] - 0.5)
        i = tr["I_bulk"][:, d] / np_
        residual = voc - BV["R0"] * i - BV["a"] * np.arcsinh(i / BV["I0"]) - tr["V_bulk"][:, d] / ns
        assert np.abs(residual).max() <= 1e-9
    results = study.run()
    assert all(p.feasible for p in results.points)
    assert max(balance_residual(p) for p in results.points) <= 1e-9


def test_newton_inside_the_minimiser_of_two_controls():
    """The three-store wiring with its third store of Butler-Volmer cells: the inner
    control's rate goes through the Newton block inside the nested minimiser. No point of a
    dense grid over both controls beats the kernel's pair, the third store's currents
    satisfy the cell's equation, and the energy balance closes."""
    study = hessdsl.load(STUDIES, study_name="ThreeStores")
    assert "energy" not in study.batches()[0].group.split["closed_form"]
    worse, moved, part, sim = nested_brute_force(study, {"hess.gamma": 0.2, "hess.beta": 0.1},
                                                 steps=None, inner_span=120e3)
    assert worse == 0
    # the Butler-Volmer store carries power at some steps of this gentle cycle; its rate goes
    # through the Newton block at every candidate of every step
    assert moved >= 5, moved
    tr, params = sim.traces, part.kernel_params
    ns, np_ = (float(np.ravel(params[f"hess.sc.{n}"])[0]) for n in ("Ns", "Np"))
    voc = BV["V0"] + BV["k_soc"] * (tr["SoC_sc"][:, 0] - 0.5)
    i = tr["I_sc"][:, 0] / np_
    residual = voc - BV["R0"] * i - BV["a"] * np.arcsinh(i / BV["I0"]) - tr["V_sc"][:, 0] / ns
    assert np.abs(residual).max() <= 1e-9
    results = study.run()
    assert all(p.feasible for p in results.points)
    assert max(balance_residual(p) for p in results.points) <= 1e-9


def test_code_with_a_newton_block_in_a_limits_inverse_is_served_from_the_cache(
        tmp_path, monkeypatch):
    """The inverses of the bulk pack's limits go through its Newton block: they take the
    cell's declared current limits as the forward code does, so the judgement recorded with
    the cached code holds at the next load (it recorded the limits as absent, failed on every
    load, and each `hess run` derived the code again and added a variant to the entry)."""
    from hessdsl.compile import study as cs

    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "cache"))
    misses = []
    generate = cs._generate
    monkeypatch.setattr(cs, "_generate", lambda flat, *a: misses.append(flat.name) or
                        generate(flat, *a))
    first = cs.compile_study(str(STUDIES), study_name="Active")
    assert len(misses) == len(first.groups) and first.cache_hits == 0
    again = cs.compile_study(str(STUDIES), study_name="Active")
    assert len(misses) == len(first.groups) and again.cache_hits == len(again.groups)
    [entry] = [json.loads(p.read_text(encoding="utf-8"))
               for p in (tmp_path / "cache").glob("*.json")]
    assert len(entry["variants"]) == 1


def test_a_limit_whose_other_bound_lies_beyond_the_loops_limits_closes_the_right_side():
    """The hp pack of Butler-Volmer cells on the bus of the paper's wiring: its voltage at
    V_min needs a current beyond I_max, where the Newton loop has no value, so the slope
    between the two probes of the voltage limit is unknown; the side the V_max bound closes
    follows from the bounds (once: `no admissible P_dc at step 0 …: the limits of
    hess.hp.cell.V need P_dc >= 63.19 kW`, with P_dc = 0 admissible at rest). Every point is
    feasible, its interval at rest holds 0, no grid point beats the minimiser, and the energy
    balance closes."""
    study = hessdsl.load(STUDIES, study_name="OnTheBus")
    excess, steps = brute_force_excess(study, steps=60, designs_per_group=2)
    assert steps == 2 * 60 and excess <= 1e-9
    group = study.batches()[0].group
    drive = drive_for(group, study.cycle.intervals, study.cycle.samples.distance_m)
    sim = simulate(group, drive, study.objective, keep_traces=True)
    assert sim.feasible.all()
    assert drive.P_em[0, 0] == 0
    assert (sim.traces["P_dc_min"][0] <= 0).all() and (sim.traces["P_dc_max"][0] >= 0).all()
    results = study.run()
    assert all(p.feasible for p in results.points)
    assert max(balance_residual(p) for p in results.points) <= 1e-9


def test_a_loop_without_a_root_within_its_limits_is_an_infeasible_step(run_cli, tmp_path):
    """The bulk pack alone, too small for the regenerated power at step 36: the root of its
    current lies below the cell's I_min (brentq finds it without the limits), the clipped
    Newton iteration does not converge, and the design is infeasible with the step, the time,
    the demand, the unknown and the loop's equation; nothing is reported as a number."""
    out = tmp_path / "overloaded.json"
    code, _, err = run_cli("run", STUDIES, "--name", "Overloaded", "--quiet", "--json", out)
    assert code == 0, err
    (pair,) = json.loads(out.read_text())["pairs"]
    alone = pair["points"][0]
    assert alone["gamma"] == 0 and not alone["feasible"]
    reason = alone["reason"]
    assert reason.startswith("limits broken at step 36 (t = 36 s, P_em = -4.405 kW): "
                             "hess.bulk.cell.I has no value"), reason
    assert "limits [-4.2, 29.9466]" in reason
    assert ("no solution of hess.bulk.cell.I within their limits: the Newton iteration of the "
            f"loop did not converge ({DATA / 'Echem' / 'Parallel.hess'}:18:3)") in reason
    assert all(alone[k] is None for k in ("J_E_kWh", "J_TCO_usd", "E_ec_bulk_kWh",
                                          "dSoC_bulk", "J"))
    study = hessdsl.load(STUDIES, study_name="Overloaded")
    group = study.batches()[0].group
    drive = drive_for(group, study.cycle.intervals, study.cycle.samples.distance_m)
    assert drive.P_em[36, 0] == pytest.approx(-4405, abs=1)
    sim = simulate(group, drive, study.objective, keep_traces=True)
    soc = sim.traces["SoC_bulk"][35, 0]  # before the step (step 35 was still solved)
    assert np.isfinite(soc)
    packs = {"Ns_bulk": 96, "Np_bulk": alone["Np_bulk"], "Ns_boost": 96, "Np_boost": 0}
    _, i_bulk = _parallel_bus(drive.P_em[36, 0], soc, 0.5, packs)
    assert i_bulk / packs["Np_bulk"] < -4.2


def test_the_declared_start_value_chooses_the_root_and_is_part_of_the_cached_code():
    """Echem.WideCell (I_max = 400 A) has two roots at every power: from 0 the iteration
    finds the low current (the same as brentq's, as BVCell); from `I(start = 150 [A])` the
    high one, where the cell's voltage is 0 (brentq: the other root), below V_min at the first
    step. The start value is baked into the generated code, so the code compiled for one
    (cached by structure, the same for both) does not serve the other."""
    low = hessdsl.load(STUDIES, study_name="FromZero").run().points[0]
    assert low.feasible, low.reason
    passive = hessdsl.load(STUDIES, study_name="Passive").run().points[0]
    assert low.metrics["J_E_kWh"] == pytest.approx(passive.metrics["J_E_kWh"], rel=1e-12)
    high = hessdsl.load(STUDIES, study_name="FromStart").run().points[0]
    assert not high.feasible
    head = "limits broken at step 0 (t = 0 s, P_em = 0 kW): hess.bulk.cell.V = "
    assert high.reason.startswith(head), high.reason
    assert abs(float(high.reason[len(head):].split(",")[0])) <= 1e-9
    assert "limits [2.5, 4.2]" in high.reason and "119 steps break limits" in high.reason
    voc = BV["V0"] + BV["k_soc"] * 0.4  # SoC 0.9 at the start
    other = _bv_current(voc, 0.0)
    assert 150 < other < 400  # the root the start value leads to: within the limits


def _solve(residual, x, p, values, low=None, high=None, start=None) -> np.ndarray:
    """The generated (vectorised) Newton function of ``residual`` = 0 for x, at p = values."""
    block = Implicit([residual], [x], [p], [low], [high], [start])
    return load_functions("\n".join(block.source(scalar=False)))[block.name](values)[0]


def test_the_start_value_and_the_limits_choose_the_root():
    """x = p·sin(x) has the roots 0 and ±r(p) for p > 1: the iteration starts from the declared
    start value (else 0, or the middle of finite limits that exclude 0), every iterate stays
    within the limits, and limits without a root inside give NaN (an infeasible step)."""
    x, p = sp.Symbol("x", real=True), sp.Symbol("p", real=True)
    residual = x - p * sp.sin(x)
    ps = np.array([1.5, 2.0, 2.5])
    roots = np.array([brentq(lambda y, q=q: y - q * np.sin(y), 0.5, 3.2, xtol=1e-15) for q in ps])
    np.testing.assert_array_equal(_solve(residual, x, p, ps), 0.0)  # from 0
    np.testing.assert_allclose(_solve(residual, x, p, ps, start=sp.Float(2.0)), roots,
                               rtol=1e-10)
    np.testing.assert_allclose(_solve(residual, x, p, ps, start=sp.Float(-2.0)), -roots,
                               rtol=1e-10)
    # 0 outside the limits: from their middle; a start value outside them is clipped
    np.testing.assert_allclose(_solve(residual, x, p, ps, low=sp.Float(0.5), high=sp.Float(3.2)),
                               roots, rtol=1e-10)
    np.testing.assert_allclose(_solve(residual, x, p, ps, low=sp.Float(0.5), high=sp.Float(3.2),
                                      start=sp.Float(5.0)), roots, rtol=1e-10)
    # limits that are expressions of the knowns: [p/2, 0.9·p] holds r(p) only for p = 2.5
    inside = _solve(residual, x, p, ps, low=p / 2, high=sp.Float(0.9) * p)
    assert np.isnan(inside[:2]).all() and (roots[:2] > 0.9 * ps[:2]).all()
    assert inside[2] == pytest.approx(roots[2], rel=1e-10)
    assert np.isnan(_solve(residual, x, p, ps, low=sp.Float(0.2), high=sp.Float(0.4))).all()


KNOT = ("import HESS.*;\nimport HESS.Units.*;\n\n"
        "model Knotted \"the passive wiring with a loop of four exponentials\"\n"
        "  extends HESS.Topologies.PassiveHESS;\n"
        "  Real x1;\n  Real x2;\n  Real x3;\n  Real x4;\n"
        "equation\n"
        "  exp(x1) + exp(x2) = 2 + P_em/(100 [kW]);\n"
        "  exp(x2) + exp(x3) = 2;\n  exp(x3) + exp(x4) = 2;\n  exp(x4) + exp(x1*x2) = 2;\n"
        "end Knotted;\n\n"
        "study S \"a loop Newton cannot tear\"\n  Vehicles.Model3Glider car;\n"
        "  Cycles.Cycle cycle(file = \"wltc_low_120.csv\");\n"
        "  Knotted hess(he.cell = Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4, P_design = 50 [kW]);\n"
        "  objective energy;\nend S;\n")


def test_a_loop_newton_cannot_tear_is_refused_by_check_at_its_line(run_cli, tmp_path):
    path = tmp_path / "knot.hess"
    path.write_text(KNOT, encoding="utf-8")
    shutil.copy(DATA / "wltc_low_120.csv", tmp_path)
    line = KNOT[: KNOT.index("exp(x1) + exp(x2)")].count("\n") + 1
    for command in (("check", "--compile"), ("run",)):
        code, _, err = run_cli(*command, path)
        assert code == 1 and f"{path}:{line}:3:" in err, err
        assert "no closed form, and 4 unknowns remain after tearing" in err, err
        assert "at most 3 unknowns of a loop" in err, err
