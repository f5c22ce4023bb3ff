"""Tests of the independent reference implementation (tests/reference).

They check the reference against closed forms worked out by hand, so that it
can in turn be trusted to cross-check the product.  No hessdsl import here.
"""

# ruff: noqa: E741  (I is a current)

import math
from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

CYCLE = Path(__file__).resolve().parents[1] / "models/HESS/Cycles/data/wltc_3b.csv"
NCA, NMC, LFP, LTO = "NCA_M35A", "NMC_VTC4", "LFP_ANR26650M1B", "LTO32140"


# ---------------------------------------------------------------- cells ----


def test_ocv_hand_values_nca():
    # It = 0, T_ref: V0 + K*m*Q/(m*Q) + A*exp(0) = V0 + K + A
    assert pr.ocv(NCA, 0.0, 298.15) == pytest.approx(3.7111 - 0.03386 + 0.5227, abs=1e-12)
    # It = Q/2 = 1.75 Ah, T_ref
    hand = 3.7111 - 0.03386 * (1.05 * 3.5) / (1.05 * 3.5 - 1.75) + 0.5227 * math.exp(-2.8571 * 1.75)
    assert pr.ocv(NCA, 1.75, 298.15) == pytest.approx(hand, abs=1e-12)
    # It = 1 Ah, T = 308.15 K (10 K above T_ref)
    V0 = 3.7111 + 1e-4 * 10.0
    K = -0.03386 * math.exp(1000.0 * (1 / 308.15 - 1 / 298.15))
    Q = 3.5 * (1 + 5e-4 * 10.0)
    hand = V0 + K * 1.05 * Q / (1.05 * Q - 1.0) + 0.5227 * math.exp(-2.8571 * 1.0)
    assert pr.ocv(NCA, 1.0, 308.15) == pytest.approx(hand, abs=1e-12)
    # vectorised
    got = pr.ocv(NCA, np.array([0.0, 1.75]), 298.15)
    assert got.shape == (2,)


def test_resistance_voltage_thermal_hand_values():
    # SoC = 0.5 at T_ref: R25*(1 + 0.5*0.25)
    assert pr.resistance(NCA, 1.75, 298.15) == pytest.approx(0.040 * 1.125, abs=1e-15)
    r = 0.040 * 1.125 * math.exp(2000.0 * (1 / 308.15 - 1 / 298.15))
    assert pr.resistance(NCA, 1.75, 308.15) == pytest.approx(r, rel=1e-13)
    # full cell: R = R25
    assert pr.resistance(LTO, 0.0, 298.15) == pytest.approx(0.0015, abs=1e-15)
    # V = Voc - R I
    v = pr.terminal_voltage(NCA, 1.75, 298.15, 5.0)
    assert v == pytest.approx(pr.ocv(NCA, 1.75, 298.15) - 0.045 * 5.0, abs=1e-12)
    # dT/dt at T_amb is R I^2/(m c_p); at rest it is -kappa (T-T_amb)/(m c_p)
    hand = 0.045 * 25 / (0.0485 * 1000)
    assert pr.dT_dt(NCA, 1.75, 298.15, 5.0) == pytest.approx(hand, rel=1e-12)
    assert pr.dT_dt(NMC, 0.0, 308.15, 0.0) == pytest.approx(-0.05 * 10 / (0.0437 * 1000), rel=1e-12)
    assert pr.dIt_dt(3.6) == pytest.approx(0.001)


def test_derived_cell_limits_match_table():
    table = {NCA: 7.02, NMC: 29.95, LFP: 119.5, LTO: 224.0}
    for name, imax in table.items():
        assert pr.CELLS[name]["I_max"] == pytest.approx(imax, abs=0.05)


def test_ageing_law_1c_reaches_eol_after_2n_full_equivalent_cycles():
    for name in (NCA, NMC, LFP, LTO):
        c = pr.CELLS[name]
        rate = pr.ddelta_dt(name, c["Q"])  # 1C
        # at 1C, 2*N*Q Ah take 2*N hours and must give delta = 1
        assert rate * 2 * c["N_cycles"] * 3600.0 == pytest.approx(1.0, rel=1e-12)
        assert pr.ddelta_dt(name, -c["Q"]) == pytest.approx(rate, rel=1e-15)
        assert pr.ddelta_dt(name, 0.0) == 0.0
    # hand value for NCA at 7 A
    a = 0.2 / (2 * 400 * math.exp(0.1))
    hand = a * math.exp(0.1 / 3.5 * 7.0) * 7.0 / (0.2 * 3.5 * 3600)
    assert pr.ddelta_dt(NCA, 7.0) == pytest.approx(hand, rel=1e-13)


def test_current_from_power_round_trip():
    rng = np.random.default_rng(1)
    Voc = rng.uniform(300, 420, 1000)
    R = rng.uniform(0.01, 1.0, 1000)
    Pmax = Voc**2 / (4 * R)
    P = rng.uniform(-1, 1, 1000) * Pmax
    I = pr.current_from_power(Voc, R, P)
    assert np.allclose((Voc - R * I) * I, P, rtol=1e-12, atol=1e-6)
    # the smaller root, as in the spec's formula
    assert np.allclose(I, (Voc - np.sqrt(Voc**2 - 4 * R * P)) / (2 * R), rtol=1e-9, atol=1e-9)
    assert pr.current_from_power(400.0, 0.1, 0.0) == 0.0
    assert np.isnan(pr.current_from_power(400.0, 0.1, 400.0**2 / 0.4 * 1.0001))


# ------------------------------------------------------ cycle, vehicle ----


def test_read_cycle_bom_crlf(tmp_path):
    p = tmp_path / "c.csv"
    p.write_bytes(b"\xef\xbb\xbfcycSecs,cycMps,cycGrade,cycRoadType\r\n0,0,0,0\r\n1,1.5,0,0\r\n")
    t, v = pr.read_cycle(p)
    assert list(t) == [0.0, 1.0] and list(v) == [0.0, 1.5]


def test_cycle_repeat_and_distance():
    t, v = pr.read_cycle(CYCLE)
    assert len(t) == 1801 and t[-1] == 1800.0
    t5, v5 = pr.repeat_cycle(t, v, 5)
    assert len(t5) == 9001 and t5[-1] == 9000.0
    assert np.all(np.diff(t5) == 1.0)
    d_km = np.sum(0.5 * (v5[:-1] + v5[1:]) * np.diff(t5)) / 1000
    assert d_km == pytest.approx(116.3, abs=0.1)


def test_vehicle_power_hand_interval():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([0.0, 0.0, 10.0, 12.0])
    r = pr.vehicle_power(t, v, 300.0)
    m = 1680.0
    assert r["P_em"][0] == 0.0 and r["P_shaft"][0] == 0.0 and r["P_loss_em"][0] == 0.0
    # interval 2: v_mean = 11, a = 2
    F = m * 2 + 0.5 * 1.2 * 0.23 * 2.22 * 121 + 0.009 * m * 9.81
    tau = F * 0.334 / (9 * 0.97)
    w = 11 / 0.334 * 9
    loss = 0.05 * tau**2 + 0.2 * w + 1e-6 * w**3 + 300
    assert r["F"][2] == pytest.approx(F, rel=1e-14)
    assert r["P_shaft"][2] == pytest.approx(tau * w, rel=1e-14)
    assert r["P_em"][2] == pytest.approx(tau * w + loss, rel=1e-14)
    # braking: tau_m = tau_w * eta / gear, clipped at -239 kW
    r = pr.vehicle_power(np.array([0.0, 1.0]), np.array([30.0, 0.0]), 0.0)
    F = 1380 * -30 + 0.5 * 1.2 * 0.23 * 2.22 * 225 + 0.009 * 1380 * 9.81
    tau = F * 0.334 * 0.97 / 9
    assert r["tau_m"][0] == pytest.approx(tau, rel=1e-14)
    w = 15 / 0.334 * 9
    unclipped = tau * w + 0.05 * tau**2 + 0.2 * w + 1e-6 * w**3 + 300
    assert unclipped < -239e3
    assert r["P_em"][0] == -239e3
    assert r["P_shaft"][0] == pytest.approx(tau * w, rel=1e-14)


# ---------------------------------------------------------------- sizing ---


def test_sizing_hand_values():
    d = pr.sizing(NCA, NMC, 0.6)
    assert (d["Ns_he"], d["Ns_hp"]) == (96, 96)  # ceil(400/4.2)
    assert d["Np_hp"] == math.ceil(36000 / (96 * 3.6 * 2.1)) == 50
    assert d["Np_he"] == math.ceil(24000 / (96 * 3.6 * 3.5)) == 20
    assert d["mass"] == pytest.approx(96 * 50 * 0.0437 + 96 * 20 * 0.0485)
    assert d["P_max_hp"] == pytest.approx(96 * 50 * 2467 * 0.0437)
    assert d["power_ok"]
    assert pr.sizing(NCA, LFP, 0.5)["Ns_hp"] == 112  # ceil(400/3.6)
    assert pr.sizing(NCA, LTO, 0.5)["Ns_hp"] == 143  # ceil(400/2.8)
    assert pr.sizing(NCA, LFP, 0.77)["Np_hp"] == 50  # 46200/924, integer
    g0 = pr.sizing(NCA, NMC, 0.0)
    assert g0["Np_hp"] == 0 and not g0["power_ok"] and "power" in g0["power_reason"]
    assert pr.sizing(NCA, NMC, 1.0)["Np_he"] == 0
    # power-constraint boundary for NCA-NMC by hand: 0.15 fails, 0.16 passes
    for g, ok in ((0.15, False), (0.16, True)):
        nhp = math.ceil(g * 60000 / (96 * 3.6 * 2.1))
        nhe = math.ceil((1 - g) * 60000 / (96 * 3.6 * 3.5))
        avail = 0.98 * 96 * nhe * 521 * 0.0485 + 96 * nhp * 2467 * 0.0437
        assert (239e3 <= avail) is ok
        assert pr.sizing(NCA, NMC, g)["power_ok"] is ok


# ------------------------------------------------ admissible interval ------


def _states(rng, n):
    """Random step-start states (It as a fraction of Q), P_em and dt; a third
    of the It fractions are pushed to nearly full / nearly empty cells so that
    the SoC limits bind."""
    for _ in range(n):
        f_hp, f_he = rng.uniform(0, 1, 2)
        if rng.uniform() < 0.33:
            f_hp = rng.choice([1e-6, 1e-3, 1 - 1e-3, 1 - 1e-6])
        if rng.uniform() < 0.33:
            f_he = rng.choice([1e-6, 1e-3, 1 - 1e-3, 1 - 1e-6])
        yield (
            f_hp,
            rng.uniform(280, 320),
            f_he,
            rng.uniform(280, 320),
            rng.uniform(-250e3, 250e3),
            rng.choice([0.1, 1.0, 10.0]),
        )


@pytest.mark.parametrize(
    "pair,gamma",
    [
        ((NCA, NMC), 0.6),
        ((NCA, LFP), 0.2),
        ((NCA, LTO), 0.09),
        ((NCA, NMC), 1.0),
        ((NCA, NMC), 0.0),
    ],
)
def test_closed_form_interval_matches_direct_constraint_check(pair, gamma):
    d = pr.sizing(*pair, gamma)
    rng = np.random.default_rng(7)
    n_nonempty = 0
    Q_hp, Q_he = pr.CELLS[d["hp"]]["Q"], pr.CELLS[d["he"]]["Q"]
    for f_hp, T_hp, f_he, T_he, P_em, dt in _states(rng, 150):
        It_hp, It_he = f_hp * Q_hp, f_he * Q_he
        lo, hi, why = pr.admissible_interval(d, It_hp, T_hp, It_he, T_he, P_em, dt)
        if why is not None:
            cand = np.linspace(-400e3, 400e3, 2001)
            assert not pr.constraints_ok(d, It_hp, T_hp, It_he, T_he, P_em, cand, dt).any()
            continue
        n_nonempty += 1
        ends = np.array([lo, hi])
        assert pr.constraints_ok(d, It_hp, T_hp, It_he, T_he, P_em, ends, dt, tol=1e-7).all()
        w = max(hi - lo, 1e3)
        cand = rng.uniform(lo - w, hi + w, 2000)
        margin = 1e-6 * max(1.0, abs(lo), abs(hi))
        cand = cand[(np.abs(cand - lo) > margin) & (np.abs(cand - hi) > margin)]
        inside = (cand >= lo) & (cand <= hi)
        ok = pr.constraints_ok(d, It_hp, T_hp, It_he, T_he, P_em, cand, dt)
        assert np.array_equal(inside, ok)
    assert n_nonempty > 10


# --------------------------------------------- simulated short cycle -------


@pytest.fixture(scope="module")
def short_cycle():
    t, v = pr.read_cycle(CYCLE)
    keep = t <= 300.0
    return t[keep], v[keep]


@pytest.fixture(scope="module")
def run_energy(short_cycle):
    return pr.simulate(NCA, NMC, 0.6, *short_cycle, objective="energy")


@pytest.fixture(scope="module")
def run_tco(short_cycle):
    return pr.simulate(NCA, LTO, 0.2, *short_cycle, objective="tco")


def _check_balances(r):
    assert r["feasible"], r["reason"]
    assert r["n_steps_done"] == len(r["vehicle"]["dt"])
    for key in ("hp", "he"):
        e_ec, e_t, e_l = r["E_ec_" + key], r["E_t_" + key], r["E_loss_" + key]
        assert e_ec == pytest.approx(e_t + e_l, rel=1e-9, abs=1e-6)
    assert r["E_t_hp"] + r["E_t_he"] == pytest.approx(r["E_em"] + r["E_loss_dc"], rel=1e-9)
    assert r["E_em"] == pytest.approx(r["E_shaft"] + r["E_loss_em"], rel=1e-12)
    assert r["J_E_kWh"] * 3.6e6 == pytest.approx(r["E_ec_hp"] + r["E_ec_he"], rel=1e-12)
    # per step: P_hp + P_dc = P_em
    assert np.allclose(r["P_hp"] + r["P_dc"], r["P_em"], rtol=0, atol=1e-6)


def test_energy_balances_close(run_energy, run_tco):
    _check_balances(run_energy)
    _check_balances(run_tco)
    r = run_energy
    assert r["E_loss_dc"] >= 0 and r["E_loss_hp"] > 0
    # charge bookkeeping: It_final - It_0 = sum(Ic dt)/3600
    for key in ("hp", "he"):
        dIt = r["It_" + key][-1] - r["It_" + key][0]
        assert dIt == pytest.approx(np.sum(r["Ic_" + key] * r["vehicle"]["dt"]) / 3600, rel=1e-9)
        Q = pr.CELLS[r["design"][key]]["Q"]
        assert r["dSoC_" + key] == pytest.approx(-dIt / Q, rel=1e-12)


def test_chosen_p_dc_inside_admissible_interval(run_energy, run_tco):
    for r in (run_energy, run_tco):
        lo, hi, p = r["P_dc_lo"], r["P_dc_hi"], r["P_dc"]
        assert np.all(np.isfinite(p))
        assert np.all((p >= lo) & (p <= hi))
        d = r["design"]
        for k in range(len(p)):
            ok = pr.constraints_ok(
                d,
                r["It_hp"][k],
                r["T_hp"][k],
                r["It_he"][k],
                r["T_he"][k],
                r["P_em"][k],
                p[k],
                r["vehicle"]["dt"][k],
                tol=1e-7,
            )
            assert ok, k


@pytest.mark.parametrize("which", ["energy", "tco"])
def test_brute_force_not_beaten_by_random_candidates(which, run_energy, run_tco):
    r = run_energy if which == "energy" else run_tco
    d = r["design"]
    P_em = r["P_em"]
    steps = {
        int(np.argmax(P_em)),
        int(np.argmin(P_em)),
        int(np.argmin(np.abs(P_em))),
        50,
        120,
        200,
        299,
    }
    rng = np.random.default_rng(3)
    for k in sorted(steps):
        args = (r["It_hp"][k], r["T_hp"][k], r["It_he"][k], r["T_he"][k], P_em[k])
        lo, hi = r["P_dc_lo"][k], r["P_dc_hi"][k]
        cand = rng.uniform(lo, hi, 10000)
        f_rand = pr.objective_rate(d, *args, cand, which)
        f_best = float(pr.objective_rate(d, *args, np.array(r["P_dc"][k]), which))
        assert f_best == pytest.approx(r["rate"][k], rel=1e-14)
        assert f_best <= np.min(f_rand) + 1e-12 * abs(f_best) + 1e-15, k


def test_energy_rate_equals_terminal_power_plus_losses(run_energy):
    # Voc*I = P + R*I^2 for each pack, so rate = P_em + (P_he - P_dc) + losses
    r = run_energy
    losses = r["R_hp"] * r["I_hp"] ** 2 + r["R_he"] * r["I_he"] ** 2
    expect = r["P_em"] + (r["P_he"] - r["P_dc"]) + losses
    assert np.allclose(r["rate"], expect, rtol=1e-9, atol=1e-6)


def test_special_cases_gamma_0_and_1(short_cycle):
    r0 = pr.simulate(NCA, NMC, 0.0, *short_cycle)
    assert not r0["feasible"] and "power constraint" in r0["reason"]
    r1 = pr.simulate(NCA, NMC, 1.0, *short_cycle)
    assert r1["feasible"] and r1["Np_he"] == 0
    assert np.all(r1["P_dc"] == 0.0) and np.all(r1["I_he"] == 0.0)
    assert r1["E_ec_he"] == 0.0 and r1["delta_he"] == 0.0
    _check_balances(r1)
    # hp alone: its terminal energy is the motor energy
    assert r1["E_t_hp"] == pytest.approx(r1["E_em"], rel=1e-9)


def test_empty_admissible_set_reports_step_and_time(short_cycle):
    # hp pack alone (gamma = 1), nearly empty, asked for 50 kW: no admissible P_dc
    d = pr.sizing(NCA, NMC, 1.0)
    It = pr.CELLS[NMC]["Q"] * (1 - 1e-7)
    lo, hi, why = pr.admissible_interval(d, It, 298.15, 0.0, 298.15, 50e3, 1.0)
    assert why is not None and math.isnan(lo)
    # a design that meets the power constraint but meets a step it cannot serve
    t = np.arange(0.0, 4.0)
    v = np.array([0.0, 30.0, 0.0, 0.0])  # impossible acceleration
    r = pr.simulate(NCA, NMC, 0.2, t, v)
    assert not r["feasible"]
    assert r["fail_step"] == 0 and r["fail_time"] == 0.0 and "step 0" in r["reason"]
