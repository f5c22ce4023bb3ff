"""Sizing (paper-study §5) on the paper's grid, against hand computations.

The study drives a 1-step cycle (0 → 0.1 m/s, P_em ≈ 0.3 kW) that every sized design can
drive, so feasibility is the design (power) constraint alone:
P_em,max = 239 kW ≤ η_dc·P_he,max + P_hp,max with P_b,max = N_s·N_p·power density·cell mass.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from reference import paper_reference as pr

import hessdsl

STUDIES = Path(__file__).parent / "data" / "solve" / "studies.hess"

# §4 table, typed again: V_max, V_nom (V), Q (Ah), cell mass (kg), power density (W/kg)
CELL = {
    "NCA_M35A": (4.2, 3.6, 3.5, 0.0485, 521.0),
    "NMC_VTC4": (4.2, 3.6, 2.1, 0.0437, 2467.0),
    "LFP_ANR26650M1B": (3.6, 3.3, 2.5, 0.0757, 5211.0),
    "LTO32140": (2.8, 2.3, 15.0, 0.448, 1150.0),
}
NS = {"NCA_M35A": 96, "NMC_VTC4": 96, "LFP_ANR26650M1B": 112, "LTO32140": 143}
FIRST_FEASIBLE = {"NMC_VTC4": 0.16, "LFP_ANR26650M1B": 0.04, "LTO32140": 0.09}


def ceil_exact(x: float) -> int:
    """§5: a ratio within 1e-9 of an integer counts as that integer."""
    n = round(x)
    return int(n) if abs(x - n) <= 1e-9 else math.ceil(x)


def hand(cell: str, share: float) -> dict:
    v_max, v_nom, q, mass, p_density = CELL[cell]
    ns = math.ceil(400.0 / v_max)
    np_ = ceil_exact(share * 60000.0 / (ns * v_nom * q))
    return {"Ns": ns, "Np": np_, "mass": ns * np_ * mass, "P_max": ns * np_ * p_density * mass,
            "E_Wh": ns * np_ * v_nom * q}


@pytest.fixture(scope="module")
def results():
    study = hessdsl.load(STUDIES, study_name="SizingStudy")
    assert study.cycle.intervals.n == 1
    return study.run()


def test_grid_is_the_papers(results):
    assert results.pairs() == [("NCA_M35A", hp) for hp in FIRST_FEASIBLE]
    for pair in results.pairs():
        gammas = [p.gamma for p in results.points_of(pair)]
        assert len(gammas) == 101
        for i, g in enumerate(gammas):
            assert g == pytest.approx(i / 100, abs=1e-12)


def test_series_counts():
    for cell, ns in NS.items():
        assert hand(cell, 0.5)["Ns"] == ns


def test_every_point_is_sized_by_hand(results):
    for p in results.points:
        he, hp = p.pair
        sizes = {"hp": hand(hp, p.gamma), "he": hand(he, 1.0 - p.gamma)}
        where = f"{p.pair} γ={p.gamma}"
        for b, s in sizes.items():
            assert p.metrics[f"Np_{b}"] == s["Np"], where
            # an absent pack (N_p = 0) reports N_s = 0 too
            assert p.metrics[f"Ns_{b}"] == (s["Ns"] if s["Np"] else 0), where
        mass = sizes["hp"]["mass"] + sizes["he"]["mass"]
        assert p.metrics["mass_cells_kg"] == pytest.approx(mass, rel=1e-12), where
        avail = 0.98 * sizes["he"]["P_max"] + sizes["hp"]["P_max"]
        assert p.extra["P_deliverable_kW"] == pytest.approx(avail / 1e3, rel=1e-12), where
        assert p.extra["E_hp_kWh"] == pytest.approx(sizes["hp"]["E_Wh"] / 1e3, rel=1e-12)
        assert p.extra["E_he_kWh"] == pytest.approx(sizes["he"]["E_Wh"] / 1e3, rel=1e-12)
        # and the independent reference agrees with the hand computation
        ref = pr.sizing(he, hp, p.gamma)
        assert (ref["Np_hp"], ref["Np_he"]) == (sizes["hp"]["Np"], sizes["he"]["Np"]), where
        # feasibility is the power constraint alone on this cycle
        ok = 239e3 <= avail
        assert p.feasible == ok, (where, p.reason)
        if ok:
            assert p.reason is None
        else:
            assert "design constraint" in p.reason and "P_avail" in p.reason, p.reason
            assert f"{avail / 1e3:.4g} kW" in p.reason, p.reason
            assert "239 kW" in p.reason, p.reason


def test_lfp_at_077_is_exactly_50_strings(results):
    # 0.77·60000/(112·3.3·2.5) is 50.000000000000014 in floating point: a plain ceil says 51
    assert 0.77 * 60000 / (112 * 3.3 * 2.5) > 50
    p = next(p for p in results.points
             if p.pair[1] == "LFP_ANR26650M1B" and abs(p.gamma - 0.77) < 1e-12)
    assert p.metrics["Np_hp"] == 50
    assert p.metrics["Np_he"] == math.ceil(0.23 * 60000 / (96 * 3.6 * 3.5)) == 12
    assert p.metrics["mass_cells_kg"] == pytest.approx(
        112 * 50 * 0.0757 + 96 * 12 * 0.0485, rel=1e-12)


def test_single_pack_ends(results):
    for pair in results.pairs():
        pts = results.points_of(pair)
        zero, one = pts[0], pts[-1]
        assert zero.gamma == 0 and one.gamma == 1
        # γ = 0: only the NCA he pack, 50 strings: 0.98·121.3 kW, too weak for 239 kW
        assert zero.metrics["Np_hp"] == 0 and zero.metrics["Ns_hp"] == 0
        assert zero.metrics["Np_he"] == math.ceil(60000 / (96 * 3.6 * 3.5)) == 50
        assert zero.metrics["mass_cells_kg"] == pytest.approx(96 * 50 * 0.0485, rel=1e-12)
        assert not zero.feasible and "P_avail" in zero.reason
        # γ = 1: only the hp pack, feasible for all three hp cells
        assert one.metrics["Np_he"] == 0 and one.metrics["Ns_he"] == 0
        h = hand(pair[1], 1.0)
        assert one.metrics["Np_hp"] == h["Np"] > 0
        assert one.metrics["mass_cells_kg"] == pytest.approx(h["mass"], rel=1e-12)
        assert one.feasible, one.reason
        for b in ("hp", "he"):
            absent = zero if b == "hp" else one
            for key in (f"dSoC_{b}", f"delta_{b}", f"T_peak_{b}_K", f"E_ec_{b}_kWh",
                        f"E_t_{b}_kWh", f"E_loss_{b}_kWh"):
                if absent.feasible:
                    assert absent.metrics[key] == 0, key


def test_feasible_ranges_start_at_the_power_threshold(results):
    for pair in results.pairs():
        pts = results.points_of(pair)
        feasible = [round(p.gamma, 2) for p in pts if p.feasible]
        first = FIRST_FEASIBLE[pair[1]]
        assert feasible[0] == first, pair
        # and everything above the threshold is feasible: a contiguous range up to 1
        assert feasible == [round(i / 100, 2) for i in range(round(first * 100), 101)], pair
        # cross-check with the reference's power constraint
        assert feasible == [round(g, 2) for g in pr.power_feasible_gammas(*pair)]
