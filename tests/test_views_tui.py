"""`hess tui`: Textual pilot tests against the API's numbers, and SVG snapshots of its screens.

Snapshots live in tests/snapshots/test_views_tui/ (regenerate with --snapshot-update after a
deliberate change of the screens, then look at them)."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import pytest_textual_snapshot
from textual import events
from textual.widgets import Input, Label

import hessdsl
from hessdsl.results.store import efficiencies
from hessdsl.solve import reuse
from hessdsl.views.tui.app import HessApp
from hessdsl.views.tui.runner import SWITCH_INTERVAL_S
from hessdsl.views.tui.screens import SourceView, StudyPicker, parse_grid
from hessdsl.views.tui.widgets import (
    EnergyBar,
    ErrorPanel,
    PointInfo,
    SweepPlot,
    SweepTable,
    TracePlot,
    columns,
    decimate,
    row_key,
)

REPO = Path(__file__).resolve().parent.parent
SHORT = REPO / "tests" / "data" / "short_study.hess"
SIZE = (160, 50)
KEYS = [k for k, _ in columns(["he", "hp"])]  # the stores of the short study


def sync(test):
    """Run an async pilot test with asyncio (no async pytest plugin needed)."""
    @functools.wraps(test)
    def run(*args, **kwargs):
        return asyncio.run(test(*args, **kwargs))
    return run


@pytest.fixture(scope="module")
def study():
    return hessdsl.load(SHORT)


@pytest.fixture(scope="module")
def expected(study):
    return study.run(keep_traces=True)


async def wait_for(pilot, predicate, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out; app state {pilot.app.state}: "
                                 f"{pilot.app.error_text[:500]}")
        await pilot.pause(0.05)


async def wait_done(pilot, objective: str | None = None) -> None:
    app = pilot.app
    await wait_for(pilot, lambda: app.state == "done" and (
        objective is None or (app.results is not None and app.results.objective.name == objective)))
    await pilot.pause(0.05)


def cells(table: SweepTable, point) -> dict:
    return dict(zip(KEYS, table.get_row(row_key(point)), strict=True))


def assert_table_matches(table: SweepTable, results) -> None:
    assert table.row_count == len(results.points)
    for p in results.points:
        row = cells(table, p)
        assert row["gamma"].value == p.gamma
        assert row["mass"].value == pytest.approx(p.metrics["mass_cells_kg"], rel=1e-12)
        if p.feasible:
            assert row["J_E"].value == pytest.approx(p.metrics["J_E_kWh"], rel=1e-9)
            assert str(row["J_E"]) == f"{p.metrics['J_E_kWh']:.5f}"
            assert row["J_TCO"].value == pytest.approx(p.metrics["J_TCO_usd"], rel=1e-9)
            assert row["dSoC_hp"].value == pytest.approx(p.metrics["dSoC_hp"], rel=1e-9)
            best = results.optimum(p.pair)
            assert str(row["feasible"]) == ("★ best" if best.gamma == p.gamma else "yes")
        else:
            assert str(row["feasible"]) == "no"
            assert row["J_E"].value is None and str(row["J_E"]) == "-"
            assert str(row["note"]).startswith(p.reason[:24])
            assert "/" not in str(row["note"])  # the model's file path is cut
            assert all(c.text.style == "dim" for c in row.values())


@sync
async def test_sweep_streams_into_the_table(expected, tmp_path):
    app = HessApp(str(SHORT), out_dir=tmp_path, chunk=2)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        table = app.query_one(SweepTable)
        assert_table_matches(table, expected)
        # streamed: one row per finished point, progress reported per chunk of 2
        assert app.stream_log == list(range(1, len(expected.points) + 1))
        assert [d for d, _ in app.progress_log][-5:] == [2, 4, 6, 8, 10]
        assert "done: 10 design points" in str(app.query_one("#progress-text").render())
        # sweep plots: J_E over the feasible γ per pair, optimum and power-constraint line
        data = app.query_one("#plot-je", SweepPlot).data
        for pair in expected.pairs():
            feasible = [p for p in expected.points_of(pair) if p.feasible]
            assert data[pair]["gamma"] == [p.gamma for p in feasible]
            assert data[pair]["value"] == pytest.approx([p.metrics["J_E_kWh"] for p in feasible])
            best = expected.optimum(pair)
            assert data[pair]["optimum"] == pytest.approx((best.gamma, best.metrics["J_E_kWh"]))
            assert data[pair]["boundary"] == 0.25


@sync
async def test_an_infeasible_row_shows_no_energy_breakdown(expected, tmp_path):
    """A design whose sizing fails is not run: its row says why, and the breakdown that a
    feasible design shows is absent (no totals), not a bar of NaNs."""
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        await pilot.press("down", "up")  # back to the first row: γ = 0, below the power limit
        await pilot.pause(0.1)
        shown = app.query_one(PointInfo).point
        assert not shown.feasible and "design constraint" in shown.reason
        bar = app.query_one(EnergyBar)
        assert bar.values == {}
        assert "none for an infeasible design" in str(bar.render())


@sync
async def test_selecting_a_row_shows_its_traces_and_breakdown(expected, tmp_path):
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        table = app.query_one(SweepTable)
        await pilot.press("down", "down")  # keyboard: third row
        await pilot.pause(0.1)
        point = expected.points[2]
        shown = app.query_one(PointInfo).point
        assert (shown.pair, shown.gamma) == (point.pair, point.gamma)
        assert "γ = 0.5" in app.query_one(PointInfo).text
        assert app.query_one(EnergyBar).values == pytest.approx({
            k: point.metrics[k] for k in ("E_shaft_kWh", "E_loss_em_kWh", "E_loss_dc_kWh",
                                          "E_loss_hp_kWh", "E_loss_he_kWh")}, rel=1e-9)
        assert app.query_one("#trace-power", TracePlot).keys == ("P_em", "P_dc", "P_hp", "P_he")
        assert app.query_one("#trace-soc", TracePlot).keys == ("SoC_hp", "SoC_he")
        assert app.query_one("#trace-temp", TracePlot).keys == ("T_hp", "T_he")
        # the traces drawn are the API's (589 steps: no decimation)
        trace = expected.trace(point)
        soc = app.query_one("#trace-soc", TracePlot).data
        assert soc["t"] == expected.time_of(point).tolist()
        np.testing.assert_allclose(soc["SoC_hp"], trace["SoC_hp"], rtol=1e-9)
        np.testing.assert_allclose(soc["SoC_he"], trace["SoC_he"], rtol=1e-9)
        assert min(soc["SoC_hp"]) < 0.9  # the hp pack was used
        power = app.query_one("#trace-power", TracePlot).data
        np.testing.assert_allclose(power["P_dc"], trace["P_dc"] * 1e-3, rtol=1e-9, atol=1e-12)
        temp = app.query_one("#trace-temp", TracePlot).data
        np.testing.assert_allclose(temp["T_hp"], trace["T_hp"], rtol=1e-12)
        # every design's traces, as a run that kept them gives them (the sweep keeps none:
        # the app solves a design again when it is shown)
        assert app.results.traces == {}
        for p in expected.points:
            for key in ("P_hp", "SoC_hp", "T_he"):
                np.testing.assert_array_equal(app.point_traces(p)[key], expected.trace(p)[key])
        # mouse: click the 8th data row (header is line 0)
        await pilot.click(SweepTable, offset=(3, 8))
        await pilot.pause(0.1)
        assert table.cursor_row == 7
        shown = app.query_one(PointInfo).point
        assert (shown.pair, shown.gamma) == (expected.points[7].pair, expected.points[7].gamma)
        # click the 'J_E kWh' header: sorted by J_E, infeasible rows last; again: reversed
        x = sum(table.columns[k].get_render_width(table) for k in KEYS[:3]) + 2
        await pilot.click(SweepTable, offset=(x, 0))
        await pilot.pause(0.1)
        order = [table.points[r.key.value] for r in table.ordered_rows]
        j_e = [p.metrics["J_E_kWh"] for p in order if p.feasible]
        assert j_e == sorted(j_e) and not any(p.feasible for p in order[len(j_e):])
        assert table.sorted_by == ("J_E", False)
        await pilot.click(SweepTable, offset=(x, 0))
        await pilot.pause(0.1)
        assert table.sorted_by == ("J_E", True)
        shown = app.query_one(PointInfo).point
        assert shown is table.point_at_cursor()


@sync
async def test_a_cycle_sweep_shows_each_design_on_its_cycle(tmp_path):
    cycles = REPO / "tests" / "data" / "solve" / "cycles.hess"
    expected = hessdsl.load(cycles).run(keep_traces=True)
    app = HessApp(str(cycles), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        status = str(app.query_one("#status").render())
        assert "cycles Low300 ×1, FastUS06 ×1, Low300 ×2 · objective energy" in status, status
        table = app.query_one(SweepTable)
        assert_table_matches(table, expected)
        assert str(cells(table, expected.points[12])["pair"]) == "NCA-NMC cycle=FastUS06"
        for row in (12, 25):  # a FastUS06 design (180 steps), a Low300 x2 one (600 steps)
            table.move_cursor(row=row)
            await pilot.pause(0.1)
            point = app.query_one(PointInfo).point
            assert (point.pair, point.gamma) == (expected.points[row].pair,
                                                 expected.points[row].gamma)
            soc = app.query_one("#trace-soc", TracePlot).data
            assert soc["t"] == expected.time_of(expected.points[row]).tolist()
            steps = expected.cycle_of(point)["steps"]
            assert f"cycle {point.pair[2][6:].split('(')[0]} ×" in app.query_one(PointInfo).text
            assert f"{steps} steps)" in app.query_one(PointInfo).text


@sync
async def test_objective_switch_reruns(study, expected, tmp_path):
    tco = study.run(objective="tco")
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot, "energy")
        await pilot.press("o")
        await wait_done(pilot, "tco")
        assert app.objective.name == "tco"
        assert "objective tco" in str(app.query_one("#status").render())
        assert_table_matches(app.query_one(SweepTable), tco)
        await pilot.press("o")
        await wait_done(pilot, "energy_cs")
        assert app.query_one(SweepTable).row_count == len(expected.points)
        await pilot.press("o")
        await wait_done(pilot, "energy")
        assert_table_matches(app.query_one(SweepTable), expected)


@sync
async def test_gamma_grid_dialog(tmp_path):
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        await pilot.press("g")
        await pilot.pause(0.1)
        dialog_input = app.screen.query_one("#gamma")
        assert dialog_input.value == "0:0.25:1"
        dialog_input.value = ""
        await pilot.press(*"0.5:0.25:1", "enter")
        await wait_for(pilot, lambda: app.state == "done" and app.gamma == [0.5, 0.75, 1.0])
        await wait_done(pilot)
        table = app.query_one(SweepTable)
        assert table.row_count == 6
        assert sorted({p.gamma for p in table.points.values()}) == [0.5, 0.75, 1.0]
    assert parse_grid("0:0.5:1") == [0.0, 0.5, 1.0]
    with pytest.raises(ValueError):
        parse_grid("1:0.1:0")


@sync
async def test_q_in_a_text_field_types_a_q(tmp_path):
    """q quits from the table, but where a path or a grid is typed it is a letter."""
    app = HessApp(None, out_dir=tmp_path, roots=[REPO / "tests" / "data"])
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.1)
        field = app.screen.query_one(Input)
        field.focus()
        await pilot.press(*"quick.hess")
        assert app.is_running
        assert field.value == "quick.hess"
        field.blur()
        await pilot.press("q")
        await pilot.pause(0.1)
        assert not app.is_running


@sync
async def test_outputs_from_the_keys(expected, tmp_path):
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        await pilot.press("e")
        data = json.loads((tmp_path / "short_study_energy.json").read_text())
        best = expected.optimum(expected.pairs()[0])
        assert data["pairs"][0]["optimum"]["gamma"] == best.gamma
        assert data["pairs"][0]["optimum"]["J_E_kWh"] == pytest.approx(
            best.metrics["J_E_kWh"], rel=1e-9)
        await pilot.press("down")
        await pilot.press("w")
        point_file = tmp_path / "short_study_NCA_M35A-NMC_VTC4_gamma_0.25.rrd"
        await wait_for(pilot, lambda: app.last_output == point_file)
        await pilot.press("W")
        await wait_for(pilot, lambda: app.last_output == tmp_path / "short_study_energy.rrd")
        await pilot.press("f")
        await wait_for(pilot, lambda: app.last_output == tmp_path / "short_study_figures")
    from rerun.chunk import RrdReader

    designs = {c.entity_path.rsplit("/", 1)[0] for c in RrdReader(point_file).stream()
               if c.entity_path.startswith("/pair/")}
    assert designs == {"/pair/NCA_M35A-NMC_VTC4/gamma_0.25"}
    sweep = {c.entity_path for c in RrdReader(tmp_path / "short_study_energy.rrd").stream()}
    assert sum(e.endswith("/info") for e in sweep) == len(expected.points)
    figs = sorted(p.name for p in (tmp_path / "short_study_figures").iterdir())
    assert figs == sorted(f"{n}.{ext}" for n in ("fig4_energy_breakdown", "fig5_density",
                                                 "fig_tco") for ext in ("png", "svg"))


@sync
async def test_a_dialog_over_a_running_sweep_and_restarts(expected, tmp_path):
    """The sweep fills the study screen under a modal screen; `r` twice restarts it: the
    superseded runs' threads stop, and the table is the last run's."""
    app = HessApp(str(SHORT), out_dir=tmp_path, chunk=1, auto_run=False)
    async with app.run_test(size=SIZE) as pilot:
        await wait_for(pilot, lambda: app.state == "loaded")
        await pilot.press("s")  # the source view
        app.action_run()  # a run under it (as a reload on save starts one)
        await wait_for(pilot, lambda: app.state == "done")
        assert isinstance(app.screen, SourceView)
        await pilot.press("escape")
        assert_table_matches(app.query_one(SweepTable), expected)
        await pilot.press("r", "r")
        await wait_done(pilot)
        assert_table_matches(app.query_one(SweepTable), expected)
        assert app.stream_log == list(range(1, len(expected.points) + 1))
        await wait_for(pilot, lambda: not any(t.name == "hess-sweep"
                                              for t in threading.enumerate()), timeout=10)


BROKEN_LINE = "  Vehicles.Model3Glidr car;"


def write_broken(folder: Path) -> Path:
    text = SHORT.read_text().replace("  Vehicles.Model3Glider car;", BROKEN_LINE)
    path = folder / "broken.hess"
    path.write_text(text)
    return path


@sync
async def test_broken_file_shows_errors_and_follows_edits(tmp_path):
    path = write_broken(tmp_path)
    line = next(i for i, t in enumerate(path.read_text().splitlines(), 1) if t == BROKEN_LINE)
    app = HessApp(str(path), out_dir=tmp_path, poll_interval=0.1)
    async with app.run_test(size=SIZE) as pilot:
        await wait_for(pilot, lambda: app.state == "error")
        panel = app.query_one(ErrorPanel)
        assert panel.has_class("shown")
        assert f"{path}:{line}:3: error: 'Vehicles' has no class 'Model3Glidr'" in panel.text
        assert BROKEN_LINE.strip() in panel.text and "^~~~" in panel.text
        assert "did you mean 'Model3Glider'?" in panel.text
        assert "1 problem" in panel.border_title
        # edit the file "in an editor": the app notices and checks it again
        text = path.read_text().replace(BROKEN_LINE, "  Vehicles.Model3Glider car;")
        text = text.replace("Cycles.WLTC3bLow cycle;", "Cycles.WLTC3bLw cycle;")
        path.write_text(text)
        os.utime(path, ns=(time.time_ns(), time.time_ns() + 10**9))
        await wait_for(pilot, lambda: "WLTC3bLw" in panel.text)
        assert app.state == "error" and "has no class 'WLTC3bLw'" in panel.text
        assert "Model3Glidr" not in panel.text


@sync
async def test_reloads_and_reruns_when_the_file_changes(tmp_path):
    app = HessApp(str(SHORT), out_dir=tmp_path, poll_interval=0.1)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        first = app.results
        assert str(SHORT) in app._watched
        assert any(p.endswith("SemiActiveHESS.hess") for p in app._watched)  # library files too
        app._watched[str(SHORT)] = -1  # as if the file had been saved since it was read
        await wait_for(pilot, lambda: app.results is not first)
        await wait_done(pilot)
        assert app.query_one(SweepTable).row_count == 10


@sync
async def test_a_value_edit_shows_new_results_at_once(tmp_path, monkeypatch):
    """A cell's resistance edited in an editor (on a copy of the library): the table shows the
    new results within 1.5 s of the save, without recompiling (issue 12), and they are the
    API's for the edited file; the other pair's designs are read back (solve/reuse)."""
    monkeypatch.setattr(reuse, "database_path", lambda: tmp_path / "solved.sqlite3")
    monkeypatch.delenv("HESS_NO_RESULT_CACHE", raising=False)
    work = tmp_path / "work"
    work.mkdir()
    shutil.copy(SHORT, work / "short_study.hess")
    shutil.copytree(REPO / "models" / "HESS", work / "HESS")
    cell = work / "HESS" / "Cells" / "NMC_VTC4.hess"
    app = HessApp(str(work / "short_study.hess"), out_dir=tmp_path)  # the default polling
    async with app.run_test(size=SIZE) as pilot:
        await wait_for(pilot, lambda: app.state == "done", timeout=300)  # may compile
        first = app.results
        cell.write_text(cell.read_text().replace("R25 = 0.020 [Ohm]", "R25 = 0.030 [Ohm]"))
        saved = time.perf_counter()
        await wait_for(pilot, lambda: app.results is not first and app.state == "done")
        shown = time.perf_counter() - saved
        print(f"\nvalue edit -> table refreshed in {shown:.2f} s")
        assert first.reused == 0 and app.results.reused == 4  # LTO's γ = 0.25 … 1
        text = str(app.main.query_one("#progress-text", Label).render())
        assert "(4 read back: solved before)" in text
        # which kernel solved the other 4 (HESS_NO_LANES in tests: a chunk is small anyway)
        assert text.endswith(" · kernel: scalar 4 design runs"), text
        edited = hessdsl.load(work / "short_study.hess").run()
        assert_table_matches(app.query_one(SweepTable), edited)
        nmc = [p for p in edited.points if "NMC_VTC4" in p.pair and p.feasible]
        before = {p.gamma: p.metrics["J_E_kWh"] for p in first.points
                  if "NMC_VTC4" in p.pair and p.feasible}
        assert nmc and all(p.metrics["J_E_kWh"] > before[p.gamma] for p in nmc if p.gamma in before)
        # 1.5 s is the goal (0.9 s on a quiet machine); a shared CI machine gets 3x
        assert shown <= 3 * 1.5


@sync
async def test_picker_opens_a_study(tmp_path):
    roots = [REPO / "tests" / "data"]
    app = HessApp(None, out_dir=tmp_path, roots=roots)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.1)
        assert isinstance(app.screen, StudyPicker)
        assert SHORT in app.screen.studies
        assert all(p.suffix == ".hess" for p in app.screen.studies)
        app.screen.query_one("#studies").highlighted = app.screen.studies.index(SHORT)
        await pilot.press("enter")
        await wait_done(pilot)
        assert app.path == str(SHORT)
        assert app.query_one(SweepTable).row_count == 10


def test_decimated_traces_keep_every_peak():
    """A 9000-step trace drawn in at most 600 samples: each run of samples as its least and
    largest value in the order they occur (checked run by run), so a one-step spike is drawn;
    a short trace as it is, a missing pack's NaN as NaN."""
    n, limit = 9001, 600
    t = np.arange(n, dtype=float)
    power = np.sin(t / 50.0)
    power[4321], power[777] = 7.5, -3.25  # one-step peaks that every 15th sample skips
    gone = np.full(n, np.nan)
    times, drawn, none = decimate(t, power, gone, limit=limit)
    assert len(times) == len(drawn) == len(none) <= limit
    assert drawn.max() == 7.5 and drawn.min() == -3.25
    assert np.all(np.diff(times) >= 0) and times[0] == 0.0 and times[-1] == n - 1
    assert np.isnan(none).all()
    size = int(np.ceil(n / (limit // 2)))
    for r, start in enumerate(range(0, n, size)):
        run = power[start:start + size]
        order = sorted((int(np.argmin(run)), int(np.argmax(run))))
        assert list(drawn[2 * r:2 * r + 2]) == [run[order[0]], run[order[1]]]
        assert list(times[2 * r:2 * r + 2]) == [start, min(start + size, n) - 1]
    short = np.linspace(0.0, 1.0, limit)
    kept = decimate(short, short, limit=limit)
    assert len(kept) == 2 and kept[0] is short and kept[1] is short


# -- snapshots ----------------------------------------------------------------------------------

class _SnapshotsHere(pytest_textual_snapshot.SVGImageExtension):
    """Keep the snapshot files in tests/snapshots/<test module>/."""

    @classmethod
    def dirname(cls, *, test_location) -> str:
        return str(Path(test_location.filepath).parent / "snapshots" / test_location.basename)


@pytest.fixture
def snap_compare(snapshot, request, monkeypatch):
    monkeypatch.setattr(pytest_textual_snapshot, "SVGImageExtension", _SnapshotsHere)
    return pytest_textual_snapshot.snap_compare.__wrapped__(snapshot, request)


def test_snapshot_main_screen(snap_compare, monkeypatch):
    monkeypatch.chdir(REPO)

    async def finish_and_select(pilot):
        await wait_done(pilot)
        await pilot.press("down")
        await pilot.pause(0.3)
        # the rows of the run's end come in one batch: the table measures their columns when
        # the app is next idle, which a loaded machine may not reach within the pause
        await pilot.pause()

    app = HessApp("tests/data/short_study.hess", show_timing=False, poll_interval=3600)
    assert snap_compare(app, terminal_size=SIZE, run_before=finish_and_select)


def test_snapshot_error_panel(snap_compare, tmp_path, monkeypatch):
    write_broken(tmp_path)
    monkeypatch.chdir(tmp_path)

    async def wait_error(pilot):
        await wait_for(pilot, lambda: pilot.app.state == "error")
        await pilot.pause(0.3)

    app = HessApp("broken.hess", show_timing=False, poll_interval=3600)
    assert snap_compare(app, terminal_size=(120, 30), run_before=wait_error)


def test_snapshot_study_picker(snap_compare, tmp_path, monkeypatch):
    for name in ("fleet_study.hess", "short_study.hess"):
        shutil.copy(SHORT, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    app = HessApp(None, roots=[tmp_path], poll_interval=3600)
    assert snap_compare(app, terminal_size=(100, 20))


def test_hess_tui_command_passes_its_options(monkeypatch, tmp_path):
    from hessdsl import cli
    from hessdsl.views import tui

    seen = {}
    monkeypatch.setattr(tui, "run_tui", lambda path, **kw: seen.update(path=path, **kw) or 0)
    assert cli.main(["tui", str(SHORT), "--gamma", "0:0.5:1", "--objective", "tco",
                     "--out", str(tmp_path)]) == 0
    assert seen == {"path": str(SHORT), "gamma": [0.0, 0.5, 1.0], "objective": "tco",
                    "lib_paths": [], "out_dir": str(tmp_path), "study_name": None}
    assert cli.main(["tui", str(SHORT), "--name", "ShortStudy"]) == 0
    assert seen["study_name"] == "ShortStudy"
    assert cli.main(["tui"]) == 0 and seen["path"] is None  # the picker


# -- the app never blocks -------------------------------------------------------------------------

PAPER = REPO / "models" / "paper_study.hess"
# the paper study over 20 cycles: its energy sweep (about 0.3 s over 5 cycles since the
# interior minimiser) would otherwise end before the test sees it running
LONG_PAPER = REPO / "tests" / "data" / "tui" / "long_paper.hess"


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_quit_during_a_paper_sweep_exits_at_once(objective, tmp_path, monkeypatch):
    """`q` in the middle of the full paper sweep (over 20 cycles): the app is gone in 0.3 s,
    without waiting for the solver's running chunk (issue 12: it used to take 2.5 s,
    6.6-8.9 s with _cs)."""
    monkeypatch.setenv("HESS_NO_RESULT_CACHE", "1")  # a sweep that solves: none read back
    pressed = {}

    async def quit_mid_sweep():
        app = HessApp(str(LONG_PAPER), objective=objective, out_dir=tmp_path,
                      poll_interval=3600)
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(pilot, lambda: app.state == "running", timeout=120)
            # the first chunk (one design) streamed: the solver thread is inside the next
            # (a fixed pause let the whole energy sweep, ~0.5 s, end first under load)
            await wait_for(pilot, lambda: len(app.stream_log) >= 1, timeout=120)
            assert len(app.stream_log) < app.study.total_points  # still running
            pressed["at"] = time.perf_counter()
            # the key as the terminal sends it (pilot.press would then wait up to 2 s for
            # the process to go idle, which it is not while the solver thread works on)
            app.post_message(events.Key("q", "q"))
            while app.is_running and time.perf_counter() - pressed["at"] < 10:
                await asyncio.sleep(0.002)
            pressed["closed"] = time.perf_counter()
            assert not app.is_running  # closed by q, not by the end of run_test
        pressed["points"] = len(app.stream_log)

    asyncio.run(quit_mid_sweep())
    gone = time.perf_counter()  # asyncio.run has shut its thread pool down too
    print(f"{objective}: app closed {pressed['closed'] - pressed['at']:.3f} s and the event "
          f"loop {gone - pressed['at']:.3f} s after q ({pressed['points']} points in)")
    assert gone - pressed["at"] <= 0.3


@sync
async def test_the_app_shortens_the_interpreters_switch_interval_while_it_runs(tmp_path):
    """The sweep thread gets the interpreter back from the event loop within 0.2 ms (see
    runner.SWITCH_INTERVAL_S); the process's own interval is back once the app has exited."""
    before = sys.getswitchinterval()
    app = HessApp(str(SHORT), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        assert sys.getswitchinterval() == pytest.approx(SWITCH_INTERVAL_S)
    assert sys.getswitchinterval() == before


@sync
async def test_a_store_that_gains_energy_shows_its_throughput_efficiency(tmp_path):
    """TightLimits' high-energy pack ends net charged at γ* = 0.1: the sweep table shows its
    throughput efficiency, marked, where Table IV's ratio E_t/E_ec is above 1 (as the CLI's
    table does), and the ratio where it is one."""
    tight = REPO / "tests" / "data" / "interior" / "tight.hess"
    app = HessApp(str(tight), out_dir=tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await wait_done(pilot)
        table = app.query_one(SweepTable)
        marked = 0
        for p in (p for p in app.results.points if p.feasible):
            row, e = cells(table, p), efficiencies(p)
            for s in ("he", "hp"):
                through = not 0 < e[f"eff_{s}"] <= 1
                value = e[f"eff_through_{s}"] if through else e[f"eff_{s}"]
                assert str(row[f"eff_{s}"]) == f"{value:.4f}" + ("†" if through else "")
                marked += through
        assert marked  # γ* = 0.1 at least
