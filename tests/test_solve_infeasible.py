"""Studies no design can drive, and other bad inputs: reported, never a crash.

steep_study.hess accelerates from 5 to 35 m/s in one second (1.2-1.7 MW at the motor): the
small γ fail the power constraint, every other γ — the single hp pack at γ = 1 included —
fails at step 2, where the motor would draw more than its P_max (and the packs' current
limits could not deliver that power either).
"""

# ruff: noqa: E741  (I is a current)

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from reference import paper_reference as pr

import hessdsl
from hessdsl.diagnostics import HessError
from hessdsl.results import export

HERE = Path(__file__).parent
SOLVE = HERE / "data" / "solve"
STEEP = SOLVE / "steep_study.hess"
STUDIES = SOLVE / "studies.hess"
FAIL_STEP = 2


@pytest.fixture(scope="module")
def steep():
    study = hessdsl.load(STEEP)
    return study, study.run(keep_traces=True)


def test_reference_agrees_the_cycle_is_impossible(steep):
    study, _ = steep
    t = np.asarray(study.cycle.samples.t, dtype=float)
    v = np.asarray(study.cycle.samples.v, dtype=float)
    for hp in ("NMC_VTC4", "LTO32140"):
        for g in (0.25, 0.5, 0.75, 1.0):
            r = pr.simulate("NCA_M35A", hp, g, t, v)
            assert not r["feasible"] and r["fail_step"] == FAIL_STEP, (hp, g, r["reason"])
        r = pr.simulate("NCA_M35A", hp, 0.0, t, v)
        assert not r["feasible"] and r["fail_step"] is None  # power constraint


def test_every_point_is_infeasible_with_its_binding_constraint(steep):
    _, results = steep
    assert len(results.points) == 10
    for p in results.points:
        where = f"{p.pair} γ={p.gamma}"
        assert not p.feasible, f"{where} is reported feasible: {p.metrics}"
        assert p.reason, where
        if p.gamma == 0:
            assert "design constraint" in p.reason and "P_avail" in p.reason, p.reason
        else:
            assert re.search(rf"\bstep {FAIL_STEP}\b", p.reason), f"{where}: {p.reason}"
            assert "t = 2 s" in p.reason, p.reason
            # the first limit the step breaks is named: 1.2-1.7 MW at the motor, past its
            # 239 kW (the packs' current limits would close the interval at the same step)
            assert p.reason.startswith("motor power limit: car.P_em = "), p.reason
            assert "> max 239 kW" in p.reason, p.reason
    for pair in results.pairs():
        assert results.optimum(pair) is None


def test_single_hp_pack_limits_are_enforced(steep):
    """At γ = 1 the hp pack alone must respect its cell current limit (§6); a design that
    would need 2.6 × I_max at step 2 is infeasible, not feasible with a huge current."""
    _, results = steep
    for p in results.points_of(("NCA_M35A", "LTO32140")):
        if p.gamma != 1:
            continue
        tr = results.trace(p)
        i_cell = tr["I_hp"] / p.metrics["Np_hp"]
        i_max = pr.CELLS["LTO32140"]["I_max"]
        assert not (p.feasible and np.nanmax(i_cell) > i_max * (1 + 1e-9)), \
            f"feasible with a cell current of {np.nanmax(i_cell):.1f} A > I_max {i_max:.1f} A"
        assert not p.feasible


def test_hess_run_reports_no_feasible_design(tmp_path):
    out = tmp_path / "steep.json"
    proc = subprocess.run([sys.executable, "-m", "hessdsl.cli", "run", str(STEEP), "--all",
                           "--json", str(out)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(HERE.parent)})
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    lines = proc.stdout.splitlines()
    for hp in ("NMC_VTC4", "LTO32140"):
        rows = [ln for ln in lines if f"NCA_M35A + {hp}" in ln and "no feasible design" in ln]
        assert len(rows) == 1, proc.stdout
        # the binding constraint of the pair: the cycle's step, not only the undersized γ = 0
        assert re.search(rf"\bstep {FAIL_STEP}\b", rows[0]), rows[0]
    # --all: a row per γ, each saying why it is infeasible
    assert sum("infeasible" in ln for ln in lines) == 10, proc.stdout
    data = json.loads(out.read_text(encoding="utf-8"))
    for pair in data["pairs"]:
        assert pair["optimum"] is None
        assert all(not pt["feasible"] and pt["reason"] for pt in pair["points"])
        assert all(pt["J_E_kWh"] is None for pt in pair["points"])


def test_standstill_cycle_does_not_crash():
    """A cycle that never moves (distance 0): J_TCO divides by the distance. The run must
    end with results (or a clean HessError), and the JSON export must not fail."""
    study = hessdsl.load(STUDIES, study_name="StandstillStudy")
    try:
        results = study.run()
    except HessError:
        return
    for p in results.points:
        assert p.feasible or p.reason
    export.json_text(results, hessdsl.__version__)  # allow_nan=False: no inf/NaN numbers


def test_results_do_not_depend_on_the_batch():
    """A design's point and traces are the same alone, in a batch, and chunk by chunk."""
    whole = hessdsl.load(STUDIES, study_name="BrakeStudy")
    alone = hessdsl.load(STUDIES, study_name="BrakeStudy", gamma=[1.0])
    runs = [whole.run(keep_traces=True), whole.run(keep_traces=True, chunk=1),
            alone.run(keep_traces=True)]
    ref = next(p for p in runs[0].points if p.gamma == 1)
    ref_trace = runs[0].trace(ref)
    assert np.abs(ref_trace["P_hp"]).max() > 1e5  # the stop from 30 m/s
    for res in runs[1:]:
        p = next(p for p in res.points if p.gamma == 1)
        assert p.feasible == ref.feasible
        # (the cycle sums may differ in the last bit: numpy sums (steps, designs) arrays)
        assert p.metrics == pytest.approx(ref.metrics, rel=1e-12, abs=1e-300)
        tr = res.trace(p)
        for k, v in ref_trace.items():
            np.testing.assert_allclose(tr[k], v, rtol=1e-12, atol=0, err_msg=k)
