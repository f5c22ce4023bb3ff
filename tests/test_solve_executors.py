"""The Dask executor: a sweep on a local cluster of two workers equals the in-process run bit
for bit (JSON and traces), points stream into the same store, errors exit cleanly."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hessdsl.solve import executors
from hessdsl.solve.study import load

SHORT = Path(__file__).parent / "data" / "short_study.hess"
CYCLES = Path(__file__).parent / "data" / "solve" / "cycles.hess"


def without_timing(results) -> str:
    out = results.to_json("test")
    out.pop("timing_s")
    return json.dumps(out)


@pytest.fixture(scope="module")
def study():
    return load(SHORT)


@pytest.fixture(scope="module")
def dask_executor():
    pytest.importorskip("distributed")
    with executors.DaskExecutor(n_workers=2) as ex:
        yield ex


@pytest.mark.parametrize("objective", ["energy", "energy_cs", "tco"])
def test_dask_run_equals_in_process_bit_for_bit(study, dask_executor, objective):
    here = study.run(objective, keep_traces=True)
    there = study.run(objective, keep_traces=True, executor=dask_executor)
    assert without_timing(there) == without_timing(here)
    assert [(p.group, p.index) for p in there.points] == [(p.group, p.index) for p in here.points]
    assert [p.reason for p in there.points] == [p.reason for p in here.points]
    assert here.traces.keys() == there.traces.keys()
    for g, traces in here.traces.items():
        assert traces.keys() == there.traces[g].keys()
        for k, v in traces.items():
            assert np.array_equal(v, there.traces[g][k], equal_nan=True), (g, k)


def test_dask_run_of_a_cycle_sweep_equals_in_process(dask_executor):
    study = load(CYCLES, study_name="CycleSweep")
    here = study.run(keep_traces=True, chunk=4)  # chunks of 4 cross the groups of a cycle
    there = study.run(keep_traces=True, executor=dask_executor)
    assert without_timing(there) == without_timing(here)
    assert here.traces.keys() == there.traces.keys() == {0, 1, 2}
    for p in here.points:
        mine, theirs = here.trace(p), there.trace(p)
        assert all(np.array_equal(v, theirs[k], equal_nan=True) for k, v in mine.items()), p


def test_chunks_are_cut_finer_and_points_stream_into_the_store(study, dask_executor):
    assert dask_executor.workers() == 2
    results = study.new_results()
    seen, progress = [], []
    for p in study.points(keep_traces=True, results=results, executor=dask_executor,
                          on_progress=progress.append):
        seen.append((p.group, p.index))
    assert sorted(seen) == sorted((g, d) for g, grp in enumerate(study.compiled.groups)
                                  for d in range(grp.n))
    assert len(progress) > 1 and progress[-1].done == study.total_points
    assert set(results.traces) == set(range(len(study.cycles)))
    here = study.run(keep_traces=True)
    for p in here.points:
        done = results.trace(p)  # the streamed chunks filled every design's column
        assert all(np.array_equal(v, done[k], equal_nan=True)
                   for k, v in here.trace(p).items()), p


def test_stopping_early_cancels_the_rest_and_the_cluster_stays_usable(study, dask_executor):
    points = study.points(executor=dask_executor)
    next(points)
    points.close()
    assert len(study.run(executor=dask_executor).points) == study.total_points


def test_no_chunk_is_left_with_a_single_design():
    for n in range(1, 40):
        for size in range(1, 12):
            pieces = executors.split_chunk(n, size)
            assert np.array_equal(np.concatenate(pieces), np.arange(n))
            assert n == 1 or min(len(p) for p in pieces) >= 2


def test_worker_gets_a_slim_picklable_model(study):
    import pickle

    group = study.compiled.groups[0]
    spec = executors.group_spec(group)
    assert len(spec["flat"].variables) < len(group.flat.variables)
    for s in group.split["states"]:
        assert spec["flat"].variables[s].start is not None
    assert pickle.loads(pickle.dumps(spec))["split"] == group.split


def test_cli_on_an_existing_scheduler_writes_the_same_json(dask_executor, tmp_path, run_cli):
    address = dask_executor.client.scheduler.address
    code, _, err = run_cli("run", SHORT, "--quiet", "--json", tmp_path / "a.json")
    assert code == 0, err
    code, _, err = run_cli("run", SHORT, "--quiet", "--json", tmp_path / "b.json",
                           "--executor", "dask", "--scheduler", address)
    assert code == 0, err
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    a.pop("timing_s")
    b.pop("timing_s")
    assert a == b


def test_unreachable_scheduler_exits_1_with_a_message(monkeypatch, run_cli):
    pytest.importorskip("distributed")
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 1.0)
    code, _, err = run_cli("run", SHORT, "--executor", "dask", "--scheduler",
                           "tcp://127.0.0.1:1")
    assert code == 1
    assert "cannot reach the Dask scheduler at 'tcp://127.0.0.1:1'" in err
    assert "Traceback" not in err and "internal error" not in err


def test_missing_dask_is_a_user_error(monkeypatch, run_cli):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    code, _, err = run_cli("run", SHORT, "--executor", "dask")
    assert code == 1
    assert "needs dask.distributed" in err and "hessdsl[dask]" in err


def test_scheduler_without_dask_executor_and_dp_with_dask_are_user_errors(run_cli):
    code, _, err = run_cli("run", SHORT, "--executor", "local", "--scheduler",
                           "tcp://127.0.0.1:1")
    assert code == 1 and "--scheduler needs --executor dask" in err
    code, _, err = run_cli("run", SHORT, "--executor", "dask", "--method", "dp")
    assert code == 1 and "in process only" in err
