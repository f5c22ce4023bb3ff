"""Rerun recordings, read back with Rerun's own RRD reader (rerun.chunk.RrdReader of 0.41)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

import hessdsl
from hessdsl import cli
from hessdsl.views import rerun_log, tables

SHORT = Path(__file__).parent / "data" / "short_study.hess"


@pytest.fixture(scope="module")
def results():
    return hessdsl.load(SHORT).run(keep_traces=True)


def chunks_by_entity(path, store=None) -> dict[str, list]:
    reader = RrdReader(path)
    out: dict[str, list] = {}
    for chunk in reader.stream(store=store):
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def temporal(chunks) -> list:
    return [c for c in chunks if not c.is_static]


def static_column(chunks, column: str):
    for c in chunks:
        batch = c.to_record_batch()
        if c.is_static and column in batch.schema.names:
            return batch.column(column).to_pylist()[0]
    raise AssertionError(f"no static {column}")


def check_design(entities, base: str, results, point) -> None:
    n = len(results.time_of(point))
    trace = results.trace(point)
    for sub, _, series in rerun_log.quantities(results):
        data = temporal(entities[f"{base}/{sub}"])
        assert len(data) == 1, f"{base}/{sub} sent in one bulk chunk"
        chunk = data[0]
        assert chunk.num_rows == n == results.cycle["steps"]
        assert chunk.timeline_names == ["time"]
        batch = chunk.to_record_batch()
        column = batch.column("Scalars:scalars")
        stored = np.float32 if column.type.value_type == pa.float32() else np.float64
        values = np.array(column.to_pylist(), dtype=stored)
        assert values.shape == (n, len(series))
        exact = np.column_stack([trace[s.key] for s in series])
        np.testing.assert_array_equal(values, exact.astype(stored))
        # float32 only where its rounding is below PRECISION of the plot's range
        finite = exact[np.isfinite(exact)]
        if stored is np.float32 and finite.size:
            assert np.nanmax(np.abs(values - exact)) <= rerun_log.PRECISION * np.ptp(finite)
        t_ns = np.asarray(batch.column("time").cast(pa.int64()), dtype=np.int64)
        np.testing.assert_allclose(t_ns / 1e9, results.time_of(point), rtol=0, atol=1e-9)
        entity = entities[f"{base}/{sub}"]
        assert static_column(entity, "SeriesLines:names") == [s.name for s in series]
        colors = static_column(entity, "SeriesLines:colors")
        assert colors == [int.from_bytes(bytes([*s.color, 255]), "big") for s in series]
    info = static_column(entities[f"{base}/info"], "TextDocument:text")[0]
    m = point.metrics
    assert f"γ = {point.gamma:g}" in info
    for store in results.stores():
        assert f"| {store} | {int(m[f'Ns_{store}'])} × {int(m[f'Np_{store}'])} |" in info
    if point.feasible:
        assert "feasible" in info and f"{m['J_E_kWh']:.5f} kWh" in info
        assert f"{base}/infeasible" not in entities
    else:
        assert f"**infeasible**: {point.reason}" in info
        why = static_column(entities[f"{base}/infeasible"], "TextDocument:text")[0]
        assert point.reason in why


def test_sweep_recording_has_every_design_and_the_summary(results, tmp_path):
    path = tmp_path / "sweep.rrd"
    rec = rerun_log.write_recording(results, path)
    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["hessdsl"]
    assert len(reader.blueprints()) == 1
    entities = chunks_by_entity(path)

    assert "/pair/NCA_M35A-NMC_VTC4/gamma_0.25/power" in entities  # the documented layout
    for p in results.points:
        base = f"/pair/{p.pair[0]}-{p.pair[1]}/gamma_{p.gamma:.2f}"
        assert rec.designs[(p.pair, p.gamma)] == base
        check_design(entities, base, results, p)
    assert len([e for e in entities if e.endswith("/info")]) == len(results.points)
    power = [c.to_record_batch().schema.field("Scalars:scalars").type.value_type
             for e, chunks in entities.items() if e.endswith("/power") for c in temporal(chunks)]
    assert power == [pa.float32()] * len(results.points)  # watts: float32 is plenty

    gammas = sorted({p.gamma for p in results.points})
    width = (gammas[1] - gammas[0]) / (len(results.pairs()) + 1)
    for k, pair in enumerate(results.pairs()):
        label = f"{pair[0]}-{pair[1]}"
        feasible = [p for p in results.points_of(pair) if p.feasible]
        best = results.optimum(pair)
        for entity, metric, _ in rerun_log.summary_metrics(results):
            (chunk,) = temporal(entities[f"/summary/{entity}/{label}"])
            assert chunk.timeline_names == [rerun_log.GAMMA_TIMELINE]
            batch = chunk.to_record_batch()
            assert batch.column(rerun_log.GAMMA_TIMELINE).to_pylist() == \
                [round(p.gamma * 1000) for p in feasible]
            assert [v[0] for v in batch.column("Scalars:scalars").to_pylist()] == \
                [p.metrics[metric] for p in feasible]
            (opt,) = temporal(entities[f"/summary/{entity}/{label}/optimum"])
            batch = opt.to_record_batch()
            assert batch.column(rerun_log.GAMMA_TIMELINE).to_pylist() == \
                [round(best.gamma * 1000)]
            assert batch.column("Scalars:scalars").to_pylist() == [[best.metrics[metric]]]
        assert static_column(entities[f"/summary/J_E/{label}"], "SeriesLines:names") == \
            [pair[1]]  # the he cell is the same in both pairs: the legend says the hp cell
        bars = entities[f"/summary/J_E_above_best/{label}"]
        assert all(c.is_static for c in bars)
        # Rerun draws a bar from its abscissa: the pair's bar is centred next to its γ
        left = np.array(static_column(bars, "BarChart:abscissa")[0]["buffer"], dtype=float)
        centre = left + width / 2
        np.testing.assert_allclose(centre, [p.gamma + (k - 0.5) * width for p in feasible])
    study_text = static_column(entities["/study"], "TextDocument:text")[0]
    assert results.study in study_text

    # the blueprint opens on the summary and the best design's traces
    best = rerun_log.best_point(results)
    focus = rec.designs[(best.pair, best.gamma)]
    assert rec.focus == focus
    views = {}
    for ent, chunks in chunks_by_entity(path, reader.blueprints()[0]).items():
        for c in chunks:
            batch = c.to_record_batch()
            if "ViewBlueprint:space_origin" in batch.schema.names:
                views[ent] = (batch.column("ViewBlueprint:display_name").to_pylist()[0][0],
                              batch.column("ViewBlueprint:space_origin").to_pylist()[0][0])
    origins = {origin for _, origin in views.values()}
    assert {"/summary/J_E_above_best", f"{focus}/power", f"{focus}/soc",
            f"{focus}/temperature", f"{focus}/info"} <= origins


def test_one_point_recording(results, tmp_path):
    point = results.points[7]
    path = tmp_path / "one.rrd"
    rec = rerun_log.write_recording(results, path, [point])
    entities = chunks_by_entity(path)
    designs = {e.rsplit("/", 1)[0] for e in entities if e.startswith("/pair/")}
    base = f"/pair/{point.pair[0]}-{point.pair[1]}/gamma_{point.gamma:.2f}"
    assert designs == {base} and rec.focus == base
    check_design(entities, base, results, point)
    assert any(e.startswith("/summary/J_E/") for e in entities)
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"


def test_labels_stay_unique_and_path_safe():
    assert tables.gamma_decimals([0, 0.25, 0.5]) == 2
    assert tables.gamma_decimals([0.125, 0.5]) == 3
    assert rerun_log.pair_label(("NCA_M35A", "NMC_VTC4", "E_tot=75 kW*h")) == \
        "NCA_M35A-NMC_VTC4__E_tot_75_kW_h"


def test_run_without_traces_is_refused(tmp_path):
    plain = hessdsl.load(SHORT, gamma=[0.5]).run()
    with pytest.raises(KeyError):
        rerun_log.write_recording(plain, tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()


def test_hess_run_rrd(results, tmp_path, capsys):
    path = tmp_path / "run.rrd"
    assert cli.main(["run", str(SHORT), "--rrd", str(path), "--quiet"]) == 0
    entities = chunks_by_entity(path)
    designs = {e.rsplit("/", 1)[0] for e in entities if e.endswith("/info")}
    assert len(designs) == len(results.points)
    p = results.optimum(results.pairs()[0])
    check_design(entities, f"/pair/{p.pair[0]}-{p.pair[1]}/gamma_{p.gamma:.2f}", results, p)


def test_the_hess_program_leaves_complete_files_at_exit(results, tmp_path):
    """The installed command exits without the collector's last passes (cli.program): the
    recording and the JSON it wrote are still complete when the process is gone."""
    rrd, out = tmp_path / "run.rrd", tmp_path / "run.json"
    proc = subprocess.run([sys.executable, "-m", "hessdsl.cli", "run", str(SHORT), "--rrd",
                           str(rrd), "--json", str(out), "--quiet"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    entities = chunks_by_entity(rrd)
    assert len({e.rsplit("/", 1)[0] for e in entities if e.endswith("/info")}) == \
        len(results.points)
    pairs = json.loads(out.read_text(encoding="utf-8"))["pairs"]
    assert sum(len(pair["points"]) for pair in pairs) == len(results.points)


def test_select_designs(results):
    optima = [results.optimum(pair) for pair in results.pairs()]
    assert rerun_log.select_designs(results, "optimum") == optima
    assert rerun_log.select_designs(results, "all") == results.points
    picked = rerun_log.select_designs(results, [0.5, 1.0])
    assert [(p.pair, p.gamma) for p in picked] == \
        [(pair, g) for pair in results.pairs() for g in (0.5, 1.0)]
    with pytest.raises(ValueError, match=r"no design at γ = 0.3, 2 \(its γ: 0, 0.25, 0.5"):
        rerun_log.select_designs(results, [0.3, 0.5, 2])


def test_hess_run_rrd_designs(results, tmp_path, run_cli):
    path = tmp_path / "optima.rrd"
    code, _, err = run_cli("run", SHORT, "--rrd", path, "--rrd-designs", "optimum", "--quiet")
    assert code == 0, err
    entities = chunks_by_entity(path)
    designs = {e.rsplit("/", 1)[0] for e in entities if e.endswith("/info")}
    optima = [results.optimum(pair) for pair in results.pairs()]
    assert designs == {rerun_log.design_entity(p) for p in optima}
    for p in optima:
        check_design(entities, rerun_log.design_entity(p), results, p)
    assert len(temporal(entities["/summary/J_E/NCA_M35A-NMC_VTC4"])) == 1  # the whole sweep

    missing = tmp_path / "missing.rrd"
    code, _, err = run_cli("run", SHORT, "--rrd", missing, "--rrd-designs", "0.3", "--quiet",
                           "--json", tmp_path / "r.json")
    assert code == 1 and "--rrd-designs: error: the sweep has no design at γ = 0.3" in err
    assert not missing.exists() and not (tmp_path / "r.json").exists()
    code, _, err = run_cli("run", SHORT, "--rrd-designs", "optimum")
    assert code == 1 and "--rrd-designs needs --rrd FILE" in err
    code, _, err = run_cli("run", SHORT, "--rrd", missing, "--rrd-designs", "best")
    assert code == 2 and "'best' is not optimum, all, a γ range" in err


def test_replay_opens_the_viewer(tmp_path, monkeypatch, capsys):
    rrd = tmp_path / "a.rrd"
    rrd.write_bytes(b"")
    log = tmp_path / "args.txt"
    viewer = tmp_path / "rerun"
    viewer.write_text(f"#!/bin/sh\necho \"$@\" > {log}\n")
    viewer.chmod(viewer.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ.get('PATH', '')}")
    assert cli.main(["replay", str(rrd)]) == 0
    assert log.read_text().strip() == str(rrd)


def test_replay_without_viewer_says_how(tmp_path, monkeypatch, capsys):
    rrd = tmp_path / "a.rrd"
    rrd.write_bytes(b"")
    monkeypatch.setattr(rerun_log, "replay_command", lambda path: None)
    assert cli.main(["replay", str(rrd)]) == 1
    err = capsys.readouterr().err
    assert "pip install rerun-sdk" in err and f"rerun {rrd}" in err
    assert cli.main(["replay", str(tmp_path / "missing.rrd")]) == 1
    assert "no such recording" in capsys.readouterr().err


def test_a_study_without_gamma_is_refused_with_a_message(tmp_path, run_cli):
    """The recording is laid out along γ; a single pack has none: a located refusal, not a
    crash, and no file."""
    studies = Path(__file__).resolve().parent / "data" / "topologies" / "studies.hess"
    out = tmp_path / "single.rrd"
    code, _, err = run_cli("run", studies, "--name", "SingleHp", "--quiet", "--rrd", out)
    assert code == 1
    assert "a Rerun recording is laid out along the energy share γ" in err
    assert not out.exists()
