"""How fast `hess tui` answers, on the paper study (3 pairs × 101 γ × 9000 steps).

    python benchmarks/tui_latency.py [--objective energy] [--edits 2] [--none-read-back]

* ``q`` pressed during the sweep: seconds until the app has closed (issue 12: ≤ 0.3 s);
* a value edit of a cell parameter (``R25`` of the copied NMC_VTC4 cell, as an editor saves
  it): seconds from the save to the first refreshed row and to the whole refreshed table
  (issue 12: ≤ 1.5 s). The designs an edit leaves unchanged (the other pairs') are read back
  from a store of this run's own (solve/reuse); ``--none-read-back`` turns the store off.

Runs on a copy of models/ in a temporary folder (the study's folder is searched first, so
the copied library is the one used and watched).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import tempfile
import time
from pathlib import Path

from textual import events

from hessdsl.solve import reuse
from hessdsl.views.tui.app import HessApp, State

ROOT = Path(__file__).resolve().parents[1]
CELL = Path("HESS") / "Cells" / "NMC_VTC4.hess"
R25 = "R25 = 0.020 [Ohm]"


async def until(predicate, timeout: float = 300.0) -> float:
    t0 = time.perf_counter()
    while not predicate():
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError
        await asyncio.sleep(0.005)
    return time.perf_counter()


async def measure(folder: Path, objective: str, edits: int) -> None:
    # the app's own polling of the watched files, as a user meets it
    app = HessApp(str(folder / "paper_study.hess"), objective=objective, out_dir=folder)
    cell = folder / CELL
    async with app.run_test(size=(160, 50)) as pilot:
        await until(lambda: app.state == State.DONE)
        print(f"first run done: {len(app.results.points)} designs")
        current = R25
        for k in range(1, edits + 1):
            await asyncio.sleep(1.0)  # the screen idle, as when a user saves an edit
            before = app.results
            value = f"R25 = {0.020 * (1 + 0.05 * k):.4f} [Ohm]"
            cell.write_text(cell.read_text().replace(current, value))
            saved = time.perf_counter()
            first = await until(lambda b=before: app.results is not b and app.results.points)
            done = await until(lambda b=before: app.results is not b and app.state == State.DONE)
            await pilot.pause()  # the messages the run's end sent handled: the table drawn
            shown = time.perf_counter()
            print(f"edit {k} ({value}): first new row {first - saved:.2f} s, whole table "
                  f"{done - saved:.2f} s (drawn {shown - saved:.2f} s), "
                  f"{app.results.reused} of {len(app.results.points)} designs read back")
            current = value
        await until(lambda: app.state == State.DONE)
        os.environ["HESS_NO_RESULT_CACHE"] = "1"  # a sweep that solves: none read back
        app.action_run()
        await until(lambda: app.state == State.RUNNING and len(app.results.points) > 10)
        pressed = time.perf_counter()
        app.post_message(events.Key("q", "q"))
        closed = await until(lambda: not app.is_running)
        print(f"q during the sweep: app closed {closed - pressed:.3f} s later")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objective", default="energy")
    parser.add_argument("--edits", type=int, default=2)
    parser.add_argument("--none-read-back", action="store_true",
                        help="solve each edit's designs again (by default those an edit "
                             "leaves unchanged are read back, as a user's TUI does)")
    args = parser.parse_args()
    if args.none_read_back:
        os.environ["HESS_NO_RESULT_CACHE"] = "1"
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "models"
        shutil.copytree(ROOT / "models", folder)
        # a store of solved designs of this run's own: only what it solved is read back
        reuse.database_path = lambda: Path(tmp) / reuse.FILE
        assert R25 in (folder / CELL).read_text()
        asyncio.run(measure(folder, args.objective, args.edits))


if __name__ == "__main__":
    main()
