"""The terminal user interface (`hess tui`), built with Textual."""

from __future__ import annotations


def run_tui(path: str | None = None, **options) -> int:
    """Run the app on ``path`` (or the study picker); returns an exit code."""
    from hessdsl.views.tui.app import HessApp  # textual: heavy, only when the TUI starts

    HessApp(path, **options).run()
    return 0
