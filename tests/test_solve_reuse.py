"""Designs solved before are read back (solve/reuse): a rerun gives the same bits without
solving, a value edit of one cell solves that cell's pair only, designs of one run with the
same inputs are solved once, and a damaged, full or unwritable store is never an error."""

from __future__ import annotations

import json
import shutil
import sqlite3
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.compile.kernel_source import kernel_sources
from hessdsl.resources import stdlib_root
from hessdsl.solve import pmp, reuse
from hessdsl.solve.kernel import load_kernel, run_kernel
from hessdsl.solve.pmp import design_constraint_failures, drive_for, kernel_arrays

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "tests" / "data" / "short_study.hess"


@pytest.fixture
def store(tmp_path, monkeypatch):
    """An empty store of solved designs of this test's own."""
    path = tmp_path / "solved" / reuse.FILE
    monkeypatch.setattr(reuse, "database_path", lambda: path)
    monkeypatch.delenv("HESS_NO_RESULT_CACHE", raising=False)
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    return path


@pytest.fixture(scope="module")
def short():
    return hessdsl.load(SHORT)


def without_timing(results) -> str:
    """The results' JSON without how the run went: its times and which kernel solved the
    designs it did not read back."""
    data = results.to_json("test")
    data.pop("timing_s")
    data.pop("kernels")
    return json.dumps(data)


def sized(study) -> int:
    """Designs whose sizing holds (the others are not run, so not kept either)."""
    return sum(r is None for b in study.batches() for r in design_constraint_failures(b.group))


def rows(path: Path) -> int:
    with sqlite3.connect(path) as db:
        return db.execute("SELECT COUNT(*) FROM solved").fetchone()[0]


def solved_afresh(study, objective=None):
    """The study with nothing read back from the store (nor written to it)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HESS_NO_RESULT_CACHE", "1")
        return study.run(objective)


@pytest.fixture
def kernel_runs(monkeypatch):
    """The designs each kernel call of pmp.simulate solves."""
    calls = []

    def counted(module, arrays, n, workers=None, active=None):
        calls.append(n if active is None else int(active.sum()))
        return run_kernel(module, arrays, n, workers, active)

    monkeypatch.setattr(pmp, "run_kernel", counted)
    return calls


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_a_rerun_reads_every_design_back_with_the_same_bits(short, store, kernel_runs,
                                                            objective):
    first = short.run(objective)
    # the co-state's shooting solves each design at several co-states (kept too); its last
    # run is at a co-state it tried, so read back
    assert first.reused == (0 if objective == "energy" else sized(short))
    assert rows(store) == sized(short) if objective == "energy" else rows(store) > sized(short)
    assert sum(kernel_runs) >= sized(short)
    kernel_runs.clear()
    again = short.run(objective)
    assert again.reused == sized(short) == 8  # the two γ = 0 designs have no hp pack
    assert sum(kernel_runs) == 0  # nothing solved
    afresh = solved_afresh(short, objective)
    assert afresh.reused == 0 and sum(kernel_runs) >= sized(short)
    assert without_timing(first) == without_timing(again) == without_timing(afresh)


def test_a_run_that_keeps_traces_solves_every_design(short, store):
    short.run()
    traced = short.run(keep_traces=True)
    assert traced.reused == 0 and traced.traces


def test_a_value_edit_solves_only_the_pair_it_touches(tmp_path, store):
    work = tmp_path / "work"
    work.mkdir()
    shutil.copy(SHORT, work / "short_study.hess")
    shutil.copytree(stdlib_root() / "HESS", work / "HESS")
    before = hessdsl.load(work / "short_study.hess").run()
    cell = work / "HESS" / "Cells" / "NMC_VTC4.hess"
    text = cell.read_text()
    assert "R25 = 0.020 [Ohm]," in text
    cell.write_text(text.replace("R25 = 0.020 [Ohm],", "R25 = 0.9*0.020 [Ohm],"))
    edited = hessdsl.load(work / "short_study.hess")
    after = edited.run()
    assert after.reused == 4  # the LTO pair's γ = 0.25 … 1 (at γ = 0 there is no hp pack)
    assert without_timing(after) == without_timing(solved_afresh(edited))
    old = {(p.pair, p.gamma): p.metrics["J"] for p in before.points}
    for p in after.points:
        if "NMC_VTC4" in p.pair and p.gamma > 0:
            assert p.metrics["J"] < old[p.pair, p.gamma]  # the edit took effect: less loss
        elif "LTO32140" in p.pair:
            assert p.metrics["J"] == old[p.pair, p.gamma] or np.isnan(p.metrics["J"])


def test_designs_with_the_same_inputs_are_solved_once(store, kernel_runs):
    """On a fine γ grid the small LTO packs round to the same cell counts: the same
    computation, solved once, each design getting its bits."""
    study = hessdsl.load(SHORT, gamma=[float(g) for g in np.arange(0.5, 0.605, 0.01)])
    [batch] = study.batches()
    module = load_kernel(*kernel_sources(batch.group.split, batch.group.contract,
                                         study.compiled.objective))
    arrays = kernel_arrays(batch.group, module, study.drive(batch.group, batch.cycle))
    ok = np.array([r is None for r in design_constraint_failures(batch.group)])
    inputs = np.hstack([arrays["PAR"], arrays["S"], arrays["EX"],
                        arrays["LIM"].reshape(-1, batch.group.n).T, arrays["PEM"].T])[ok]
    distinct = len(np.unique(inputs, axis=0))
    assert distinct < ok.sum()  # the case holds repeats
    kernel_runs.clear()
    first = study.run()
    assert first.reused == ok.sum() - distinct and rows(store) == distinct
    assert sum(kernel_runs) == distinct
    kernel_runs.clear()
    store.unlink()
    afresh = solved_afresh(study)  # nothing read back, nothing written: still solved once
    assert afresh.reused == ok.sum() - distinct and sum(kernel_runs) == distinct
    assert not store.exists()
    kernel_runs.clear()
    traced = study.run(keep_traces=True)  # keeps each design's traces: solves each design
    assert traced.reused == 0 and sum(kernel_runs) == study.total_points
    assert without_timing(first) == without_timing(afresh) == without_timing(traced)


def test_every_input_of_a_design_is_in_its_key():
    rng = np.random.default_rng(1)
    n, steps = 4, 6
    arrays = {"PAR": rng.random((n, 3)), "S": rng.random((n, 2)),
              "EX": np.ones((n, 2), dtype=bool), "LIM": rng.random((2, 2, n)),
              "LAM": np.zeros((n, 1)), "PEM": rng.random((steps, n)), "D0": 0,
              "DT": np.ones(steps)}
    keys = reuse.design_keys("kernel", arrays)
    assert len(set(keys)) == n
    for name, index in [("PAR", (2, 1)), ("S", (2, 0)), ("EX", (2, 1)), ("LIM", (1, 0, 2)),
                        ("LAM", (2, 0)), ("PEM", (5, 2))]:
        changed = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in arrays.items()}
        changed[name][index] = -0.0 if name != "EX" else False
        new = reuse.design_keys("kernel", changed)
        assert [a == b for a, b in zip(keys, new, strict=True)] == [True, True, False, True], name
    dt = dict(arrays, DT=np.full(steps, 0.5))
    assert not set(reuse.design_keys("kernel", dt)) & set(keys)
    assert not set(reuse.design_keys("another kernel", arrays)) & set(keys)
    with pytest.MonkeyPatch.context() as mp:  # another version of hessdsl
        mp.setattr(reuse.diskcache, "package_digest", lambda: "another version")
        assert not set(reuse.design_keys("kernel", arrays)) & set(keys)
    # a design's column of the demand, wherever the chunk's columns start
    shifted = dict(arrays, PEM=np.hstack([rng.random((steps, 3)), arrays["PEM"]]), D0=3)
    assert reuse.design_keys("kernel", shifted) == keys


def test_a_damaged_store_is_replaced(short, store):
    store.parent.mkdir(parents=True)
    store.write_bytes(b"not a database" * 100)
    first = short.run()
    assert first.reused == 0 and rows(store) == sized(short)
    assert short.run().reused == sized(short)


def test_a_store_that_cannot_be_written_reads_nothing_back(short, tmp_path, monkeypatch):
    blocker = tmp_path / "a file"
    blocker.write_text("")
    monkeypatch.setattr(reuse, "database_path", lambda: blocker / reuse.FILE)
    expected = without_timing(solved_afresh(short))
    for _ in range(2):
        results = short.run()
        assert results.reused == 0 and without_timing(results) == expected


def test_only_the_rows_written_last_are_kept(short, store, monkeypatch):
    monkeypatch.setattr(reuse, "MAX_ROWS", 3)
    short.run()
    assert rows(store) == 3
    assert short.run().reused == 3  # the last three written are read back


def test_hess_run_says_how_many_designs_it_read_back(store, run_cli):
    code, out, _ = run_cli("run", SHORT)
    assert code == 0 and "not solved again" not in out
    # and which kernel solved them
    assert "kernel: scalar for 8 design runs (fewer than 64 designs in a call)" in out
    code, out, _ = run_cli("run", SHORT)
    assert code == 0
    assert "solve " in out and \
        "(8 of 10 designs had the inputs of one solved before: not solved again)" in out
    assert "kernel: " not in out  # none ran


def test_a_designs_demand_is_known_by_what_it_was_computed_from(short):
    """drive_for digests the vehicle's code, the cycle and each design's vehicle parameters
    (not the 2.7 M values of the paper's demand): equal for equal inputs, another cycle or a
    heavier car another key."""
    [batch] = short.batches()
    group, cycle = batch.group, short.cycles[batch.cycle]
    drive = drive_for(group, cycle.intervals, cycle.samples.distance_m)
    again = drive_for(group, cycle.intervals, cycle.samples.distance_m)
    assert drive.demand_keys == again.demand_keys and len(drive.demand_keys) == group.n
    for d, e in [(0, 5), (1, 6)]:  # the same γ in the two pairs: other cells, other mass
        same = np.array_equal(drive.P_em[:, d], drive.P_em[:, e])
        assert (drive.demand_keys[d] == drive.demand_keys[e]) == same
    shorter = cycle.intervals.n - 1
    cut = drive_for(group, replace(cycle.intervals, **{
        f.name: getattr(cycle.intervals, f.name)[:shorter] for f in fields(cycle.intervals)}),
        1.0)
    assert not set(cut.demand_keys) & set(drive.demand_keys)
    heavier = short.with_overrides({"car.m_glider": [1.1 * float(np.asarray(
        group.params["car.m_glider"]).flat[0])]})
    [other] = heavier.batches()
    more = drive_for(other.group, cycle.intervals, cycle.samples.distance_m)
    assert not set(more.demand_keys) & set(drive.demand_keys)
