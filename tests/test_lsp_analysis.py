"""The language server's answers in process: at every few columns of every shipped file, and
of broken versions of them as the user types, hover, definition and completion answer or say
nothing — never raise (an exception would be a silent failure in the editor)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hessdsl.diagnostics import Span
from hessdsl.lsp.analysis import Workspace, complete, definition, fixes, hover, symbols

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "models").rglob("*.hess")) + sorted((REPO / "examples").rglob("*.hess"))
EDITS = ("  hess.", "  sweep hess.hp.", "  Real q(", "  extends ", "  x = 1 [k", "  Cells.", "")


@pytest.fixture(scope="module")
def workspace():
    return Workspace()


def ask_everywhere(analysis, step: int) -> int:
    answered = 0
    lines = analysis.text.splitlines()
    for n, line in enumerate(lines, 1):
        for column in range(1, len(line) + 2, step):
            for ask in (hover, definition, complete):
                answered += ask(analysis, (n, column)) not in (None, [])
        fixes(analysis, Span(analysis.path, n, 1, n, len(line) + 1))
    symbols(analysis)
    return answered


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_queries_never_raise_on_shipped_files_and_while_typing(workspace, path):
    key = str(path.resolve())
    text = path.read_text(encoding="utf-8")
    workspace.buffers[key] = text
    analysis = workspace.analyse(key)
    assert analysis.diagnostics == [] and analysis.model is not None
    assert ask_everywhere(analysis, 13) > 0
    lines = text.splitlines()
    for k, edit in enumerate(EDITS):  # a broken buffer: answers from the last good parse
        at = (k * 7) % len(lines)
        typed = lines[:at] + ([edit] if edit else []) + lines[at + (0 if edit else 1):]
        workspace.buffers[key] = "\n".join(typed) + "\n"
        ask_everywhere(workspace.analyse(key), 17)
    del workspace.buffers[key]
