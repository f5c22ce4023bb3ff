"""`hess run STUDY --json out.json`: the results-json contract, checked on the short study.

The contract (shared/spec/results-json.md), copied here: every key below must exist with
these names and units; numbers are JSON numbers, never NaN or Infinity (an unknown is null
with feasible false and a reason); a pack that does not exist reports zeros and Np = 0; the
optimum per pair has γ, J_E, J_TCO and the paper's Table IV efficiencies.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hessdsl

HERE = Path(__file__).parent
SHORT = HERE / "data" / "short_study.hess"
LOW_CSV = HERE.parent / "models" / "HESS" / "Cycles" / "data" / "wltc_low_3.csv"

TOP_KEYS = {"hessdsl_version": str, "study": str, "source": str, "objective": str,
            "cycle": dict, "pairs": list, "timing_s": dict}
CYCLE_KEYS = {"name": str, "repeat": int, "distance_km": (int, float),
              "duration_s": (int, float), "steps": int}
PAIR_KEYS = {"he": str, "hp": str, "he_chemistry": str, "hp_chemistry": str, "points": list}
METRICS = ("J_E_kWh", "J_TCO_usd", "E_ec_hp_kWh", "E_ec_he_kWh", "E_t_hp_kWh", "E_t_he_kWh",
           "E_shaft_kWh", "E_em_kWh", "E_loss_em_kWh", "E_loss_dc_kWh", "E_loss_hp_kWh",
           "E_loss_he_kWh", "mass_cells_kg", "Ns_hp", "Np_hp", "Ns_he", "Np_he", "dSoC_hp",
           "dSoC_he", "delta_hp", "delta_he", "T_peak_hp_K", "T_peak_he_K")
SIZING = ("mass_cells_kg", "Ns_hp", "Np_hp", "Ns_he", "Np_he")
OPTIMUM_KEYS = ("gamma", "J_E_kWh", "J_TCO_usd", "eff_hp", "eff_he", "eff_dc", "eff_em")
PACK_METRICS = ("E_ec_{b}_kWh", "E_t_{b}_kWh", "E_loss_{b}_kWh", "Ns_{b}", "Np_{b}",
                "dSoC_{b}", "delta_{b}", "T_peak_{b}_K")


def _reject_constant(name):
    raise ValueError(f"non-standard JSON constant {name}")


def strict_loads(text: str):
    return json.loads(text, parse_constant=_reject_constant)


def is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def hess_run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hessdsl.cli", "run", *map(str, args)],
                          capture_output=True, text=True, timeout=180, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": str(HERE.parent)})


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """Two independent runs of the CLI, each in its own process."""
    folder = tmp_path_factory.mktemp("json")
    texts = []
    for i in range(2):
        out = folder / f"out{i}.json"
        proc = hess_run(SHORT, "--json", out, "--quiet")
        assert proc.returncode == 0, proc.stderr
        texts.append(out.read_text(encoding="utf-8"))
    return texts


@pytest.fixture(scope="module")
def data(outputs):
    return strict_loads(outputs[0])


def test_strict_json_and_encoding(outputs):
    for text in outputs:
        strict_loads(text)
        assert "NaN" not in text and "Infinity" not in text
        text.encode("utf-8")


def test_top_level_keys_and_types(data):
    for key, typ in TOP_KEYS.items():
        assert isinstance(data[key], typ), key
    assert data["hessdsl_version"] == hessdsl.__version__
    assert data["study"] == "ShortStudy"
    assert data["source"].endswith("short_study.hess")
    assert data["objective"] == "energy"
    for key in ("parse", "compile", "solve", "total"):
        assert is_number(data["timing_s"][key]) and data["timing_s"][key] >= 0, key


def test_cycle_block(data):
    c = data["cycle"]
    for key, typ in CYCLE_KEYS.items():
        assert isinstance(c[key], typ) and not isinstance(c[key], bool), key
    assert c["name"] == "WLTC3bLow"
    assert c["repeat"] == 1
    assert c["steps"] == 589 and c["duration_s"] == 589
    # distance: the trapezoid rule over the samples, from the CSV read here independently
    rows = [ln.split(",") for ln in LOW_CSV.read_text(encoding="utf-8-sig").splitlines()[1:]
            if ln.strip()]
    t = np.array([float(r[0]) for r in rows])
    v = np.array([float(r[1]) for r in rows])
    assert c["distance_km"] == pytest.approx(float(np.sum(np.diff(t) * (v[1:] + v[:-1]) / 2))
                                             / 1e3, rel=1e-12)


def test_pairs_points_and_metrics(data):
    pairs = data["pairs"]
    assert [(p["he"], p["hp"]) for p in pairs] == [("NCA_M35A", "NMC_VTC4"),
                                                   ("NCA_M35A", "LTO32140")]
    assert [(p["he_chemistry"], p["hp_chemistry"]) for p in pairs] == [("NCA", "NMC"),
                                                                       ("NCA", "LTO")]
    for pair in pairs:
        for key, typ in PAIR_KEYS.items():
            assert isinstance(pair[key], typ), key
        assert "optimum" in pair
        assert [pt["gamma"] for pt in pair["points"]] == [0, 0.25, 0.5, 0.75, 1]
        for pt in pair["points"]:
            assert isinstance(pt["feasible"], bool)
            for key in ("gamma", "reason", *METRICS):
                assert key in pt, key
            if pt["feasible"]:
                assert pt["reason"] is None
                for key in METRICS:
                    assert is_number(pt[key]), (pt["gamma"], key, pt[key])
            else:
                assert isinstance(pt["reason"], str) and pt["reason"]
                for key in METRICS:
                    if key not in SIZING:  # the sizing is known even when infeasible
                        assert pt[key] is None, (pt["gamma"], key)
                    else:
                        assert pt[key] is None or is_number(pt[key]), key
            for key in ("Ns_hp", "Np_hp", "Ns_he", "Np_he"):
                if pt[key] is not None:
                    assert pt[key] == int(pt[key]) and pt[key] >= 0, key


def test_infeasible_point_at_gamma_zero(data):
    for pair in data["pairs"]:
        pt = pair["points"][0]
        assert pt["gamma"] == 0 and not pt["feasible"]
        assert "P_avail" in pt["reason"]
        assert pt["Np_hp"] == 0 and pt["Ns_hp"] == 0  # the hp pack does not exist
        assert pt["Np_he"] == 50 and pt["Ns_he"] == 96


def test_absent_he_pack_at_gamma_one_reports_zeros(data):
    for pair in data["pairs"]:
        pt = pair["points"][-1]
        assert pt["gamma"] == 1 and pt["feasible"], pt["reason"]
        for key in PACK_METRICS:
            assert pt[key.format(b="he")] == 0, key
        assert pt["E_loss_dc_kWh"] == 0
        assert pt["Np_hp"] > 0 and pt["Ns_hp"] > 0
        # the hp pack alone drives the bus
        assert pt["E_t_hp_kWh"] == pytest.approx(pt["E_em_kWh"], rel=1e-12)


def test_optimum_block(data):
    for pair in data["pairs"]:
        opt = pair["optimum"]
        assert isinstance(opt, dict)
        for key in OPTIMUM_KEYS:
            assert is_number(opt[key]), key
        feasible = [pt for pt in pair["points"] if pt["feasible"]]
        best = min(feasible, key=lambda pt: pt["J_E_kWh"])
        assert opt["gamma"] == best["gamma"] == 0.25
        assert opt["J_E_kWh"] == best["J_E_kWh"] and opt["J_TCO_usd"] == best["J_TCO_usd"]
        # Table IV (paper-study §7), from the optimum's own numbers
        assert opt["eff_hp"] == pytest.approx(best["E_t_hp_kWh"] / best["E_ec_hp_kWh"],
                                              rel=1e-12)
        assert opt["eff_he"] == pytest.approx(best["E_t_he_kWh"] / best["E_ec_he_kWh"],
                                              rel=1e-12)
        assert opt["eff_em"] == pytest.approx(best["E_shaft_kWh"] / best["E_em_kWh"],
                                              rel=1e-12)
        # constant η = 0.98: 0.98 delivering, 1 - 0.02/0.98 charging
        assert 1 - 0.02 / 0.98 - 1e-12 <= opt["eff_dc"] <= 0.98 + 1e-12
        for key in ("eff_hp", "eff_he", "eff_em"):
            assert 0 < opt[key] < 1, key


def test_json_numbers_are_the_api_numbers(data):
    """The writer neither rounds nor reorders: the JSON holds the Point's floats."""
    results = hessdsl.load(SHORT).run()
    by_key = {(p.pair[1], p.gamma): p for p in results.points}
    for pair in data["pairs"]:
        for pt in pair["points"]:
            p = by_key[pair["hp"], pt["gamma"]]
            assert pt["feasible"] == p.feasible
            if p.feasible:
                for key in METRICS:
                    assert pt[key] == pytest.approx(p.metrics[key], rel=1e-15, abs=0), key


def test_two_runs_give_identical_json_except_timing(outputs):
    a, b = (strict_loads(t) for t in outputs)
    assert a.pop("timing_s").keys() == b.pop("timing_s").keys()
    # which kernel solved the designs: none for those a run read back (solved before)
    for run in (a, b):
        points = sum(len(pair["points"]) for pair in run["pairs"])
        for use in run.pop("kernels"):
            assert use["kernel"] == "scalar" and 0 < use["design_runs"] <= points
            assert use["why"] == "fewer than 64 designs in a call"
    assert a == b
    # byte for byte, too, once timing is removed
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
