"""Energy bookkeeping of every feasible point (results-json.md, 1e-6 relative):

    E_ec,b = E_t,b + E_loss,b per pack
    E_t,hp + E_t,he = E_em + E_loss,dc
    E_em = E_shaft + E_loss,em        wherever no friction braking was needed

and the totals against the integrals of the traces. A hard stop that exceeds the motor's
regeneration limit (239 kW) checks that the third balance opens by exactly the friction
braking energy (from the independent reference vehicle model)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

import hessdsl

HERE = Path(__file__).parent
STUDIES = HERE / "data" / "solve" / "studies.hess"
SHORT = HERE / "data" / "short_study.hess"
KWH = 3.6e6
P_EM_MAX = 239e3
RTOL = 1e-6

RUNS = [(SHORT, None, "energy"), (SHORT, None, "tco"), (SHORT, None, "energy_cs"),
        (STUDIES, "PairsStudy", "energy"), (STUDIES, "PairsStudy", "tco"),
        (STUDIES, "PairsStudy", "energy_cs"), (STUDIES, "HarshStudy", "energy"),
        (STUDIES, "DownhillStudy", "energy"), (STUDIES, "DownhillStudy", "tco")]


@pytest.fixture(scope="module")
def loaded():
    cache = {}

    def get(path, name):
        if (path, name) not in cache:
            cache[path, name] = hessdsl.load(path, study_name=name)
        return cache[path, name]

    return get


def _balance(a, b, scale, what):
    assert abs(a - b) <= RTOL * scale, f"{what}: {a!r} vs {b!r} (scale {scale:.6g})"


@pytest.mark.parametrize(("path", "name", "objective"), RUNS,
                         ids=[f"{n or 'short'}-{o}" for _, n, o in RUNS])
def test_balances_close_on_every_feasible_point(loaded, path, name, objective):
    study = loaded(path, name)
    results = study.run(objective=objective, keep_traces=True)
    dt = np.diff(np.asarray(study.cycle.samples.t, dtype=float))
    feasible = [p for p in results.points if p.feasible]
    assert feasible
    for p in feasible:
        m, tr = p.metrics, results.trace(p)
        where = f"{p.pair} γ={p.gamma} ({objective})"
        scale = abs(m["E_em_kWh"]) + abs(m["E_ec_hp_kWh"]) + abs(m["E_ec_he_kWh"])
        for b in ("hp", "he"):
            _balance(m[f"E_ec_{b}_kWh"], m[f"E_t_{b}_kWh"] + m[f"E_loss_{b}_kWh"],
                     max(abs(m[f"E_ec_{b}_kWh"]), 1e-9 * scale), f"{where}: E_ec,{b}")
            assert m[f"E_loss_{b}_kWh"] >= -1e-12 * scale, where  # R·I² (rounding aside)
        _balance(m["E_t_hp_kWh"] + m["E_t_he_kWh"], m["E_em_kWh"] + m["E_loss_dc_kWh"],
                 scale, f"{where}: bus")
        assert m["E_loss_dc_kWh"] >= 0 and m["E_loss_em_kWh"] > 0, where
        # no regeneration beyond the motor's limit on these cycles: no friction braking
        assert tr["P_em"].min() > -P_EM_MAX, where
        _balance(m["E_em_kWh"], m["E_shaft_kWh"] + m["E_loss_em_kWh"], abs(m["E_em_kWh"])
                 + abs(m["E_shaft_kWh"]), f"{where}: motor")
        # the totals are the integrals of the traces
        integ = {k: float(np.sum(tr[k] * dt)) / KWH for k in ("P_em", "P_hp", "P_he")}
        _balance(integ["P_em"], m["E_em_kWh"], scale, f"{where}: ∫P_em")
        _balance(integ["P_hp"], m["E_t_hp_kWh"], scale, f"{where}: ∫P_hp")
        _balance(integ["P_he"], m["E_t_he_kWh"], scale, f"{where}: ∫P_he")
        loss_dc = float(np.sum((tr["P_he"] - tr["P_dc"]) * dt)) / KWH if m["Np_he"] else 0.0
        _balance(loss_dc, m["E_loss_dc_kWh"], scale, f"{where}: E_loss,dc")
        for b in ("hp", "he"):  # (a pack that does not exist has no voltage: NaN)
            e_t = float(np.sum(tr[f"V_{b}"] * tr[f"I_{b}"] * dt)) / KWH if m[f"Np_{b}"] else 0.0
            _balance(e_t, m[f"E_t_{b}_kWh"], scale, f"{where}: ∫V·I {b}")


def test_friction_braking_opens_the_motor_balance(loaded):
    """A stop from 30 m/s in 2 s asks for ~0.56 MW of braking: P_em is clipped at −239 kW
    and E_em − (E_shaft + E_loss,em) is the friction-braking energy (a positive number)."""
    study = loaded(STUDIES, "BrakeStudy")
    results = study.run(keep_traces=True)
    t = np.asarray(study.cycle.samples.t, dtype=float)
    v = np.asarray(study.cycle.samples.v, dtype=float)
    dt = np.diff(t)
    assert [p.feasible for p in results.points] == [True, True, True]
    for p in results.points:
        m, tr = p.metrics, results.trace(p)
        assert tr["P_em"].min() == pytest.approx(-P_EM_MAX, rel=1e-12)
        veh = pr.vehicle_power(t, v, m["mass_cells_kg"])
        friction = float(np.sum((veh["P_em"] - veh["P_shaft"] - veh["P_loss_em"]) * dt)) / KWH
        assert friction > 0.05  # kWh
        gap = m["E_em_kWh"] - m["E_shaft_kWh"] - m["E_loss_em_kWh"]
        assert gap == pytest.approx(friction, rel=1e-9)
        np.testing.assert_allclose(tr["P_em"], veh["P_em"], rtol=1e-12, atol=1e-6)
        # the other two balances still close
        scale = abs(m["E_em_kWh"]) + abs(m["E_ec_hp_kWh"]) + abs(m["E_ec_he_kWh"])
        _balance(m["E_t_hp_kWh"] + m["E_t_he_kWh"], m["E_em_kWh"] + m["E_loss_dc_kWh"],
                 scale, "bus")
        for b in ("hp", "he"):
            _balance(m[f"E_ec_{b}_kWh"], m[f"E_t_{b}_kWh"] + m[f"E_loss_{b}_kWh"], scale, b)


@pytest.mark.parametrize("path, name", [(SHORT, None), (STUDIES, "DownhillStudy"),
                                        (STUDIES, "StandstillStudy"), (STUDIES, "BrakeStudy")])
def test_a_run_keeps_the_demand_alone_and_every_outputs_integral(loaded, path, name):
    """A run's vehicle loop keeps the motor power per interval and the integrals of every
    output (the shaft power and the motor's loss are summed in the loop): the same bits as
    the per-interval arrays summed by numpy."""
    study = loaded(path, name)
    for batch in study.batches():
        lean = study.drive(batch.group, batch.cycle)
        full = study.drive(batch.group, batch.cycle, every_output=True)
        assert lean.P_shaft is None and lean.P_loss_em is None
        assert np.array_equal(lean.P_em, full.P_em)
        dt = np.asarray(full.dt, dtype=float)[:, None]
        for i, values in enumerate(full.per_step()):
            summed = (values * dt).sum(axis=0)
            assert np.array_equal(lean.integrals[i], summed)
            assert np.array_equal(np.signbit(lean.integrals[i]), np.signbit(summed))
            # a drive without the loop's integrals (built by hand) sums its arrays
            assert np.array_equal(replace(full, integrals=None).integral(i), summed)
