"""Draw docs/img/tui.svg: `hess tui` on tests/data/short_study.hess once its sweep is done,
with the best design of the first pair selected (run it again when the screen changes).

    python docs/tui_screenshot.py
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path

from hessdsl.views.tui.app import HessApp

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "tests" / "data" / "short_study.hess"
OUT = ROOT / "docs" / "img" / "tui.svg"


async def draw() -> str:
    with tempfile.TemporaryDirectory() as out_dir:
        app = HessApp(str(STUDY), out_dir=out_dir, show_timing=False)
        async with app.run_test(size=(140, 44)) as pilot:
            while app.state not in ("done", "error"):
                await pilot.pause(0.1)
            await pilot.pause(0.5)  # the plots are drawn after the last point
            return app.export_screenshot(title="hess tui")


def main() -> None:
    OUT.write_text(asyncio.run(draw()), encoding="utf-8")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
