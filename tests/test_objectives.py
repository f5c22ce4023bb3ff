"""Objectives and terminal constraints written in the study, as a user meets them.

The studies are in tests/data/objectives/: a weighted sum of the topology's rates, the same sum
with weight 0, the library's `energy`, and `sustain hess.hp;` (a terminal constraint). Each is
checked and run through the CLI; totals are compared with independent integrations of the
exported traces, and mistakes with their file:line.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.lang.parser import parse
from hessdsl.lang.printer import unparse
from hessdsl.solve.dp import solve_dp

HERE = Path(__file__).parent
STUDIES = HERE / "data" / "objectives" / "studies.hess"
# a rate made of quantities the traces export: the stores' terminal power and hp current
TRACEABLE = "objective hess.hp.P + hess.he.P + {w} [Ohm]*hess.hp.I^2;"
PAPER = (Path(hessdsl.__file__).parent.parent / "models" / "paper_study.hess").read_text(
    encoding="utf-8")


@pytest.fixture(scope="module")
def runs():
    return {n: hessdsl.load(STUDIES, study_name=n).run()
            for n in ("Weighted", "Unweighted", "Plain", "Sustained")}


def _study(tmp_path: Path, objective: str, name: str = "study.hess") -> Path:
    """The paper study on the WLTC low phase at three γ, with ``objective`` in place of its
    own (``objective`` may hold several statements)."""
    text = PAPER.replace("Cycles.WLTC3b cycle(repeat = 5)", "Cycles.WLTC3bLow cycle")
    text = text.replace("sweep hess.gamma in 0:0.01:1;", "sweep hess.gamma in {0.3, 0.5};")
    text = text.replace(
        "sweep hess.hp.cell in {Cells.NMC_VTC4, Cells.LFP_ANR26650M1B, Cells.LTO32140};", "")
    text = text.replace("he.cell = Cells.NCA_M35A,",
                        "he.cell = Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4,")
    path = tmp_path / name
    path.write_text(text.replace("objective energy;", objective), encoding="utf-8")
    return path


def test_check_names_each_studys_objective(run_cli):
    code, out, err = run_cli("check", STUDIES)
    assert code == 0, err
    assert "objective hess.energy + 1 [kW*h/USD]*hess.tco" in out
    assert "objective energy; sustain hess.hp" in out


def test_weighted_total_is_energy_plus_the_weighted_cost(runs):
    """J = ∫ energy dt + 1 kWh/USD · ∫ tco dt, and ∫ tco dt follows from the reported J_TCO
    (= tco_fixed + d_l/d_cycle · ∫ tco dt) and the reported J_E: an independent sum of the
    parts the kernel integrates separately."""
    study = hessdsl.load(STUDIES, study_name="Weighted")
    group = study.compiled.groups[0]
    d_l = float(np.atleast_1d(group.params["hess.d_l"])[0])
    distance = runs["Weighted"].cycle["distance_km"] * 1e3
    for p in runs["Weighted"].points:
        assert p.feasible, p.reason
        fixed = float(np.atleast_1d(group.params["hess.tco_fixed"])[p.index])
        cost = (p.metrics["J_TCO_usd"] - fixed) * distance / d_l  # USD over the cycle
        expected = p.metrics["J_E_kWh"] + 1.0 * cost  # kWh
        assert p.metrics["J"] == pytest.approx(expected, rel=1e-9), p.gamma


def test_weight_zero_is_the_plain_objective(runs):
    plain, zero = runs["Plain"], runs["Unweighted"]
    assert [p.gamma for p in plain.points] == [p.gamma for p in zero.points]
    for a, b in zip(plain.points, zero.points, strict=True):
        assert b.metrics["J"] == pytest.approx(a.metrics["J"], rel=1e-9)
        assert b.metrics["J_E_kWh"] == pytest.approx(a.metrics["J_E_kWh"], rel=1e-9)
        assert b.metrics["dSoC_hp"] == pytest.approx(a.metrics["dSoC_hp"], abs=1e-9)
    assert plain.optimum(plain.pairs()[0]).gamma == zero.optimum(zero.pairs()[0]).gamma


def test_editing_the_weight_moves_the_split_and_the_report(runs):
    """Weighted and Unweighted are one study with its weight edited from 1 to 0: the split
    (J_TCO) and the reported total move with it."""
    moved = 0
    for a, b in zip(runs["Unweighted"].points, runs["Weighted"].points, strict=True):
        moved += abs(b.metrics["J_TCO_usd"] - a.metrics["J_TCO_usd"]) > \
            1e-6 * a.metrics["J_TCO_usd"]
        assert b.metrics["J"] > a.metrics["J"]
    assert moved >= 3


def test_sustain_is_the_charge_sustaining_objective(runs):
    """`objective energy; sustain hess.hp;` equals the library's energy_cs."""
    cs = hessdsl.load(STUDIES, study_name="Plain").run("energy_cs")
    ours = runs["Sustained"]
    for a, b in zip(cs.points, ours.points, strict=True):
        assert a.feasible == b.feasible
        if a.feasible:
            assert abs(b.metrics["dSoC_hp"]) <= 1e-4
            assert b.metrics["J"] == pytest.approx(a.metrics["J"], rel=1e-9)
            assert b.extra["lam_V"] == pytest.approx(a.extra["lam_V"], rel=1e-6)


def _integrate(folder: Path, weight: float) -> dict[float, float]:
    """∫ (P_hp + P_he + w·I_hp²) dt from each design's trace file (kWh), by γ."""
    out = {}
    for f in sorted(folder.glob("*.csv")):
        rows = list(csv.DictReader(f.open(encoding="utf-8")))
        t = np.array([float(r["t_s"]) for r in rows])
        dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
        rate = np.array([float(r["P_hp_W"]) + float(r["P_he_W"]) + weight * float(r["I_hp_A"])
                         ** 2 for r in rows])
        out[float(f.stem.rsplit("gamma_", 1)[1])] = float(np.sum(rate * dt)) / 3.6e6
    return out


def test_total_is_the_integral_of_the_exported_traces(run_cli, tmp_path):
    """The reported J is the integral of the written rate along the exported traces."""
    weight = 0.5
    path = _study(tmp_path, TRACEABLE.format(w=weight))
    traces = tmp_path / "traces"
    code, out, err = run_cli("run", path, "--json", tmp_path / "run.json", "--traces", traces)
    assert code == 0, err
    assert "J* kWh" in out  # the table has a column for the study's own objective
    data = json.loads((tmp_path / "run.json").read_text(encoding="utf-8"))
    assert data["objective_unit"] == "kWh"
    integral = _integrate(traces, weight)
    assert len(integral) == len(data["pairs"][0]["points"]) == 2
    for point in data["pairs"][0]["points"]:
        # the traces are written with 7 significant digits
        assert point["J"] == pytest.approx(integral[point["gamma"]], rel=1e-5)


def test_dp_honours_the_terminal_constraint(runs):
    study = hessdsl.load(STUDIES, study_name="Sustained", gamma=[0.3])  # its code compiled
    pmp = study.run()
    dp = solve_dp(study)
    assert dp.points[0].feasible, dp.points[0].reason
    assert abs(dp.points[0].metrics["dSoC_hp"]) <= 1e-4
    # the DP is the global reference: within 0.5 % of charge-sustaining PMP
    assert dp.points[0].metrics["J"] == pytest.approx(pmp.points[0].metrics["J"], rel=5e-3)


MISTAKES = [
    ("objective hess.energy + hess.tco;", 13, 27,
     "the terms of an objective need one unit: 'hess.tco' is in USD/s, 'hess.energy' in W",
     "weigh it by a factor in W/(USD/s)"),
    ("objective hess.energi;", 13, 13, "unknown name 'hess.energi' in 'hess'",
     "did you mean 'energy'?"),
    ("objective energi;", 13, 3, "unknown objective 'energi'", "did you mean 'energy'"),
    ("objective hess.energy + car.P_shaft;", 13, 27,
     "the objective uses 'car.P_shaft', a variable outside the topology 'hess'", ""),
    ("objective hess.energy;\n  sustain hess.dcdc;", 14, 3,
     "'hess.dcdc' is not a store of the topology 'hess'", "did you mean 'hess.hp'"),
    ("objective hess.energy > 0;", 13, 13, "an objective is a number", ""),
    ("objective energy_cs;\n  sustain hess.he;", 14, 3,
     "charge-sustaining holds at most 1 store in HESS.Topologies.SemiActiveHESS (one per "
     "control); 'energy_cs; sustain hess.he' holds 'he', 'hp'", "hold 1 store at most"),
]


@pytest.mark.parametrize(("objective", "line", "column", "message", "hint"), MISTAKES,
                         ids=[m[0] for m in MISTAKES])
def test_mistakes_are_errors_at_the_users_term(run_cli, tmp_path, objective, line, column,
                                                message, hint):
    path = _study(tmp_path, objective)
    code, _, err = run_cli("check", path)
    assert code == 1
    assert f"{path}:{line}:{column}: error: {message}" in err, err
    assert hint in err


def test_a_model_declares_objectives_by_name_with_a_rate(run_cli, tmp_path):
    path = tmp_path / "m.hess"
    path.write_text('model M\n  Real x;\n  objective cost(fixed = 1);\n  objective x + 1;\n'
                    "equation\n  x = 1;\nend M;\n", encoding="utf-8")
    code, _, err = run_cli("check", path)
    assert code == 1
    assert f"{path}:3:13: error: objective 'cost' needs a rate" in err, err
    assert f"{path}:4:3: error: a model declares an objective by name, with its rate" in err


def test_objectives_round_trip_through_the_printer_and_fmt(run_cli):
    tree = parse(STUDIES.read_text(encoding="utf-8"), str(STUDIES))
    assert parse(unparse(tree), str(STUDIES)) == tree
    code, _, err = run_cli("fmt", "--check", STUDIES)
    assert code == 0, err


def test_the_editor_hovers_the_names_of_an_objective_and_a_terminal_constraint():
    from hessdsl.lsp.analysis import Workspace
    from hessdsl.lsp.lookup import hover

    workspace = Workspace()
    key = str(STUDIES.resolve())
    workspace.buffers[key] = STUDIES.read_text(encoding="utf-8")
    analysis = workspace.analyse(key)

    def at(line_text: str, word: str) -> tuple[int, int]:  # 1-based, on the word's last part
        for n, line in enumerate(analysis.text.splitlines(), 1):
            if line_text in line:
                return n, line.index(word) + len(word)
        raise AssertionError(line_text)

    found = hover(analysis, at("hess.energy + 1 [kW*h/USD]", "hess.tco"))
    assert found is not None and "tco" in found.markdown, found
    found = hover(analysis, at("sustain hess.hp", "hess.hp"))
    assert found is not None and "Pack" in found.markdown, found


def test_the_lexer_highlights_the_new_statement():
    from pygments.token import Keyword

    from hessdsl.lang.highlight import HessLexer

    seen = {v: t for t, v in HessLexer().get_tokens("objective hess.energy;\nsustain hess.hp;\n")}
    assert seen["objective"] in Keyword and seen["sustain"] in Keyword
