"""Whole design points against the independent reference (tests/reference/paper_reference.py).

Each design is simulated by the reference from the same cycle samples (its own vehicle
model, sizing, admissible interval and brute-force power split) and compared with the
product's point: feasibility, the failing constraint and step, and every §7 output.

Tolerances (observed differences in brackets, all from the brute force's finite resolution:
near the optimum the rate is flat, so the brute force's P_dc is off by a few W at some steps):
- J_E: 1e-9 relative [3e-11]; J_TCO: 1e-7 of its terms' magnitudes [4e-9];
- the energies that do not depend on the split (E_shaft, E_em, E_loss_em): 1e-12 relative;
- the split energies E_ec, E_t, E_loss per pack, E_loss_dc: 1e-6 of the electrochemical
  energy moved, |E_ec,hp| + |E_ec,he| [7e-8];
- ΔSoC and δ per pack: 1e-6 of the sum over both packs [2e-7];
- peak temperatures: 1e-6 of the larger temperature rise [2e-7].
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

import hessdsl
from hessdsl.results.store import efficiencies

STUDIES = Path(__file__).parent / "data" / "solve" / "studies.hess"
KWH = 3.6e6
NMC, LFP, LTO = "NMC_VTC4", "LFP_ANR26650M1B", "LTO32140"

PAIRS_GAMMAS = (0, 0.03, 0.04, 0.09, 0.16, 0.3, 0.77, 1)
HARSH_GAMMAS = (0, 0.04, 0.09, 0.16, 0.3, 0.5, 0.77, 1)
DOWNHILL_GAMMAS = (0.04, 0.09, 0.16, 0.2, 0.3)
CASES = ([("PairsStudy", hp, g) for hp in (NMC, LFP, LTO) for g in PAIRS_GAMMAS]
         + [("HarshStudy", hp, g) for hp in (NMC, LFP, LTO) for g in HARSH_GAMMAS]
         + [("DownhillStudy", hp, g) for hp in (NMC, LFP, LTO) for g in DOWNHILL_GAMMAS])

# what each study must find (checked against the reference below, fixed here so that a
# change that moved product and reference alike would still show)
EXPECTED_STEP_FAILURES = {
    ("HarshStudy", NMC, 0.16): 33, ("HarshStudy", NMC, 0.3): 118,
    ("HarshStudy", NMC, 0.5): 118, ("HarshStudy", LFP, 0.04): 33,
    ("HarshStudy", LFP, 0.09): 118, ("HarshStudy", LFP, 0.16): 118,
}


class _Runs:
    """Product runs and reference simulations, each computed once per module."""

    def __init__(self):
        self.studies = {}
        self.results = {}
        self.refs = {}

    def get(self, name):
        if name not in self.results:
            study = hessdsl.load(STUDIES, study_name=name)
            self.studies[name] = study
            self.results[name] = study.run()
        return self.studies[name], self.results[name]

    def reference(self, name, hp, gamma):
        if (name, hp, gamma) not in self.refs:
            self.refs[name, hp, gamma] = _reference(self.get(name)[0], hp, gamma)
        return self.refs[name, hp, gamma]


@pytest.fixture(scope="module")
def runs():
    return _Runs()


def _point(results, hp, gamma):
    pts = [p for p in results.points if p.pair == ("NCA_M35A", hp) and p.gamma == gamma]
    assert len(pts) == 1, (hp, gamma, [(p.pair, p.gamma) for p in results.points])
    return pts[0]


def _reference(study, hp, gamma):
    t = np.asarray(study.cycle.samples.t, dtype=float)
    v = np.asarray(study.cycle.samples.v, dtype=float)
    grade = np.asarray(study.cycle.samples.grade, dtype=float)
    if np.any(grade != 0):
        # the reference's simulate has no grade argument: run its steps with the grade
        return _reference_with_grade(hp, gamma, t, v, grade)
    return pr.simulate("NCA_M35A", hp, gamma, t, v)


def _reference_with_grade(hp, gamma, t, v, grade):
    """pr.simulate with the vehicle model called with a grade (the rest is unchanged)."""
    original = pr.vehicle_power

    def graded(t_, v_, m_cells_kg, grade_=None):
        return original(t_, v_, m_cells_kg, grade)

    pr.vehicle_power = graded
    try:
        return pr.simulate("NCA_M35A", hp, gamma, t, v)
    finally:
        pr.vehicle_power = original


def _numbers_kw(text):
    return [float(x) for x in re.findall(r"(-?\d+(?:\.\d+)?(?:e[+-]?\d+)?) kW", text)]


def _binding(design, r, k):
    """Which limit closes each side of the reference's empty P_dc interval at step k:
    ('hp'|'he', 'I'|'V'|'SoC'|'root') for the lower and for the upper end."""
    dt = float(np.diff(r["t"])[k])
    P_em = float(r["vehicle"]["P_em"][k])
    sides = {}
    for b in ("hp", "he"):
        c = pr.CELLS[design[b]]
        It, T = float(r["It_" + b][k]), float(r["T_" + b][k])
        voc, res = float(pr.ocv(c, It, T)), float(pr.resistance(c, It, T))
        hi = {"I": c["I_max"], "V": (voc - c["V_min"]) / res, "SoC": (c["Q"] - It) * 3600 / dt,
              "root": voc / (2 * res)}
        lo = {"I": c["I_min"], "V": (voc - c["V_max"]) / res, "SoC": -It * 3600 / dt}
        n = design["Ns_" + b] * design["Np_" + b]
        i_hi, i_lo = min(hi, key=hi.get), max(lo, key=lo.get)
        sides[b] = {"hi": (i_hi, n * (voc * hi[i_hi] - res * hi[i_hi] ** 2)),
                    "lo": (i_lo, n * (voc * lo[i_lo] - res * lo[i_lo] ** 2))}
    # P_dc >= max(P_em - P_hp,hi, g(P_he,lo)); P_dc <= min(P_em - P_hp,lo, g(P_he,hi))
    lower = max((P_em - sides["hp"]["hi"][1], ("hp", sides["hp"]["hi"][0])),
                (pr.p_dc_from_p_he(sides["he"]["lo"][1]), ("he", sides["he"]["lo"][0])))
    upper = min((P_em - sides["hp"]["lo"][1], ("hp", sides["hp"]["lo"][0])),
                (pr.p_dc_from_p_he(sides["he"]["hi"][1]), ("he", sides["he"]["hi"][0])))
    return lower, upper


def _close(a, b, tol, what):
    assert abs(a - b) <= tol, f"{what}: product {a!r}, reference {b!r} (|diff| {abs(a - b):.3g} " \
                              f"> {tol:.3g})"


@pytest.mark.parametrize(("name", "hp", "gamma"), CASES,
                         ids=[f"{n}-{hp[:3]}-{g}" for n, hp, g in CASES])
def test_point_matches_reference(runs, name, hp, gamma):
    study, results = runs.get(name)
    p = _point(results, hp, gamma)
    r = runs.reference(name, hp, gamma)
    d = r["design"]
    assert p.feasible == r["feasible"], (p.reason, r["reason"])
    # sizing is reported for every point, feasible or not
    for key in ("Np_hp", "Np_he"):
        assert p.metrics[key] == d[key], key
    assert p.metrics["mass_cells_kg"] == pytest.approx(d["mass"], rel=1e-12)

    if not r["feasible"]:
        assert p.reason, "an infeasible point must say why"
        assert p.metrics  # (metrics of infeasible points are nulled in the JSON export)
        if r["fail_step"] is None:  # the design (power) constraint
            assert "design constraint" in p.reason and "P_avail" in p.reason, p.reason
            avail_kw = _numbers_kw(p.reason)[0]
            assert avail_kw == pytest.approx(d["P_available"] / 1e3, rel=5e-4), p.reason
            assert not d["power_ok"]
            return
        k = r["fail_step"]
        assert EXPECTED_STEP_FAILURES.get((name, hp, gamma)) == k
        assert re.search(rf"\bstep {k}\b", p.reason), p.reason
        assert f"t = {r['fail_time']:g} s" in p.reason, p.reason
        (lo, (lo_pack, lo_kind)), (hi, (hi_pack, hi_kind)) = _binding(d, r, k)
        assert lo > hi
        names = {"I": "cell.I", "V": "cell.V", "SoC": "cell.SoC"}
        m_lo = re.search(r"([\w.]+) need P_dc >= (-?[\d.e+-]+) kW", p.reason)
        m_hi = re.search(r"([\w.]+) need P_dc <= (-?[\d.e+-]+) kW", p.reason)
        assert m_lo and m_hi, f"reason does not name both ends of the interval: {p.reason}"
        assert m_lo.group(1).endswith(f"{lo_pack}.{names[lo_kind]}"), (p.reason, lo_pack, lo_kind)
        assert m_hi.group(1).endswith(f"{hi_pack}.{names[hi_kind]}"), (p.reason, hi_pack, hi_kind)
        assert float(m_lo.group(2)) == pytest.approx(lo / 1e3, rel=5e-4), p.reason
        assert float(m_hi.group(2)) == pytest.approx(hi / 1e3, rel=5e-4), p.reason
        return

    assert p.reason is None
    assert (name, hp, gamma) not in EXPECTED_STEP_FAILURES
    m = p.metrics
    J_E = r["J_E_kWh"]
    assert m["J_E_kWh"] == pytest.approx(J_E, rel=1e-9)
    # J_TCO is a sum of large terms that cancel when J_E < 0 (downhill): relative to them
    tco_terms = (d["J_b_hp"] + d["J_b_he"] + abs(r["J_TCO"])
                 + 0.32 * abs(J_E) * 100000 / r["d_c_km"])
    _close(m["J_TCO_usd"], r["J_TCO"], 1e-7 * tco_terms, "J_TCO")
    for key in ("E_shaft", "E_em", "E_loss_em"):
        assert m[key + "_kWh"] == pytest.approx(r[key] / KWH, rel=1e-12), key
    # the split energies, relative to the energy moved (J_E nets charge against discharge)
    moved = (abs(r["E_ec_hp"]) + abs(r["E_ec_he"])) / KWH
    for key in ("E_ec_hp", "E_ec_he", "E_t_hp", "E_t_he", "E_loss_hp", "E_loss_he",
                "E_loss_dc"):
        _close(m[key + "_kWh"], r[key] / KWH, 1e-6 * moved, key)
    on = [b for b in ("hp", "he") if d["Np_" + b] > 0]
    soc_scale = sum(abs(r["dSoC_" + b]) for b in on)
    delta_scale = sum(abs(r["delta_" + b]) for b in on)
    rise = max(r["T_peak_" + b] - 298.15 for b in on)
    assert soc_scale > 0 and delta_scale > 0 and rise > 0
    for b in on:
        _close(m["dSoC_" + b], r["dSoC_" + b], 1e-6 * soc_scale, "dSoC_" + b)
        _close(m["delta_" + b], r["delta_" + b], 1e-6 * delta_scale, "delta_" + b)
        _close(m[f"T_peak_{b}_K"], r["T_peak_" + b], 1e-6 * rise, "T_peak_" + b)
    for b in ("hp", "he"):
        if b not in on:  # a pack that does not exist reports zeros
            for key in (f"E_ec_{b}_kWh", f"E_t_{b}_kWh", f"E_loss_{b}_kWh", f"dSoC_{b}",
                        f"delta_{b}", f"T_peak_{b}_K", f"Ns_{b}", f"Np_{b}"):
                assert m[key] == 0, key
    if "he" not in on:
        assert m["E_loss_dc_kWh"] == 0
    # Table IV efficiencies (§7) at this point; None where undefined: no he pack, or one
    # that never carried power (the reference then divides rounding noise, ~1e-23 J)
    eff = efficiencies(p)
    denominators = {"eff_hp": r["E_ec_hp"], "eff_he": r["E_ec_he"], "eff_dc": r["E_abs_he"],
                    "eff_em": r["E_em"]}
    for key, den in denominators.items():
        if math.isnan(r[key]):
            assert eff[key] is None, key
        elif abs(den) <= 1e-12 * KWH:
            assert eff[key] is None or math.isfinite(eff[key]), key
        else:
            assert eff[key] == pytest.approx(r[key], rel=1e-6), key


@pytest.mark.parametrize("name", ["PairsStudy", "HarshStudy", "DownhillStudy"])
def test_optimum_per_pair_matches_reference(runs, name):
    """γ* and J_E* per pair over the study's grid agree with the reference's."""
    study, results = runs.get(name)
    for pair in results.pairs():
        best = results.optimum(pair)
        ref = {}
        for p in results.points_of(pair):
            r = runs.reference(name, pair[1], p.gamma)
            if r["feasible"]:
                ref[p.gamma] = r["J_E_kWh"]
        assert ref, pair
        j_min = min(ref.values())
        assert best is not None
        assert best.metrics["J_E_kWh"] == pytest.approx(j_min, rel=1e-9)
        # the optimum is a reference argmin (ties: identical sizings, e.g. LFP 0.08/0.09)
        assert ref[best.gamma] <= j_min + 1e-9 * abs(j_min), (pair, best.gamma, ref)
        assert best.gamma == min(g for g, j in ref.items() if j <= j_min + 1e-9 * abs(j_min))


@pytest.mark.parametrize("name", ["PairsStudy", "HarshStudy"])
def test_the_compiled_vehicle_loop_is_the_reference_vehicle_at_every_step(runs, name):
    """The motor power, shaft power and motor loss the compiled vehicle loop computes
    (compile/vehicle_source) for every design and interval, against the reference's vehicle
    model with each design's cell mass (the grade of the harsh study included)."""
    study = runs.get(name)[0]
    samples = study.cycle.samples
    t, v = np.asarray(samples.t, dtype=float), np.asarray(samples.v, dtype=float)
    grade = np.asarray(samples.grade, dtype=float)
    checked = 0
    for batch in study.batches():
        group = batch.group
        drive = study.drive(group, batch.cycle, every_output=True)
        masses = np.broadcast_to(group.params[group.contract.mass[0]], (group.n,))
        for d in range(group.n):
            ref = pr.vehicle_power(t, v, float(masses[d]), grade)
            for ours, theirs in ((drive.P_em, "P_em"), (drive.P_shaft, "P_shaft"),
                                 (drive.P_loss_em, "P_loss_em")):
                np.testing.assert_allclose(ours[:, d], ref[theirs], rtol=1e-12, atol=1e-6,
                                           err_msg=f"{theirs} of design {d}")
            checked += 1
    assert checked == study.total_points
