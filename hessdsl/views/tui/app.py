"""`hess tui`: open a study, watch its sweep stream in, inspect designs, write outputs.

Loading (parse, check, compile) and the sweep are Textual workers (``exclusive``: a new load
or run cancels the one before); their blocking part runs in daemon threads (see
:mod:`hessdsl.views.tui.runner`), so a cancelled or quitting app never waits for the solver.
"""

from __future__ import annotations

import sys
import traceback
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import numpy as np
from textual import work
from textual.app import App
from textual.binding import Binding
from textual.reactive import reactive
from textual.widgets import Input, TextArea

from hessdsl import __version__
from hessdsl.diagnostics import HessError, SourceCache, render_all
from hessdsl.results import export
from hessdsl.results.store import Point, Results, pair_label
from hessdsl.solve.study import Objective, Progress, Study, load, problems
from hessdsl.views.tui.runner import SWITCH_INTERVAL_S, Finished, in_daemon_thread, sweep
from hessdsl.views.tui.screens import (
    GammaDialog,
    SourceView,
    StudyPicker,
    display_path,
    grid_text,
)
from hessdsl.views.tui.study_screen import StudyScreen


class State(StrEnum):
    """Where the app is: what the keys may do and what the status line says."""

    IDLE = "idle"
    LOADING = "loading"
    LOADED = "loaded"
    RUNNING = "running"
    DONE = "done"
    ERROR = "error"


@dataclass(frozen=True)
class Failure:
    """A study that does not check: its diagnostics, rendered, and the files to watch."""

    title: str
    text: str
    watched: list[str]


class HessApp(App):
    """The study screen: status, progress, live table, sweep plots, selected design."""

    state: reactive[State] = reactive(State.IDLE, init=False)

    TITLE = "hess"
    CSS_PATH = "app.tcss"
    BINDINGS = [
        Binding("r", "run", "run"),
        Binding("o", "objective", "objective"),
        Binding("g", "gamma", "γ grid"),
        Binding("e", "export", "export JSON"),
        Binding("w", "rrd_point", ".rrd point"),
        Binding("W", "rrd_sweep", ".rrd sweep"),
        Binding("f", "figures", "figures"),
        Binding("s", "source", "source"),
        # the app handles q itself, before the focused table: a key forwarded to the table
        # waits behind its updates while a sweep streams (0.25 s on a busy machine)
        Binding("q", "quit", "quit", priority=True),
    ]

    def __init__(self, path: str | None = None, *, gamma: list[float] | None = None,
                 objective: str | None = None, lib_paths=(), out_dir: str | Path = ".",
                 chunk: int | None = None, auto_run: bool = True, poll_interval: float = 0.1,
                 show_timing: bool = True, roots: list[Path] | None = None,
                 study_name: str | None = None):
        super().__init__()
        self.roots = roots
        self.study_name = study_name  # which study of the file (None: the last one)
        self.path = path
        self.gamma = gamma
        self.objective = objective  # a name (the command line's) until a study is loaded
        self.lib_paths = tuple(lib_paths)
        self.out_dir = Path(out_dir)
        self.chunk = chunk
        self.auto_run = auto_run
        self.poll_interval = poll_interval
        self.show_timing = show_timing
        self.study = None
        self.results: Results | None = None
        self.error_text = ""
        self.progress_log: list[tuple[int, int]] = []
        self._watched: dict[str, float | None] = {}
        self.main = StudyScreen(self.point_traces, show_timing)
        self.last_output: Path | None = None
        self._solved_by: Study | None = None  # the study self.results are the run of
        self._traces: dict[tuple[int, int], dict] = {}  # (group, design) -> its traces
        self._switch_interval: float | None = None  # the interpreter's, restored on exit

    def get_default_screen(self) -> StudyScreen:
        return self.main

    @property
    def stream_log(self) -> list[int]:
        """The table's rows after each streamed point of the current run."""
        return self.main.stream_log

    def point_traces(self, point: Point) -> dict[str, np.ndarray]:
        """The time traces of a design point of the current run. The sweep keeps none (the
        paper study's would be 330 MB, written while the table waits): the selected design
        is solved again alone (Study.traces, a few ms), once per run."""
        key = (point.group, point.index)
        if key not in self._traces:
            self._traces[key] = self._solved_by.traces(point, self.results.objective)
        return self._traces[key]

    def on_ready(self) -> None:  # the study screen is composed: open the study into it
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.set_interval(self.poll_interval, self._poll_files)
        if self.path is None:
            self.push_screen(StudyPicker(self.roots), self.open)
        else:
            self.open(self.path)

    def on_unmount(self) -> None:
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)

    # -- loading ------------------------------------------------------------------------------
    def open(self, path: str | None) -> None:
        if not path:
            return
        self.path = str(path)
        self.workers.cancel_group(self, "run")
        self.state = State.LOADING
        self.sub_title = display_path(Path(self.path).resolve())
        self.main.show_status(f"loading {self.sub_title} …")
        self._load(self.path, self.gamma)

    @work(exclusive=True, group="load")
    async def _load(self, path: str, gamma) -> None:
        def produce(emit) -> None:
            try:
                # the command line's name, checked by the load; later the choice is by name
                asked = self.objective if isinstance(self.objective, str) else None
                emit(load(path, self.lib_paths, asked, gamma, self.study_name))
            except HessError as err:
                emit(self._diagnose(path, err))

        try:
            async for outcome in in_daemon_thread(produce, "hess-load"):
                if not self.is_running:  # the app is closing: its screens go away
                    return
                if isinstance(outcome, Failure):
                    self._show_failure(outcome)
                else:
                    self._loaded(outcome)
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            if not self.is_running:
                return
            self._show_failure(Failure(
                f"internal error while loading {path}",
                f"{type(err).__name__}: {err}. This is a bug; please report it.\n\n"
                + "".join(traceback.format_exception(err)), [path]))

    def _diagnose(self, path: str, err: HessError) -> Failure:
        """`hess check` diagnostics of the file (all of them), else the load error's."""
        sources = SourceCache()
        diags = list(err.diagnostics)
        watched = [path]
        try:
            found, texts = problems(path, self.lib_paths)
            sources.texts.update(texts)
            watched += list(texts)
            if found:
                diags = found + [d for d in diags if d not in found]
        except Exception:  # noqa: BLE001 - fall back to the load error alone
            pass
        n = len(diags)
        title = f"{display_path(Path(path).resolve())}: {n} problem{'s' if n != 1 else ''}"
        return Failure(title, render_all(diags, sources), watched)

    def _show_failure(self, failure: Failure) -> None:
        self._watch(failure.watched)
        self.state = State.ERROR
        self.study = None
        self.error_text = failure.text
        self.main.show_failure(failure.title, failure.text)
        self.main.show_status(
            f"{self.sub_title}: does not check — fix the file, it reloads on save")

    def _loaded(self, study: Study) -> None:
        self._watch(study.source_files())
        self.main.hide_errors()
        self.error_text = ""
        self.study = study
        # the objective chosen before a reload, if the edited study still has it
        self.objective = study.objectives().get(str(self.objective), study.objective)
        self.state = State.LOADED
        self._update_status()
        if self.auto_run:
            self.action_run()

    def _update_status(self) -> None:
        s = self.study
        if s is None:
            return
        # one cycle in full; several by name only (each design's panel gives its cycle)
        cycles = ", ".join(f"{c.name} ×{c.repeat}" + (
            f" ({c.info()['distance_km']:.1f} km, {c.intervals.n} steps)"
            if len(s.cycles) == 1 else "") for c in s.cycles)
        grid = s.gamma_grid
        self.main.show_status(
            f"{s.name} · cycle{'s' if len(s.cycles) > 1 else ''} {cycles} · objective "
            f"{self.objective} · γ {grid_text(grid)} · {s.total_points} designs")

    # -- running ------------------------------------------------------------------------------
    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        """q types a q where text is typed (a path, the γ grid) instead of quitting."""
        if action == "quit" and isinstance(self.focused, Input | TextArea):
            return False
        return True

    def action_run(self) -> None:
        if self.study is None:
            if self.path:
                self.open(self.path)
            return
        self.state = State.RUNNING
        self._run(self.study, self.objective)

    @work(exclusive=True, group="run")
    async def _run(self, study: Study, objective: Objective) -> None:
        """Stream the sweep into the screen; cancelled (quit, new run, reload), it stops
        listening at once and the solver thread stops after its chunk."""
        self.results = results = study.new_results(objective)
        self._solved_by, self._traces = study, {}
        self.progress_log = []
        self.main.start(results, study.total_points)
        self._update_status()

        def produce(emit) -> None:
            try:
                sweep(study, objective, self.chunk, emit)
            except HessError as err:
                emit(self._diagnose(study.path, err))

        try:
            async for item in in_daemon_thread(produce, "hess-sweep"):
                if not self.is_running:  # the app is closing: its screens go away
                    return
                if isinstance(item, list):  # a chunk's points
                    for point in item:
                        results.points.append(point)
                        self.main.add_point(point)
                elif isinstance(item, Progress):
                    results.reused = item.reused
                    self.progress_log.append((item.done, item.total))
                    self.main.progress(item)
                elif isinstance(item, Failure):
                    self._show_failure(item)
                elif isinstance(item, Finished):
                    results.timings, results.kernels = item.timings, item.kernels
                    self.state = State.DONE
                    self.main.finish(item.timings["solve"])
        except Exception as err:  # noqa: BLE001 - shown in the error panel, not a crash
            if not self.is_running:
                return
            self.state = State.ERROR
            self.error_text = f"{type(err).__name__}: {err}\n\n" + "".join(
                traceback.format_exception(err))
            self.main.show_failure("internal error while solving (a bug; please report it)",
                                   self.error_text)

    # -- keys ---------------------------------------------------------------------------------
    def action_objective(self) -> None:
        """The next objective of the study's registry (its topology's, then its own)."""
        if self.study is None:
            return
        names = list(self.study.objectives())
        current = str(self.objective)
        following = names[(names.index(current) + 1) % len(names)] if current in names \
            else names[0]
        self.objective = self.study.objectives()[following]
        self._update_status()
        self.notify(f"objective: {self.objective}")
        self.action_run()

    def action_source(self) -> None:
        if self.path:
            self.push_screen(SourceView(self.path))

    def action_gamma(self) -> None:
        current = grid_text(self.study.gamma_grid) if self.study is not None else ""

        def apply(values: list[float] | None) -> None:
            if values:
                self.gamma = values
                self.open(self.path)

        self.push_screen(GammaDialog(current), apply)

    def _finished_results(self) -> Results | None:
        if self.results is None or self.state != State.DONE:
            self.notify("no finished run yet: press r and wait for it", severity="warning")
            return None
        return self.results

    def _stem(self) -> str:
        return Path(self.path).stem if self.path else "study"

    def action_export(self) -> None:
        results = self._finished_results()
        if results is None:
            return
        target = self.out_dir / f"{self._stem()}_{results.objective.key}.json"
        export.write_atomic(target, export.json_text(results, __version__))
        self.notify(f"wrote {target}")

    def action_rrd_point(self) -> None:
        point = self.main.selected_point()
        if self.results is None or point is None:
            self.notify("select a design first", severity="warning")
            return
        label = pair_label(point.pair, len(point.stores))
        target = self.out_dir / f"{self._stem()}_{label}_gamma_{point.gamma:g}.rrd"
        # the point alone, with its traces as the only column of its cycle
        alone = replace(point, column=0)
        traces = {k: v[:, None] for k, v in self.point_traces(point).items()}
        self._write_rrd(replace(self.results, points=[alone], traces={point.cycle: traces}),
                        target, None, [alone])

    def action_rrd_sweep(self) -> None:
        results = self._finished_results()
        if results is None:
            return
        self._write_rrd(results, self.out_dir / f"{self._stem()}_{results.objective.key}.rrd",
                        self._solved_by, None)

    @work(thread=True, group="outputs")
    def _write_rrd(self, results: Results, target: Path, again: Study | None, points) -> None:
        """Record ``points`` (None: all) of ``results``; ``again``: the study to solve once
        more, keeping every design's traces (the sweep kept none)."""
        from hessdsl.views.rerun_log import write_recording  # rerun: heavy, on demand only

        self.call_from_thread(self.notify, f"writing {target} …")
        try:
            if again is not None:
                results = again.run(objective=results.objective, keep_traces=True)
            write_recording(results, target, points)
        except Exception as err:  # noqa: BLE001 - reported, the app keeps running
            self.call_from_thread(self.notify, f"could not write {target}: {err}",
                                  severity="error")
            return
        self.last_output = target
        self.call_from_thread(self.notify, f"wrote {target}; open it with: rerun {target}")

    def action_figures(self) -> None:
        results = self._finished_results()
        if results is None or self.study is None:
            return
        self._write_figures(self.study, results, self.out_dir / f"{self._stem()}_figures")

    @work(thread=True, group="outputs")
    def _write_figures(self, study, results: Results, folder: Path) -> None:
        from hessdsl.views.figures import write_figures  # matplotlib: heavy, on demand only

        self.call_from_thread(self.notify, "drawing the figures (and a run with a lossless "
                                           "DC-DC for Fig. 5) …")
        try:
            lossless = study.lossless().run(objective=results.objective)
            written = write_figures(results, folder, lossless)
        except Exception as err:  # noqa: BLE001 - reported, the app keeps running
            self.call_from_thread(self.notify, f"could not draw the figures: {err}",
                                  severity="error")
            return
        self.last_output = folder
        n = sum(len(v) for v in written.files.values())
        self.call_from_thread(self.notify, f"wrote {n} files to {folder}")

    # -- watching the files -------------------------------------------------------------------
    def _watch(self, paths: list[str]) -> None:
        self._watched = {p: _mtime(p) for p in dict.fromkeys(paths)}

    def _poll_files(self) -> None:
        if not self._watched or self.state == State.LOADING:
            return
        for p, seen in self._watched.items():
            if _mtime(p) != seen:
                self.notify(f"{Path(p).name} changed: reloading")
                self._watched = {}
                self.open(self.path)
                return


def _mtime(path: str) -> float | None:
    try:
        return Path(path).stat().st_mtime_ns
    except OSError:
        return None
