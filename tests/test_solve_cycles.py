"""Several drive cycles in one study: a class sweep of the cycle component, and value sweeps of
its parameters. Each cycle of a sweep must give exactly what the same designs give on that
cycle alone (independent studies of tests/data/solve/cycles.hess)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

import hessdsl
from hessdsl.diagnostics import HessError
from hessdsl.results import export
from hessdsl.solve.dp import solve_dp

HERE = Path(__file__).resolve().parent
CYCLES = HERE / "data" / "solve" / "cycles.hess"
ALONE = {"cycle=Low300": "OnLow300", "cycle=FastUS06": "OnFastUS06",
         "cycle=Low300(repeat=2)": "OnLow300Twice"}


@pytest.fixture(scope="module")
def sweep():
    study = hessdsl.load(CYCLES, study_name="CycleSweep")
    return study, study.run(keep_traces=True)


@pytest.fixture(scope="module")
def alone():
    out = {}
    for label, name in ALONE.items():
        study = hessdsl.load(CYCLES, study_name=name)
        out[label] = (study, study.run(keep_traces=True))
    return out


def same_point(results, pair, gamma):
    hits = [p for p in results.points if p.pair == pair and p.gamma == gamma]
    assert len(hits) == 1, (pair, gamma)
    return hits[0]


def test_the_study_drives_each_cycle_once(sweep):
    study, results = sweep
    infos = [c.info() for c in study.cycles]
    assert [(c["name"], c["repeat"], c["steps"]) for c in infos] == \
        [("Low300", 1, 300), ("FastUS06", 1, 180), ("Low300", 2, 600)]
    assert infos[1]["duration_s"] == 90  # time_scale = 0.5 of the class FastUS06
    # the copy drops its first sample: almost, not exactly, twice the distance
    assert infos[2]["distance_km"] == pytest.approx(2 * infos[0]["distance_km"], rel=3e-3)
    assert study.designs_per_cycle == [10, 10, 10]
    assert results.cycles == infos
    with pytest.raises(ValueError, match="drives 3 cycles"):
        study.cycle  # noqa: B018 - the property refuses to pick one


def test_every_cycle_gives_what_its_designs_give_alone(sweep, alone):
    _, results = sweep
    assert len(results.points) == 30
    for label, (_, single) in alone.items():
        for p in single.points:
            q = same_point(results, (*p.pair, label), p.gamma)
            assert (q.feasible, q.reason) == (p.feasible, p.reason), (label, p.gamma)
            assert q.metrics == p.metrics, (label, p.pair, p.gamma)
            assert results.cycle_of(q) == single.cycle
            np.testing.assert_array_equal(results.time_of(q), single.time_of(p))
            mine, theirs = results.trace(q), single.trace(p)
            assert mine.keys() == theirs.keys()
            for k in theirs:
                np.testing.assert_array_equal(mine[k], theirs[k], err_msg=f"{label} {k}")


def test_the_cycles_change_the_answer(sweep):
    """Not three copies of one run: the fast US06 and the repeat change energies and limits."""
    _, results = sweep
    lto = {lab: same_point(results, ("NCA_M35A", "LTO32140", lab), 0.3) for lab in ALONE}
    energy = {lab: p.metrics["J_E_kWh"] for lab, p in lto.items()}
    assert len(set(energy.values())) == 3
    # two back-to-back copies of the same samples: about twice the energy
    assert energy["cycle=Low300(repeat=2)"] == pytest.approx(2 * energy["cycle=Low300"],
                                                            rel=0.15)
    nmc = same_point(results, ("NCA_M35A", "NMC_VTC4", "cycle=FastUS06"), 0.16)
    assert not nmc.feasible and "no admissible P_dc" in nmc.reason
    assert same_point(results, ("NCA_M35A", "NMC_VTC4", "cycle=Low300"), 0.16).feasible


def test_cycles_share_the_compiled_code():
    """The cycle is not part of the generated functions: 6 combinations, one code (the two
    cell pairs are one model, GenericCell, with other values: compile/structure)."""
    study = hessdsl.load(CYCLES, study_name="CycleSweep")
    groups = study.compiled.groups
    assert len(groups) == 6
    assert len({id(g.split) for g in groups}) == 1
    # a batch is one code and one cycle: the two pairs of a cycle are solved together
    batches = study.batches()
    assert [b.cycle for b in batches] == [0, 1, 2]
    assert [b.group.n for b in batches] == [10, 10, 10]
    for b in batches:
        assert {int(study.design_cycle[gi][d]) for gi, d in b.members} == {b.cycle}


def test_a_swept_cycle_parameter_is_a_cycle_of_its_own():
    results = hessdsl.load(CYCLES, study_name="GradeSweep").run()
    assert [c["name"] for c in results.cycles] == ["Low300", "Low300"]
    climb = hessdsl.load(CYCLES, study_name="OnClimb").run()
    flat = hessdsl.load(CYCLES, study_name="OnLow300").run()
    for p in climb.points:
        assert same_point(results, (*p.pair, "grade=0.03"), p.gamma).metrics == p.metrics
    for p in results.points_of(("NCA_M35A", "NMC_VTC4", "grade=0")):
        assert p.metrics == same_point(flat, ("NCA_M35A", "NMC_VTC4"), p.gamma).metrics
    up = same_point(results, ("NCA_M35A", "NMC_VTC4", "grade=0.03"), 0.3).metrics["J_E_kWh"]
    level = same_point(results, ("NCA_M35A", "NMC_VTC4", "grade=0"), 0.3).metrics["J_E_kWh"]
    # climbing 3 % over 2.04 km lifts the 1.9 t car by 61 m: m g h = 0.32 kWh more at the wheels
    assert up - level == pytest.approx(0.32, rel=0.25)


def test_json_names_the_cycle_of_every_combination(sweep):
    _, results = sweep
    data = json.loads(export.json_text(results, "test"))
    assert data["cycle"] == data["cycles"][0]  # the contract's object: the first cycle
    assert [c["steps"] for c in data["cycles"]] == [300, 180, 600]
    assert len(data["pairs"]) == 6
    for entry in data["pairs"]:
        label = entry["sweep"][-1]
        assert label in ALONE
        name = label.split("=", 1)[1].split("(")[0]
        assert entry["cycle"]["name"] == name
        assert entry["cycle"]["repeat"] == (2 if "repeat=2" in label else 1)
    single = hessdsl.load(CYCLES, study_name="OnLow300").run().to_json("test")
    assert "cycles" not in single and all("cycle" not in e for e in single["pairs"])


def test_several_cycles_in_the_traces_csv_and_rrd(sweep, tmp_path):
    _, results = sweep
    written = export.write_traces(results, tmp_path / "traces")
    assert len(written) == len(set(written)) == 30
    for path, p in zip(written, results.points, strict=True):
        with open(path, encoding="utf-8", newline="") as f:
            rows = list(csv.reader(f))
        assert len(rows) - 1 == results.cycle_of(p)["steps"]
    rows = list(csv.DictReader(export.csv_text(results).splitlines()))
    assert {(r["sweep"], r["cycle"]) for r in rows} == {
        ("cycle=Low300", "Low300 x1"), ("cycle=FastUS06", "FastUS06 x1"),
        ("cycle=Low300(repeat=2)", "Low300 x2")}
    from hessdsl.views.rerun_log import design_entity, write_recording

    chosen = [same_point(results, ("NCA_M35A", "LTO32140", lab), 0.5) for lab in ALONE]
    write_recording(results, tmp_path / "cycles.rrd", chosen)
    rows_of = {}
    for chunk in RrdReader(tmp_path / "cycles.rrd").stream():
        if chunk.entity_path.endswith("/power") and not chunk.is_static:
            rows_of[chunk.entity_path.rsplit("/", 1)[0]] = chunk.num_rows
    assert rows_of == {design_entity(p): results.cycle_of(p)["steps"] for p in chosen}


def test_cli_runs_a_cycle_sweep(tmp_path):
    out = tmp_path / "r.json"
    proc = subprocess.run([sys.executable, "-m", "hessdsl.cli", "run", str(CYCLES), "--name",
                           "CycleSweep", "--json", str(out)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    head = proc.stdout.splitlines()[0]
    assert head.startswith("CycleSweep: objective energy, cycles Low300 x1 (2.0 km, 300 s, "
                           "300 steps), FastUS06 x1 (1.5 km, 90 s, 180 steps), Low300 x2"), head
    for label in ALONE:
        assert f"NCA_M35A + LTO32140 {label}" in proc.stdout
    assert len(json.loads(out.read_text())["pairs"]) == 6


def test_dp_solves_each_design_on_its_own_cycle(sweep):
    study, _ = sweep
    results = solve_dp(study, [0.3], "energy_cs", grid=41, candidates=9)
    for label, name in ALONE.items():
        single = solve_dp(hessdsl.load(CYCLES, study_name=name), [0.3], "energy_cs", grid=41,
                          candidates=9)
        for p in single.points:
            q = same_point(results, (*p.pair, label), p.gamma)
            assert (q.feasible, q.reason) == (p.feasible, p.reason)
            assert q.metrics == pytest.approx(p.metrics, rel=1e-12, abs=1e-12)


def test_a_cycle_sweep_needs_a_replaceable_component(tmp_path):
    path = tmp_path / "bad.hess"
    path.write_text(CYCLES.read_text().replace("replaceable Cycles.Cycle cycle",
                                               "Cycles.Cycle cycle"), encoding="utf-8")
    for name in ("wltc_low_300.csv", "us06_180.csv"):
        (tmp_path / name).write_bytes((CYCLES.parent / name).read_bytes())
    with pytest.raises(HessError) as err:
        hessdsl.load(path, study_name="CycleSweep")
    d = err.value.diagnostics[0]
    assert d.message == "'cycle' is not replaceable, so its class cannot be changed"
    assert d.span.line == 69


def test_a_cycle_twice_in_a_sweep_is_refused(tmp_path):
    path = tmp_path / "twice.hess"
    path.write_text(CYCLES.read_text().replace("Low300(repeat = 2)}", "Low300}"),
                    encoding="utf-8")
    with pytest.raises(HessError) as err:
        hessdsl.load(path, study_name="CycleSweep")
    d = err.value.diagnostics[0]
    assert d.message == "'Low300' is in the sweep twice"
    assert (d.span.line, d.span.column) == (69, 37)


def test_a_missing_cycle_file_is_reported_where_the_study_names_it(tmp_path):
    path = tmp_path / "missing.hess"
    path.write_text(
        "import HESS.*;\n"
        "study Missing\n"
        "  Vehicles.Model3Glider car;\n"
        "  replaceable Cycles.Cycle cycle;\n"
        "  Topologies.SemiActiveHESS hess(he.cell = Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4,\n"
        "                                 P_design = car.motor.P_max);\n"
        "  sweep cycle in {Cycles.UDDS, Cycles.Cycle(file = \"nope.csv\")};\n"
        "  sweep hess.gamma in {0.3};\n"
        "  objective energy;\n"
        "end Missing;\n", encoding="utf-8")
    with pytest.raises(HessError) as err:
        hessdsl.load(path)
    (d,) = err.value.diagnostics
    assert d.message == f"drive cycle file not found: {tmp_path / 'nope.csv'}"
    assert (d.span.path, d.span.line, d.span.column) == (str(path), 7, 52)
    assert d.hints == ("the path is relative to the folder of missing.hess",)
    (tmp_path / "nope.csv").write_text("", encoding="utf-8")  # a problem of the file itself
    with pytest.raises(HessError) as err:
        hessdsl.load(path)
    assert err.value.diagnostics[0].span.line == 7
    assert err.value.diagnostics[0].message.endswith(f": {tmp_path / 'nope.csv'}")


def test_one_point_solved_again_on_its_own_cycle(sweep):
    """Study.traces of a point of a sweep over cycles: its cycle's traces, as the run kept."""
    study, results = sweep
    assert len({p.cycle for p in results.points}) > 1
    for p in results.points:
        again = study.traces(p)
        for name, values in results.trace(p).items():
            assert np.array_equal(values, again[name], equal_nan=True), (p.cycle, name)
