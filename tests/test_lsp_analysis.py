"""The language server's answers in process: at every few columns of every shipped file, and
of broken versions of them as the user types, hover, definition and completion answer or say
nothing — never raise (an exception would be a silent failure in the editor)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hessdsl.diagnostics import Span
from hessdsl.lsp.analysis import Workspace
from hessdsl.lsp.completion import complete
from hessdsl.lsp.lookup import definition, hover
from hessdsl.lsp.outline import fixes, symbols

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "models").rglob("*.hess")) + sorted((REPO / "examples").rglob("*.hess"))
EDITS = ("  hess.", "  sweep hess.hp.", "  Real q(", "  extends ", "  x = 1 [k", "  Cells.", "")


@pytest.fixture(scope="module")
def workspace():
    return Workspace()


def ask(analysis, lines: range | None = None) -> int:
    """Hover and definition at the start of every name, completion at its end, a quick fix
    per line; the number of answers."""
    answered = 0
    text = analysis.text.splitlines()
    for n in lines or range(1, len(text) + 1):
        if not 1 <= n <= len(text):
            continue
        for m in re.finditer(r"[A-Za-z_]\w*", text[n - 1]):
            answered += hover(analysis, (n, m.start() + 1)) is not None
            answered += definition(analysis, (n, m.start() + 1)) is not None
            answered += bool(complete(analysis, (n, m.end() + 1)))
        fixes(analysis, Span(analysis.path, n, 1, n, len(text[n - 1]) + 1))
    symbols(analysis)
    return answered


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_queries_never_raise_on_shipped_files_and_while_typing(workspace, path):
    key = str(path.resolve())
    text = path.read_text(encoding="utf-8")
    workspace.buffers[key] = text
    analysis = workspace.analyse(key)
    assert analysis.diagnostics == [] and analysis.model is not None
    assert ask(analysis) > 0
    lines = text.splitlines()
    for k, edit in enumerate(EDITS):  # a broken buffer: answers from the last good parse
        at = (k * 7) % len(lines)
        typed = lines[:at] + ([edit] if edit else []) + lines[at + (0 if edit else 1):]
        workspace.buffers[key] = "\n".join(typed) + "\n"
        broken = workspace.analyse(key)
        for column in range(1, len(edit) + 2):
            complete(broken, (at + 1, column))
        ask(broken, range(at, at + 3))
    del workspace.buffers[key]


MODELS = REPO / "models" / "HESS"


def analysed(workspace, path: Path, text: str | None = None):
    key = str(path.resolve())
    workspace.buffers[key] = path.read_text(encoding="utf-8")
    workspace.analyse(key)  # the file as saved parses: the model to answer from
    if text is not None:
        workspace.buffers[key] = text
    analysis = workspace.analyse(key)
    del workspace.buffers[key]
    return analysis


def position(text: str, needle: str, offset: int = 0) -> tuple[int, int]:
    for n, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return n, line.index(needle) + 1 + offset
    raise AssertionError(needle)


def test_definition_of_an_extends_target_and_a_type(workspace):
    cell = MODELS / "Cells" / "NMC_VTC4.hess"
    analysis = analysed(workspace, cell)
    loc = definition(analysis, position(analysis.text, "GenericCell("))
    assert Path(loc.path).name == "GenericCell.hess" and loc.span.line == position(
        (MODELS / "Cells" / "GenericCell.hess").read_text(), "model GenericCell")[0]
    pack = analysed(workspace, MODELS / "Packs" / "Pack.hess")
    loc = definition(pack, position(pack.text, "Voltage V_design"))
    assert Path(loc.path).name == "Units.hess"
    assert "Voltage" in (MODELS / "Units.hess").read_text().splitlines()[loc.span.line - 1]


def test_completion_in_equations_extends_and_attributes(workspace):
    pack = MODELS / "Packs" / "Pack.hess"
    text = pack.read_text(encoding="utf-8")
    typed = text.replace("  P = V*I;", "  P = V*I*cell.")
    got = {c.label: c.kind for c in complete(analysed(workspace, pack, typed),
                                             position(typed, "V*I*cell.", 9))}
    assert {"V", "I", "Q", "V_max"} <= set(got) and got["V"] == "variable"
    typed = text.replace("  P = V*I;", "  P = V*I*")
    got = {c.label: c.kind for c in complete(analysed(workspace, pack, typed),
                                             position(typed, "V*I*", 4))}
    assert {"Ns", "Np", "cell", "sqrt", "der"} <= set(got) and got["cell"] == "component"
    typed = text.replace("  Resistance R \"internal resistance (informational)\";",
                         "  Resistance R(st")
    got = {c.label for c in complete(analysed(workspace, pack, typed),
                                     position(typed, "R(st", 2))}
    assert {"start", "min", "max", "unit"} <= got
    typed = text.replace("  Resistance R \"internal resistance (informational)\";",
                         "  extends ")
    got = {c.label for c in complete(analysed(workspace, pack, typed),
                                     position(typed, "extends ", 8))}
    assert {"Cells", "Real", "Pack"} <= got


def test_queries_about_a_class_whose_file_is_broken_say_nothing(tmp_path):
    """`Broken.` typed where Broken.hess does not define Broken: completion, hover and the
    outline answer nothing instead of raising, at every ask (a lookup of a broken file raises
    its error each time)."""
    (tmp_path / "Broken.hess").write_text("model Other\nend Other;\n", encoding="utf-8")
    path = tmp_path / "m.hess"
    saved = "model M\n  Real x;\nequation\n  x = 1;\nend M;\n"
    path.write_text(saved, encoding="utf-8")
    typed = saved + "model N\n  extends Broken.\n"  # outside M: looked up from the roots
    analysis = analysed(Workspace(), path, typed)
    for _ in range(2):
        assert complete(analysis, position(typed, "Broken.", 7)) == []
        hover(analysis, position(typed, "Broken."))
        definition(analysis, position(typed, "Broken."))
        symbols(analysis)


def test_a_quick_fix_for_a_misspelt_keyword(workspace, tmp_path):
    path = tmp_path / "m.hess"
    path.write_text("model M\n  paramter Real a = 1;\nend M;\n", encoding="utf-8")
    key = str(path.resolve())
    workspace.buffers[key] = path.read_text()
    analysis = workspace.analyse(key)
    (fix,) = fixes(analysis, Span(key, 2, 1, 2, 10))
    assert (fix.new_text, fix.span.line, fix.span.column, fix.span.end_column) == (
        "parameter", 2, 3, 11)
    del workspace.buffers[key]


def test_hover_a_class_sweep_item_and_a_function(workspace):
    study = REPO / "models" / "paper_study.hess"
    analysis = analysed(workspace, study)
    found = hover(analysis, position(analysis.text, "Cells.LTO32140", 7))
    assert found.markdown.startswith("**model** `HESS.Cells.LTO32140`")
    pack = analysed(workspace, MODELS / "Packs" / "Pack.hess")
    assert hover(pack, position(pack.text, "ceil(")).markdown == "built-in function `ceil()`"
