"""The TCO objective and the charge-sustaining variant (paper-study §6) at the design level.

- tco minimises J_TCO: at every design its J_TCO is at most the energy objective's, whose
  J_E is in turn at most the tco run's;
- energy_cs ends every hybrid design at its start SoC of the hp pack (|ΔSoC_hp| ≤ 1e-4) at a
  J_E no lower than the free (λ = 0) optimum, and the reference with the product's co-state
  λ reproduces the point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

import hessdsl

HERE = Path(__file__).parent
STUDIES = HERE / "data" / "solve" / "studies.hess"
SHORT = HERE / "data" / "short_study.hess"
CS_TOL = 1e-4


@pytest.fixture(scope="module")
def runs():
    out = {}
    for label, path, name in (("short", SHORT, None), ("pairs", STUDIES, "PairsStudy"),
                              ("harsh", STUDIES, "HarshStudy")):
        study = hessdsl.load(path, study_name=name)
        out[label] = {"study": study}
        for objective in ("energy", "tco", "energy_cs"):
            res = study.run(objective=objective)
            assert res.objective.name == objective
            out[label][objective] = res
    return out


def _by_design(results):
    return {(p.pair, p.gamma): p for p in results.points}


@pytest.mark.parametrize("label", ["short", "pairs", "harsh"])
def test_tco_objective_minimises_tco(runs, label):
    energy = _by_design(runs[label]["energy"])
    tco = _by_design(runs[label]["tco"])
    assert energy.keys() == tco.keys()
    compared = strictly = 0
    for key, pe in energy.items():
        pt = tco[key]
        assert pt.feasible == pe.feasible, (key, pt.reason, pe.reason)
        if not pe.feasible:
            continue
        compared += 1
        j_tco_e, j_tco_t = pe.metrics["J_TCO_usd"], pt.metrics["J_TCO_usd"]
        assert j_tco_t <= j_tco_e * (1 + 1e-9), (key, j_tco_t, j_tco_e)
        # the energy objective has the lower energy
        assert pe.metrics["J_E_kWh"] <= pt.metrics["J_E_kWh"] + 1e-9 * abs(pe.metrics["J_E_kWh"])
        strictly += j_tco_t < j_tco_e * (1 - 1e-6)
    assert compared >= 8
    assert strictly >= 2  # the ageing terms do change the split somewhere
    # the optimum per pair is ranked by J_TCO under the tco objective
    res = runs[label]["tco"]
    assert res.key_metric() == "J"  # the run's objective total: J_TCO here
    for pair in res.pairs():
        best = res.optimum(pair)
        assert best.metrics["J"] == best.metrics["J_TCO_usd"]
        assert best.metrics["J_TCO_usd"] == min(p.metrics["J_TCO_usd"]
                                                for p in res.points_of(pair) if p.feasible)


@pytest.mark.parametrize("label", ["short", "pairs", "harsh"])
def test_charge_sustaining_ends_at_the_start_soc(runs, label):
    free = _by_design(runs[label]["energy"])
    cs = _by_design(runs[label]["energy_cs"])
    assert free.keys() == cs.keys()
    hybrids = 0
    for key, p in cs.items():
        m = p.metrics
        both = m["Np_hp"] > 0 and m["Np_he"] > 0
        if not free[key].feasible:
            assert not p.feasible, key
            continue
        if m["Np_he"] == 0:
            # the hp pack alone cannot end where it started after driving
            assert not p.feasible, key
            assert "charge-sustaining" in p.reason, p.reason
            continue
        assert both
        assert p.feasible, (key, p.reason)
        hybrids += 1
        assert abs(m["dSoC_hp"]) <= CS_TOL, (key, m["dSoC_hp"])
        # the free run discharges the hp pack well beyond the tolerance
        assert free[key].metrics["dSoC_hp"] < -10 * CS_TOL, key
        # less freedom: no lower energy than λ = 0
        j_free = free[key].metrics["J_E_kWh"]
        assert m["J_E_kWh"] >= j_free - 1e-9 * abs(j_free), key
        assert "lam_V" in p.extra and np.isfinite(p.extra["lam_V"])
    assert hybrids >= 5


def test_charge_sustaining_point_is_the_reference_with_that_costate(runs):
    """The product's λ fed to the reference's brute force gives the same point."""
    study = runs["pairs"]["study"]
    t = np.asarray(study.cycle.samples.t, dtype=float)
    v = np.asarray(study.cycle.samples.v, dtype=float)
    chosen = [("NMC_VTC4", 0.16), ("LFP_ANR26650M1B", 0.3), ("LTO32140", 0.77)]
    for p in runs["pairs"]["energy_cs"].points:
        if (p.pair[1], p.gamma) not in chosen:
            continue
        chosen.remove((p.pair[1], p.gamma))
        lam = p.extra["lam_V"]
        assert lam > 0  # a penalty on discharging the hp pack
        r = pr.simulate(p.pair[0], p.pair[1], p.gamma, t, v, lam_hp=lam)
        assert r["feasible"]
        assert p.metrics["dSoC_hp"] == pytest.approx(r["dSoC_hp"], abs=1e-8)
        assert p.metrics["dSoC_he"] == pytest.approx(r["dSoC_he"], abs=1e-8)
        assert p.metrics["J_E_kWh"] == pytest.approx(r["J_E_kWh"], rel=1e-8)
    assert not chosen
