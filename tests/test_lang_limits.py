"""Limits on the vehicle: the motor's P_max caps motoring (Vehicle.P_em(max = motor.P_max
"motor power limit")), a design whose cycle asks for more is infeasible with that reason
and the first step beyond it; a min/max the solver would not enforce is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from lang_models import motor_power

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "lang" / "limits"


def test_motoring_beyond_p_max_is_infeasible_at_the_first_step(run_cli, tmp_path):
    code, _, err = run_cli("run", DATA / "study.hess", "--quiet", "--json", tmp_path / "r.json")
    assert code == 0, err
    (pair,) = json.loads((tmp_path / "r.json").read_text())["pairs"]
    for point in pair["points"]:
        p_em = motor_power(REPO / "models/HESS/Cycles/data/us06.csv",
                           1380 + point["mass_cells_kg"], 60e3)
        k = int(np.argmax(p_em > 60e3))
        assert not point["feasible"]
        assert point["reason"].startswith(
            f"motor power limit: car.P_em = {p_em[k] / 1e3:.4g} kW > max 60 kW at step {k} "
            f"(t = {k} s) (")
        assert "Vehicle.hess:28:" in point["reason"]


def test_a_limit_the_solver_would_not_enforce_is_refused(run_cli):
    code, _, err = run_cli("check", DATA / "unenforced.hess")
    assert code == 1
    assert "unenforced.hess:4:41: error: the limit on 'car.tau_m' would not be enforced" in err
    assert "hint: the solver enforces min/max on parameters, on the variables of 'hess'" in err
