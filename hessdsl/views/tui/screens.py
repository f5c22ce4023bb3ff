"""Modal screens: the study picker, the γ-grid dialog and the source view."""

from __future__ import annotations

import os
import re
from pathlib import Path

from rich.syntax import Syntax
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Vertical, VerticalScroll
from textual.screen import ModalScreen, Screen
from textual.widgets import Footer, Input, Label, OptionList, Static
from textual.widgets.option_list import Option

from hessdsl.lang.highlight import HessLexer
from hessdsl.resources import stdlib_root

STUDY_DECL = re.compile(r"^\s*study\s+\w+", re.MULTILINE)
SKIP_DIRS = {".git", "__pycache__", ".venv", "venv", "node_modules", ".cache"}


def library_roots() -> list[Path]:
    """Where studies are looked for: the working folder, HESS_PATH, the standard library."""
    roots = [Path.cwd()]
    roots += [Path(p) for p in os.environ.get("HESS_PATH", "").split(os.pathsep) if p]
    try:
        roots.append(stdlib_root())
    except Exception:  # noqa: BLE001 - a broken install still lets the user type a path
        pass
    seen, out = set(), []
    for r in roots:
        r = r.resolve()
        if r.is_dir() and r not in seen:
            seen.add(r)
            out.append(r)
    return out


def find_studies(roots: list[Path], limit: int = 500) -> list[Path]:
    """.hess files under the roots that declare a study (a bounded walk)."""
    found: list[Path] = []
    for root in roots:
        for folder, dirs, files in os.walk(root):
            dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.startswith("."))
            for name in sorted(files):
                if not name.endswith(".hess"):
                    continue
                path = Path(folder) / name
                try:
                    text = path.read_text(encoding="utf-8", errors="replace")
                except OSError:
                    continue
                if STUDY_DECL.search(text) and path.resolve() not in found:
                    found.append(path.resolve())
                    if len(found) >= limit:
                        return found
    return found


def display_path(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


class StudyPicker(Screen[str]):
    """Pick a study file found under the library roots, or type a path."""

    BINDINGS = [Binding("escape", "app.quit", "quit"), Binding("q", "app.quit", "quit",
                                                               show=False)]
    DEFAULT_CSS = """
    StudyPicker { align: center middle; }
    StudyPicker > Vertical { width: 90%; max-width: 110; height: 80%; border: round $accent;
                             padding: 0 1; }
    StudyPicker OptionList { height: 1fr; }
    """

    def __init__(self, roots: list[Path] | None = None):
        super().__init__()
        self.roots = roots if roots is not None else library_roots()
        self.studies = find_studies(self.roots)

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label("Open a study  (library roots: " +
                        ", ".join(display_path(r) or "." for r in self.roots) + ")")
            yield OptionList(*[Option(display_path(p), id=str(p)) for p in self.studies],
                             id="studies")
            yield Input(placeholder="or type a path to a .hess file and press Enter",
                        id="path")
        yield Footer()

    def on_option_list_option_selected(self, event: OptionList.OptionSelected) -> None:
        self.dismiss(event.option.id)

    def on_input_submitted(self, event: Input.Submitted) -> None:
        path = event.value.strip()
        if path and Path(path).is_file():
            self.dismiss(path)
        else:
            self.notify(f"no such file: {path}", severity="error")


def parse_grid(text: str) -> list[float]:
    """'a:step:b' (inclusive), 'a,b,c' or one value; ValueError with a message otherwise."""
    text = text.strip()
    try:
        if ":" in text:
            a, step, b = (float(x) for x in text.split(":"))
            if step <= 0 or b < a:
                raise ValueError
            n = int(round((b - a) / step)) + 1
            if a + (n - 1) * step > b + 1e-9 * max(1.0, abs(b)):
                n -= 1
            values = [round(a + i * step, 12) for i in range(n)]
        else:
            values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"'{text}' is not a:step:b (step > 0) or a list a,b,c") from None
    if not values or len(values) > 100_000:
        raise ValueError(f"'{text}' gives {len(values)} values")
    if any(not 0 <= v <= 1 for v in values):
        raise ValueError("γ must lie in [0, 1]")
    return values


def grid_text(values: list[float]) -> str:
    """The shortest way to write a grid back: a:step:b when evenly spaced."""
    if len(values) > 2:
        step = values[1] - values[0]
        if step > 0 and all(abs(values[i + 1] - values[i] - step) < 1e-9
                            for i in range(len(values) - 1)):
            return f"{values[0]:g}:{step:g}:{values[-1]:g}"
    return ",".join(f"{v:g}" for v in values)


class GammaDialog(ModalScreen[list[float] | None]):
    """Edit the γ grid; Enter applies (the study is reloaded and re-run), Escape cancels."""

    BINDINGS = [Binding("escape", "cancel", "cancel")]
    DEFAULT_CSS = """
    GammaDialog { align: center middle; }
    GammaDialog > Vertical { width: 60; height: auto; border: round $accent; padding: 1 2;
                             background: $surface; }
    GammaDialog #gamma-error { color: $error; }
    """

    def __init__(self, current: str = ""):
        super().__init__()
        self.current = current

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label("γ grid  (a:step:b inclusive, or a,b,c)")
            yield Input(value=self.current, placeholder="0:0.01:1", id="gamma")
            yield Label("", id="gamma-error")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        try:
            values = parse_grid(event.value)
        except ValueError as err:
            self.query_one("#gamma-error", Label).update(str(err))
            return
        self.dismiss(values)

    def action_cancel(self) -> None:
        self.dismiss(None)


class SourceView(ModalScreen[None]):
    """The study file, highlighted, with line numbers; Escape (or s) closes it."""

    BINDINGS = [Binding("escape", "close", "close"), Binding("s", "close", "close", show=False)]
    DEFAULT_CSS = """
    SourceView { align: center middle; }
    SourceView > VerticalScroll { width: 95%; height: 90%; border: round $accent;
                                  background: $surface; }
    """

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = Path(path)

    def compose(self) -> ComposeResult:
        try:
            text = self.path.read_text(encoding="utf-8", errors="replace")
        except OSError as err:
            text = f"// cannot read {self.path}: {err.strerror}"
        with VerticalScroll() as scroll:
            scroll.border_title = display_path(self.path.resolve())
            yield Static(Syntax(text, HessLexer(), line_numbers=True, theme="ansi_dark"),
                         id="source")

    def action_close(self) -> None:
        self.dismiss(None)
