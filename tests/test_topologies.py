"""Storage topologies: the solver reads the wiring from the model (topologies.md).

- the identities of topologies.md: SemiActiveHP(he = A, hp = B, γ) is SemiActiveHESS(he = B,
  hp = A, 1 − γ); FullyActiveHESS at γ = 0 is SemiActiveHESS at γ = 0 and at γ = 1 it is
  SemiActiveHP at γ = 1 (a store that does not exist carries no power in every wiring);
- a topology a user writes from the interfaces, with stores of their own names, runs exactly
  like the stdlib one it copies (through `hess run --json`, keyed by the user's names);
- the energy balance closes on every feasible point of every topology, and the numeric
  minimiser (FullyActiveHESS: no closed form) matches a per-step brute force;
- no component or variable name of the standard library is a string literal in hessdsl/, and
  the members the solver reads are the ones the .hess interfaces declare.
"""

from __future__ import annotations

import io
import json
import re
import tokenize
from pathlib import Path

import numpy as np
import pytest
from balance import assert_energy_balance

import hessdsl
from hessdsl.compile import contract
from hessdsl.compile.contract import CONVERTER_VARIABLES, STORE_PARAMETERS, STORE_VARIABLES
from hessdsl.diagnostics import HessError
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.library import Library, library_roots
from hessdsl.solve.verify import balance_residual, brute_force_excess

HERE = Path(__file__).parent
STUDIES = HERE / "data" / "topologies" / "studies.hess"
OWN = HERE / "data" / "own_wiring" / "studies.hess"
PACKAGE = HERE.parent / "hessdsl"
# names of the standard library's topologies, packs, converters and cells that the solver
# once read by name (issue 10); the interfaces' own members are the contract. ("chemistry"
# and "cell" are keys of the JSON contract, results-json.md, so they are not listed.)
STDLIB_NAMES = ("hp", "he", "dcdc", "P_dc", "P_ec", "P_em", "cost_rate", "m_cells", "J_b", "Np",
                "Ns", "E_rated", "P_avail", "d_l", "J_Q", "E_he_abs")
DOTTED = ("cell.T", "cell.delta", "cell.SoC", "cell.I")
# every module reads the model: no exceptions left
NOT_YET: set[str] = set()


@pytest.fixture(scope="module")
def runs():
    names = ("Semi", "Mirror", "UserMirror", "Paper", "Active", "SingleHp", "SingleHe", "Passive",
             "Converted")
    return {n: hessdsl.load(STUDIES, study_name=n).run(keep_traces=n == "Passive")
            for n in names}


def _by_gamma(results):
    return {round(p.gamma, 9): p for p in results.points}


def test_mirror_is_the_swapped_semi_active_circuit(runs):
    semi, mirror = _by_gamma(runs["Semi"]), _by_gamma(runs["Mirror"])
    for g, p in mirror.items():
        q = semi[round(1 - g, 9)]
        assert p.feasible == q.feasible, (g, p.reason, q.reason)
        if not p.feasible:
            continue
        assert p.metrics["J_E_kWh"] == pytest.approx(q.metrics["J_E_kWh"], rel=1e-9)
        for a, b in (("hp", "he"), ("he", "hp")):  # the stores swap their roles
            for key in ("E_ec_{}_kWh", "E_t_{}_kWh", "E_loss_{}_kWh", "dSoC_{}"):
                assert p.metrics[key.format(a)] == pytest.approx(q.metrics[key.format(b)],
                                                                 rel=1e-9, abs=1e-12)
    assert sum(p.feasible for p in mirror.values()) >= 4


def test_a_users_own_topology_runs_like_the_stdlib_one(run_cli, tmp_path):
    out = {}
    for name in ("Mirror", "UserMirror"):
        code, _, err = run_cli("run", STUDIES, "--name", name, "--json", tmp_path / f"{name}.json")
        assert code == 0, err
        out[name] = json.loads((tmp_path / f"{name}.json").read_text())
    ours, theirs = out["UserMirror"]["pairs"][0], out["Mirror"]["pairs"][0]
    assert ours["topology"] == "MyWiring.Mirror"
    assert theirs["topology"] == "HESS.Topologies.SemiActiveHP"
    assert [s["name"] for s in ours["stores"]] == ["bulk", "boost"]
    assert ours["stores"][1] == {"name": "boost", "class": "HESS.Packs.Pack",
                                 "cell": "NMC_VTC4", "chemistry": "NMC"}
    _assert_same_results(ours, theirs, {"bulk": "he", "boost": "hp"})


def _assert_same_results(ours: dict, theirs: dict, rename: dict[str, str]) -> None:
    """Two JSON pair entries agree to 1e-12 on every point and metric, the stores of ``ours``
    named as ``rename`` says in ``theirs``."""
    names = "|".join(rename)
    for p, q in zip(ours["points"], theirs["points"], strict=True):
        assert p["feasible"] == q["feasible"] and p["gamma"] == q["gamma"], (p, q)
        for key, value in p.items():
            if key in ("reason", "feasible", "gamma"):
                continue
            theirs_key = re.sub(rf"({names})", lambda m: rename[m.group(1)], key)
            assert value == pytest.approx(q[theirs_key], rel=1e-12, abs=1e-15), key
    assert ours["optimum"]["J_E_kWh"] == pytest.approx(theirs["optimum"]["J_E_kWh"], rel=1e-12)
    for mine, stdlib in rename.items():
        assert ours["optimum"][f"eff_{mine}"] == pytest.approx(theirs["optimum"][f"eff_{stdlib}"],
                                                               rel=1e-12)


@pytest.mark.parametrize("stdlib, own", [("Paper", "BoostOnBus"), ("Passive", "Parallel")])
def test_a_wiring_written_in_a_users_folder_runs_like_the_stdlib_one(run_cli, tmp_path, stdlib,
                                                                     own):
    """tests/data/own_wiring/Lab: the paper's wiring and the passive one written out by a
    user on HESS.Topologies.Topology alone, with stores of their own names: `hess check`
    accepts the study, and `hess run` gives the stdlib topology's results to 1e-12 (the ends
    γ = 0 and 1 included: a pack that does not exist is out of the circuit)."""
    code, out, err = run_cli("check", OWN)
    assert code == 0, err
    entries = {}
    for study, name in ((STUDIES, stdlib), (OWN, own)):
        path = tmp_path / f"{name}.json"
        code, _, err = run_cli("run", study, "--name", name, "--json", path)
        assert code == 0, err
        (entries[name],) = json.loads(path.read_text())["pairs"]
    assert entries[own]["topology"] == f"Lab.{own}"
    assert [s["name"] for s in entries[own]["stores"]] == ["bulk", "boost"]
    assert all(p["feasible"] for p in entries[own]["points"])
    _assert_same_results(entries[own], entries[stdlib], {"bulk": "he", "boost": "hp"})


def test_fully_active_ends_are_the_single_pack_wirings(runs):
    active, paper, mirror = (_by_gamma(runs[n]) for n in ("Active", "Paper", "Mirror"))
    for g, other in ((0.0, paper), (1.0, mirror)):
        p, q = active[g], other[g]
        assert p.feasible and q.feasible, (p.reason, q.reason)
        for key in ("J_E_kWh", "E_loss_dc_kWh", "E_ec_hp_kWh", "E_ec_he_kWh", "dSoC_hp",
                    "dSoC_he", "E_t_hp_kWh", "E_t_he_kWh"):
            assert p.metrics[key] == pytest.approx(q.metrics[key], rel=1e-9, abs=1e-12), key
    assert active[0.0].metrics["Np_hp"] == 0 and active[1.0].metrics["Np_he"] == 0


@pytest.mark.parametrize("name", ["Semi", "Mirror", "UserMirror", "Paper", "Active",
                                  "SingleHp", "SingleHe", "Passive", "Converted"])
def test_energy_balance_closes_on_every_feasible_point(runs, name):
    feasible = [p for p in runs[name].points if p.feasible]
    assert feasible
    for p in feasible:
        assert_energy_balance(p)
        assert balance_residual(p) <= 1e-9  # what benchmarks/topology_checks.py reports


def test_a_single_pack_is_the_hybrid_with_one_store_left(runs):
    """SinglePack(hp cell) = SemiActiveHESS(γ = 1); SinglePack(he cell) = SemiActiveHP(γ = 0):
    the store that does not exist carries no power, the one left is alone on the bus."""
    for single, hybrid, gamma, store in (("SingleHp", "Paper", 1.0, "hp"),
                                         ("SingleHe", "Mirror", 0.0, "he")):
        (p,) = runs[single].points
        q = _by_gamma(runs[hybrid])[gamma]
        assert p.feasible and q.feasible, (p.reason, q.reason)
        assert p.gamma is None and p.store_names == ["pack"]
        assert p.metrics["J_E_kWh"] == pytest.approx(q.metrics["J_E_kWh"], rel=1e-9)
        for key in ("E_ec_{}_kWh", "E_t_{}_kWh", "E_loss_{}_kWh", "dSoC_{}", "T_peak_{}_K"):
            assert p.metrics[key.format("pack")] == pytest.approx(q.metrics[key.format(store)],
                                                                  rel=1e-9, abs=1e-12)
        assert p.metrics["E_loss_dc_kWh"] == q.metrics["E_loss_dc_kWh"] == 0


# where each hybrid's store is left alone at γ = 0 and γ = 1: the single-pack study it is
# then (SingleHe/SingleHp: on the bus; Converted: behind a DC-DC, by cell) and its store
# (the cells: Semi has NMC in he and NCA in hp, the others NCA in he and NMC in hp)
ENDS = {"Paper": (("Converted", "NCA_M35A", "he"), ("SingleHp", None, "hp")),
        "Semi": (("Converted", "NMC_VTC4", "he"), ("SingleHe", None, "hp")),
        "Mirror": (("SingleHe", None, "he"), ("Converted", "NMC_VTC4", "hp")),
        "UserMirror": (("SingleHe", None, "bulk"), ("Converted", "NMC_VTC4", "boost")),
        "Active": (("Converted", "NCA_M35A", "he"), ("Converted", "NMC_VTC4", "hp")),
        "Passive": (("SingleHe", None, "he"), ("SingleHp", None, "hp"))}


@pytest.mark.parametrize("name", sorted(ENDS))
def test_at_gamma_0_and_1_every_hybrid_is_the_pack_left_alone(runs, name):
    """A store that does not exist carries no power in every wiring (topologies.md): at γ = 0
    and 1 each hybrid is the single pack that is left, on the bus or behind its converter;
    in the passive wiring the missing pack is an open circuit (compile/power_split.py)."""
    by = _by_gamma(runs[name])
    for gamma, (single, cell, store) in zip((0.0, 1.0), ENDS[name], strict=True):
        (q,) = [p for p in runs[single].points if cell is None or p.cells == (cell,)]
        p = by[gamma]
        assert p.feasible and q.feasible, (p.reason, q.reason)
        assert p.metrics["J_E_kWh"] == pytest.approx(q.metrics["J_E_kWh"], rel=1e-9)
        for key in ("E_ec_{}_kWh", "E_t_{}_kWh", "E_loss_{}_kWh", "dSoC_{}", "T_peak_{}_K",
                    "delta_{}"):
            assert p.metrics[key.format(store)] == pytest.approx(q.metrics[key.format("pack")],
                                                                 rel=1e-9, abs=1e-12), key
        assert p.metrics["E_loss_dc_kWh"] == pytest.approx(q.metrics["E_loss_dc_kWh"],
                                                           rel=1e-9, abs=1e-12)


def test_passive_wiring_is_simulated_as_one_circuit(runs):
    """No control: both packs share the bus voltage and their powers add up to the demand
    at every step; a pack that does not exist carries nothing and has no voltage."""
    results = runs["Passive"]
    by = _by_gamma(results)
    tr = results.trace(by[0.0])
    assert not np.any(tr["P_hp"]) and not np.any(tr["I_hp"]) and np.all(np.isnan(tr["V_hp"]))
    np.testing.assert_allclose(tr["P_he"], tr["P_em"], rtol=1e-12)
    for g in (0.25, 0.5, 0.75):
        p = by[g]
        assert p.feasible, p.reason
        tr = results.trace(p)
        np.testing.assert_allclose(tr["V_hp"], tr["V_he"], rtol=1e-9)
        np.testing.assert_allclose(tr["P_hp"] + tr["P_he"], tr["P_em"], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(tr["V_hp"] * tr["I_hp"], tr["P_hp"], rtol=1e-9, atol=1e-6)
        assert p.metrics["E_loss_dc_kWh"] == 0 and hessdsl.results.store.efficiencies(p)[
            "eff_dc"] is None


@pytest.mark.parametrize("name", ["Semi", "Mirror", "UserMirror", "Active"])
def test_the_minimiser_matches_a_per_step_brute_force(name):
    """Every one-control wiring (Active has kinks at 0 and at P_em, both converters: no closed
    form, the bisection-guarded Newton minimiser runs): replay the kernel's controls step by
    step and search the admissible interval densely at every step: no grid point has a lower
    rate (benchmarks/topology_checks.py runs it on the paper's pairs)."""
    study = hessdsl.load(STUDIES, study_name=name, gamma=[0.25, 0.75])
    excess, steps = brute_force_excess(study, steps=150, designs_per_group=2)
    assert steps == 300 and excess <= 1e-9


def _check(run_cli, tmp_path, text):
    path = tmp_path / "study.hess"
    path.write_text(text, encoding="utf-8")
    code, out, err = run_cli("check", path)
    return path, code, err


def test_check_refuses_what_the_solver_cannot_handle_at_the_topology(run_cli, tmp_path):
    text = ("import HESS.*;\n\nmodel Spare \"the three-store wiring and an input nothing "
            "sets\"\n  extends HESS.Topologies.ThreeStoreHESS;\n  input HESS.Units.Power P_spare;\n"
            "end Spare;\n\nstudy S \"three controls\"\n  Vehicles.Model3Glider car;\n"
            "  Cycles.WLTC3bLow cycle;\n  Spare hess(he.cell = Cells.NCA_M35A, "
            "hp.cell = Cells.NMC_VTC4, P_design = 50 [kW]);\n  objective energy;\nend S;\n")
    path, code, err = _check(run_cli, tmp_path, text)
    assert code == 1
    assert f"{path}:11:9: error: topology 'hess' (Spare) has 3 controls (P_he_bus, P_sc_bus, " \
        "P_spare): the solver handles topologies with up to 2 controls" in err, err


def _string_literals(path: Path):
    """(line, text) of every string literal of a Python file, f-string pieces included."""
    tokens = tokenize.generate_tokens(io.StringIO(path.read_text(encoding="utf-8")).readline)
    for tok in tokens:
        if tok.type == tokenize.STRING:
            yield tok.start[0], tok.string


def test_no_standard_library_name_is_a_string_in_the_solver():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.relative_to(PACKAGE).as_posix() in NOT_YET:
            continue
        for line, text in _string_literals(path):
            body = re.sub(r"^[A-Za-z]*(\"\"\"|'''|\"|')|(\"\"\"|'''|\"|')$", "", text)
            body = re.sub(r"\{[^{}]*\}", "", body)  # the code inside an f-string is not a name
            if text.lstrip("rbuRBUfF").startswith(('"""', "'''")):
                continue  # docstrings and comments explain, they are not read
            words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", body))
            for name in [n for n in STDLIB_NAMES if n in words] + \
                    [n for n in DOTTED if n in body]:
                found.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {name} in {text}")
    assert not found, "\n".join(found)


def _flat(qname: str):
    lib = Library(library_roots(str(STUDIES), []))
    entry = lib.find(tuple(qname.split(".")))
    return Elaborator(lib).flatten(entry, check_values=False)


def _members(qname: str) -> set[str]:
    return set(_flat(qname).variables)


def test_the_solver_reads_only_what_the_interfaces_declare():
    assert set(STORE_PARAMETERS + STORE_VARIABLES) <= _members(contract.STORAGE)
    assert set(CONVERTER_VARIABLES) <= _members(contract.CONVERTER)
    topology = _flat(contract.TOPOLOGY)
    assert {"energy", "tco", "tco_fixed", "P_design"} <= set(topology.variables)
    # the library's objectives are declarations of the interface, not Python names
    assert {o.name: o.text for o in topology.objectives} == \
        {"energy": "energy", "tco": "tco", "energy_cs": "energy"}


def test_the_numeric_minimiser_forced_matches_the_closed_form(run_cli, tmp_path):
    """`hess run --minimiser numeric` minimises the paper's energy rate without its closed
    form (Newton from the middle of each side): the same optimum to 1e-7."""
    short = HERE / "data" / "short_study.hess"
    out = {}
    for minimiser in ("auto", "numeric"):
        path = tmp_path / f"{minimiser}.json"
        code, _, err = run_cli("run", short, "--minimiser", minimiser, "--json", path)
        assert code == 0, err
        out[minimiser] = json.loads(path.read_text())
    for closed, numeric in zip(out["auto"]["pairs"], out["numeric"]["pairs"], strict=True):
        for p, q in zip(closed["points"], numeric["points"], strict=True):
            assert p["feasible"] == q["feasible"]
            if p["feasible"]:
                assert q["J_E_kWh"] == pytest.approx(p["J_E_kWh"], rel=1e-7)
                assert q["dSoC_hp"] == pytest.approx(p["dSoC_hp"], rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("name", ["Mirror", "Active"])
def test_dp_charge_sustaining_agrees_with_pmp_on_other_wirings(name):
    """The DP reference runs on every one-control topology (Active: no closed form, dense
    candidates only): PMP charge-sustaining is within 0.5 % of it, and both end at the start
    SoC of the sustained store."""
    from hessdsl.solve import dp
    from hessdsl.solve.sustaining import CS_TOLERANCE

    study = hessdsl.load(STUDIES, study_name=name, gamma=[0.5])
    (p,) = study.run("energy_cs").points
    (q,) = dp.solve_dp(study, None, "energy_cs").points
    assert p.feasible and q.feasible, (p.reason, q.reason)
    assert p.metrics["J_E_kWh"] == pytest.approx(q.metrics["J_E_kWh"], rel=5e-3)
    assert abs(p.metrics["dSoC_hp"]) <= CS_TOLERANCE and abs(q.metrics["dSoC_hp"]) <= CS_TOLERANCE


def test_a_class_sweep_of_the_topology_has_an_optimum_per_topology(runs, run_cli, tmp_path):
    """`sweep hess in {Topologies.SemiActiveHESS, …}`: one study, an optimum per topology,
    each the one of the study of that topology alone; the JSON names every pair's topology."""
    path = tmp_path / "compare.json"
    code, out, err = run_cli("run", STUDIES, "--name", "Compare", "--json", path)
    assert code == 0, err
    assert "optimum by hess" in out
    pairs = {p["topology"].rsplit(".", 1)[-1]: p for p in json.loads(path.read_text())["pairs"]}
    assert list(pairs) == ["SemiActiveHESS", "SemiActiveHP", "FullyActiveHESS", "PassiveHESS"]
    for topology, alone in (("SemiActiveHESS", "Paper"), ("SemiActiveHP", "Mirror"),
                            ("FullyActiveHESS", "Active"), ("PassiveHESS", "Passive")):
        best = runs[alone].optimum(runs[alone].pairs()[0])
        assert pairs[topology]["sweep"] == [f"hess={topology}"]
        assert pairs[topology]["optimum"]["gamma"] == best.gamma
        assert pairs[topology]["optimum"]["J_E_kWh"] == pytest.approx(best.metrics["J_E_kWh"],
                                                                      rel=1e-12)


def test_two_sustained_stores_are_refused_not_ignored(tmp_path, run_cli):
    path = tmp_path / "study.hess"
    path.write_text("import HESS.*;\n\nstudy S \"two held stores\"\n  Vehicles.Model3Glider car;\n"
                    "  Cycles.WLTC3bLow cycle;\n  Topologies.SemiActiveHESS hess(he.cell = "
                    "Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4, he.sustained = true,\n"
                    "    P_design = 50 [kW]);\n  objective energy_cs;\nend S;\n", encoding="utf-8")
    with pytest.raises(HessError) as err:
        hessdsl.load(path)
    (d,) = err.value.diagnostics
    assert (d.span.line, d.span.column) == (6, 29)
    assert d.message == ("charge-sustaining holds at most 1 store in "
                         "HESS.Topologies.SemiActiveHESS (one per control); sustained = true "
                         "on 'he', 'hp'")
    code, _, text = run_cli("check", path)  # hess check says so too, at the same place
    assert code == 1 and f"{path}:6:29: error: charge-sustaining holds at most 1 store" in text
