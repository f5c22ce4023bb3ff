"""The inner layer, step by step: the product's power split against a dense brute force.

For every step of short cycles the test replays the product's control sequence (its traced
P_dc) through the independent reference physics (tests/reference/paper_reference.py): the
states at each step's start (It, T per pack) follow from explicit Euler from SoC 0.9 and
298.15 K, and at that state the reference gives the admissible P_dc interval and the
brute-force minimum of the objective's rate. The product's choice must lie in the interval
and reach that minimum (to 1e-9 relative in rate); its traced states and currents must be
the ones the reference physics gives for its choice.
"""

# ruff: noqa: E741  (I is a current)

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

import hessdsl

STUDIES = Path(__file__).parent / "data" / "solve" / "studies.hess"
Q_CELL = {name: c["Q"] for name, c in pr.CELLS.items()}
RATE_RTOL = 1e-9
J_Q = 0.32 / 3.6e6  # USD/J


def _run(name: str, objective: str):
    study = hessdsl.load(STUDIES, study_name=name)
    results = study.run(objective=objective, keep_traces=True)
    return study, results


@pytest.fixture(scope="module")
def energy_runs():
    return {name: _run(name, "energy") for name in ("PairsStudy", "HarshStudy", "DownhillStudy")}


@pytest.fixture(scope="module")
def tco_runs():
    return {name: _run(name, "tco") for name in ("PairsStudy", "HarshStudy")}


def _design(point) -> dict:
    d = pr.sizing(point.pair[0], point.pair[1], point.gamma)
    # the product sized the same packs (checked in detail in test_solve_sizing.py)
    assert (point.metrics["Np_hp"], point.metrics["Np_he"]) == (d["Np_hp"], d["Np_he"])
    return d


def replay(design: dict, trace: dict, dts: np.ndarray, objective: str, every: int = 1):
    """Walk the product's controls through the reference physics.

    Yields one dict per step (every ``every``-th step) with the step-start states, the
    reference admissible interval, the product's control and both rates; checks the
    product's traced states and pack currents against the reference on every step."""
    exists = {b: design["Np_" + b] > 0 for b in ("hp", "he")}
    It = {b: 0.1 * Q_CELL[design[b]] for b in ("hp", "he")}  # SoC 0.9
    T = {b: 298.15 for b in ("hp", "he")}
    delta = {b: 0.0 for b in ("hp", "he")}
    for k, dt in enumerate(dts):
        P_em, u = float(trace["P_em"][k]), float(trace["P_dc"][k])
        state = (It["hp"], T["hp"], It["he"], T["he"])
        # the traced states are those at the start of interval k (the row's t)
        for b in ("hp", "he"):
            if exists[b]:
                soc = 1.0 - It[b] / Q_CELL[design[b]]
                assert abs(trace["SoC_" + b][k] - soc) <= 1e-12, (b, k, "SoC")
                assert abs(trace["T_" + b][k] - T[b]) <= 1e-9, (b, k, "T")
                assert abs(trace["delta_" + b][k] - delta[b]) <= 1e-9 * delta[b] + 1e-18, \
                    (b, k, "delta")
        lo, hi, why = pr.admissible_interval(design, *state, P_em, dt)
        assert why is None, f"step {k}: the reference finds no admissible P_dc: {why}"
        s = pr.split_currents(design, *state, P_em, u)
        for b in ("hp", "he"):
            I_ref = float(s["I_" + b])
            assert abs(trace["I_" + b][k] - I_ref) <= 1e-9 * abs(I_ref) + 1e-9, (b, k, "I")
        if k % every == 0:
            def rate(x, _state=state, _P=P_em):
                return pr.objective_rate(design, *_state, _P, x, objective)

            best = pr.choose_p_dc(rate, lo, hi)
            yield {"k": k, "P_em": P_em, "u": u, "lo": lo, "hi": hi, "best": best,
                   "rate_u": float(rate(np.array(u))), "rate_best": float(rate(np.array(best))),
                   "ok": bool(pr.constraints_ok(design, *state, P_em, np.array(u), dt,
                                                tol=1e-6))}
        # explicit Euler with the step-start states (reference physics, product's control)
        for b in ("hp", "he"):
            if not exists[b]:
                continue
            c, Ic = pr.CELLS[design[b]], float(s["Ic_" + b])
            T_new = T[b] + dt * float(pr.dT_dt(c, It[b], T[b], Ic))
            delta[b] += dt * float(pr.ddelta_dt(c, Ic))
            It[b] += Ic * dt / 3600.0
            T[b] = T_new


def _check_steps(study, results, objective, every, select):
    dts = np.diff(np.asarray(study.cycle.samples.t, dtype=float))
    stats = {"steps": 0, "interior": 0, "at_bound": 0, "designs": 0, "worst": 0.0}
    for p in results.points:
        if not p.feasible or not select(p):
            continue
        stats["designs"] += 1
        d = _design(p)
        for st in replay(d, results.trace(p), dts, objective, every):
            # relative to the rate, or to the motor power's rate where that is ~0 (standstill)
            floor = max(abs(st["P_em"]), 1.0) * (1.0 if objective == "energy" else J_Q)
            scale = max(abs(st["rate_best"]), floor)
            tol_x = 1e-9 * (1.0 + abs(st["P_em"]))
            where = f"{p.pair} γ={p.gamma} step {st['k']}"
            assert st["lo"] - tol_x <= st["u"] <= st["hi"] + tol_x, \
                f"{where}: P_dc = {st['u']!r} outside the admissible [{st['lo']!r}, {st['hi']!r}]"
            assert st["ok"], f"{where}: P_dc = {st['u']!r} violates a limit of §6"
            excess = (st["rate_u"] - st["rate_best"]) / scale
            assert excess <= RATE_RTOL, (
                f"{where}: rate at the product's P_dc = {st['u']!r} is {st['rate_u']!r}, the "
                f"brute force reaches {st['rate_best']!r} at {st['best']!r}")
            stats["worst"] = max(stats["worst"], excess)
            stats["steps"] += 1
            if st["hi"] - st["lo"] > tol_x:
                if min(st["u"] - st["lo"], st["hi"] - st["u"]) <= tol_x:
                    stats["at_bound"] += 1
                elif st["u"] != 0.0:
                    stats["interior"] += 1
    return stats


def _pick(*designs):
    """A selection of (hp model prefix, γ) pairs."""
    return lambda p: any(p.pair[1].startswith(hp) and p.gamma == g for hp, g in designs)


def test_energy_split_is_the_brute_force_minimum_at_every_step(energy_runs):
    """WLTC low, first 300 s: hybrids at and above the power thresholds, and a lone hp pack."""
    study, results = energy_runs["PairsStudy"]
    stats = _check_steps(study, results, "energy", 1,
                         _pick(("NMC", 0.16), ("NMC", 0.3), ("LFP", 0.04), ("LFP", 0.16),
                               ("LTO", 0.09), ("LTO", 0.3), ("NMC", 1.0)))
    assert stats["designs"] == 7
    assert stats["steps"] == 7 * 300
    # the test must see the stationary point (both packs loaded, kink and bounds inactive)
    assert stats["interior"] >= 200


def test_energy_split_under_hard_accelerations(energy_runs):
    """US06 at double speed (0.5 s steps): large powers both ways."""
    study, results = energy_runs["HarshStudy"]
    stats = _check_steps(study, results, "energy", 1,
                         _pick(("NMC", 0.77), ("LFP", 0.3), ("LTO", 0.09), ("LTO", 0.5)))
    assert stats["designs"] == 4
    assert stats["steps"] == 4 * 180
    assert stats["interior"] >= 300


def test_energy_split_with_a_binding_current_limit(energy_runs):
    """Downhill: the small hp packs sit at their charge-current limit for tens of steps."""
    study, results = energy_runs["DownhillStudy"]
    stats = _check_steps(study, results, "energy", 1, lambda p: True)
    assert stats["designs"] == 12  # NMC from 0.16, LFP from 0.04, LTO from 0.09
    assert stats["steps"] == 12 * 90
    assert stats["at_bound"] >= 100
    assert stats["interior"] >= 200


def test_tco_split_minimises_the_tco_rate(tco_runs):
    """TCO objective (§6): J_b·dδ/dt per pack + J_Q·energy rate, on every 2nd step."""
    study, results = tco_runs["PairsStudy"]
    stats = _check_steps(study, results, "tco", 2,
                         _pick(("NMC", 0.16), ("NMC", 0.3), ("LFP", 0.04), ("LTO", 0.09)))
    assert stats["designs"] == 4
    # NMC as hp pack: its wear makes the TCO optimum an interior point on many steps
    assert stats["interior"] >= 80
    study, results = tco_runs["HarshStudy"]
    stats = _check_steps(study, results, "tco", 2, _pick(("NMC", 0.77), ("LTO", 0.09)))
    assert stats["designs"] == 2


def test_tco_and_energy_splits_differ(energy_runs, tco_runs):
    """The ageing terms move the split: the TCO run is not the energy run relabelled."""
    _, energy = energy_runs["PairsStudy"]
    _, tco = tco_runs["PairsStudy"]
    pe = next(p for p in energy.points if p.pair[1] == "NMC_VTC4" and p.gamma == 0.16)
    pt = next(p for p in tco.points if p.pair[1] == "NMC_VTC4" and p.gamma == 0.16)
    diff = np.abs(energy.trace(pe)["P_dc"] - tco.trace(pt)["P_dc"])
    assert np.count_nonzero(diff > 1.0) >= 50  # W
    assert pt.metrics["J_E_kWh"] > pe.metrics["J_E_kWh"]


def test_traces_shape_and_time_axis(energy_runs):
    study, results = energy_runs["PairsStudy"]
    t = np.asarray(study.cycle.samples.t, dtype=float)
    for p in results.points:
        np.testing.assert_array_equal(results.time_of(p), t[:-1])
        tr = results.trace(p)
        for name in ("P_em", "P_dc", "P_hp", "P_he", "I_hp", "I_he", "V_hp", "V_he",
                     "SoC_hp", "SoC_he", "T_hp", "T_he", "delta_hp", "delta_he", "v"):
            assert tr[name].shape == (300,), name
        if p.feasible:
            # P_hp = P_em - P_dc; P_he from the converter's sign rule (§6)
            np.testing.assert_allclose(tr["P_hp"], tr["P_em"] - tr["P_dc"], rtol=0,
                                       atol=1e-9 * (1 + np.abs(tr["P_em"]).max()))
            if p.metrics["Np_he"] > 0:
                np.testing.assert_allclose(tr["P_he"], pr.p_he_from_p_dc(tr["P_dc"]),
                                           rtol=1e-12, atol=1e-9)
        for b in ("hp", "he"):  # a pack that does not exist: no power, no current, no state
            exists = p.metrics[f"Np_{b}"] > 0
            assert np.isfinite(tr[f"P_{b}"]).all() and np.isfinite(tr[f"I_{b}"]).all()
            for name in (f"V_{b}", f"SoC_{b}", f"T_{b}", f"delta_{b}"):
                assert (np.isfinite(tr[name]).all() if exists else np.isnan(tr[name]).all()), \
                    (p.pair, p.gamma, name)
            if not exists:
                assert not tr[f"P_{b}"].any() and not tr[f"I_{b}"].any()
