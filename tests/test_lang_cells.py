"""The new stdlib cells against independent computations: the Thevenin cell's equations, the
supercapacitor's ratings from its datasheet figures and the supercap as the hp store of the
paper's topology (energy balances to 1e-6). User files in tests/data/lang/cells."""

# ruff: noqa: E741  (I is a current)

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lang_models import compiled, flatten, parameters

from hessdsl.model.elaborate import Elaborator
from hessdsl.model.library import Library, library_roots

REPO = Path(__file__).resolve().parents[1]
CELLS = REPO / "tests" / "data" / "lang" / "cells" / "cells.hess"


def test_the_thevenin_cell_is_rint_plus_one_rc_pair():
    flat = flatten(CELLS, "PulseCell")
    fn = compiled(flat, ["V", "der(V1)", "P_loss", "der(It)"])
    rng = np.random.default_rng(7)
    I, soc, v1 = rng.uniform(-5, 25, 50), rng.uniform(0, 1, 50), rng.uniform(-0.1, 0.3, 50)
    It = (1 - soc) * 2.5 * 3600
    V, dV1, P, dIt = fn(I=I, It=It, V1=v1, T=np.full(50, 298.15))
    voc = np.interp(soc, [0, 0.2, 0.5, 0.8, 1], [3.0, 3.5, 3.65, 3.9, 4.15])
    assert np.allclose(V, voc - 0.020 * I - v1, rtol=1e-13)
    assert np.allclose(dV1, I / 2000 - v1 / (0.015 * 2000), rtol=1e-13)
    assert np.allclose(P, 0.020 * I**2 + v1**2 / 0.015, rtol=1e-13)
    assert np.allclose(dIt, I, rtol=1e-15)


def test_the_supercap_ratings_follow_from_its_datasheet():
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", "SupercapCell")))
    p = parameters(flat)
    C, v_max = 3000.0, 2.7
    assert p["V_min"] == v_max / 2 and p["Q"] == pytest.approx(C * v_max / 2, rel=1e-15)
    window = C / 2 * (v_max**2 - (v_max / 2) ** 2)  # J between V_max/2 and V_max
    assert p["V_nom"] * p["Q"] == pytest.approx(window, rel=1e-15)
    assert C / 2 * v_max**2 / 3600 == pytest.approx(3.04, abs=0.005)  # the datasheet's 3.04 Wh
    assert window / (C / 2 * v_max**2) == pytest.approx(0.75)
    assert p["P_max"] == pytest.approx(5900 * 0.51) and p["I_max"] == 1900
    fn = compiled(flat, ["V", "SoC"])
    It = np.array([0.0, 2025.0, 4050.0])
    V, soc = fn(I=np.array([100.0, 0.0, -50.0]), It=It, T=np.full(3, 298.15))
    assert np.allclose(V, v_max - It / C - 0.29e-3 * np.array([100.0, 0.0, -50.0]), rtol=1e-14)
    assert np.allclose(soc, [1.0, 0.5, 0.0], atol=1e-15)


def test_supercaps_as_the_hp_store_balance_their_energy(run_cli, tmp_path):
    code, _, err = run_cli("run", CELLS, "--name", "SupercapShort", "--quiet", "--json",
                           tmp_path / "r.json")
    assert code == 0, err
    (pair,) = json.loads((tmp_path / "r.json").read_text())["pairs"]
    assert pair["hp"] == "SupercapCell" and pair["hp_chemistry"] == "EDLC"
    points = [p for p in pair["points"] if p["feasible"]]
    assert [p["gamma"] for p in points] == [0.005, 0.01]
    for p in points:
        assert p["Ns_hp"] == 149 and p["Np_hp"] >= 1  # ceil(400 V / 2.7 V)
        for b in ("hp", "he"):
            scale = max(abs(p[f"E_ec_{b}_kWh"]), abs(p[f"E_loss_{b}_kWh"]))
            assert abs(p[f"E_ec_{b}_kWh"] - p[f"E_t_{b}_kWh"] - p[f"E_loss_{b}_kWh"]) \
                <= 1e-6 * scale
        assert abs(p["E_t_hp_kWh"] + p["E_t_he_kWh"] - p["E_em_kWh"] - p["E_loss_dc_kWh"]) \
            <= 1e-6 * abs(p["E_em_kWh"])


def test_the_thevenin_cell_drives_the_paper_topology(run_cli, tmp_path):
    """PMP runs it (the RC voltage is one more state); so does the DP, which grids the held
    store's charge and carries the other states (the RC voltage too) along each path
    (solve/dp.py): its J_E is PMP's within the DP's grid error."""
    code, _, err = run_cli("run", CELLS, "--name", "TheveninShort", "--quiet", "--json",
                           tmp_path / "r.json")
    assert code == 0, err
    (pair,) = json.loads((tmp_path / "r.json").read_text())["pairs"]
    assert [p["feasible"] for p in pair["points"]] == [True, True]
    code, _, err = run_cli("run", CELLS, "--name", "TheveninShort", "--method", "dp", "--quiet",
                           "--json", tmp_path / "dp.json")
    assert code == 0, err
    (dp,) = json.loads((tmp_path / "dp.json").read_text())["pairs"]
    for p, q in zip(pair["points"], dp["points"], strict=True):
        assert q["J_E_kWh"] == pytest.approx(p["J_E_kWh"], rel=5e-3)
