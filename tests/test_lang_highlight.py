"""Highlighting .hess: the Pygments lexer (keywords from the grammar, registered as the `hess`
plugin lexer), `hess check` on a colour terminal, the TUI's error panel and source view."""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from pygments.token import Comment, Error, Keyword, Name, Number, Operator, Punctuation, String

from hessdsl import cli
from hessdsl.lang.grammar import lark_parser
from hessdsl.lang.highlight import HessLexer, grammar_keywords

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "models").rglob("*.hess")) + sorted((REPO / "examples").rglob("*.hess"))
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def tokens(text: str) -> list[tuple[object, str]]:
    return [(t, v) for t, v in HessLexer().get_tokens(text) if v.strip()]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_file_lexes_without_errors_and_round_trips(path):
    text = path.read_text(encoding="utf-8")
    toks = list(HessLexer().get_tokens(text))
    assert "".join(v for _, v in toks) == text
    assert [v for t, v in toks if t is Error] == []


def test_every_keyword_of_the_grammar_is_highlighted_as_one():
    literal = {t.pattern.value for t in lark_parser().terminals
               if t.pattern.type == "str" and t.pattern.value.isidentifier()}
    assert set(grammar_keywords()) == literal
    for word in literal:
        (kind, value), = tokens(word)
        assert value == word and (kind in Keyword or kind in Operator.Word), word


def test_a_declaration_is_split_into_its_kinds_of_token():
    assert tokens('parameter Real E = 60 [kW*h] "energy"; // note') == [
        (Keyword.Reserved, "parameter"), (Keyword.Type, "Real"), (Name, "E"),
        (Operator, "="), (Number, "60"), (String.Symbol, "[kW*h]"),
        (String.Double, '"energy"'), (Punctuation, ";"), (Comment.Single, "// note")]
    assert tokens("model")[0][0] is Keyword.Declaration
    assert tokens("x = der(y) and not true;")[2] == (Name.Builtin, "der")
    assert (Keyword.Constant, "true") in tokens("x = true;")


def test_the_plugin_entry_point_names_the_lexer_and_pygmentize_uses_it():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    target = meta["project"]["entry-points"]["pygments.lexers"]["hess"]
    module, _, cls = target.partition(":")
    assert getattr(__import__(module, fromlist=[cls]), cls) is HessLexer
    proc = subprocess.run([sys.executable, "-m", "pygments", "-x", "-l",
                           f"{REPO / 'hessdsl/lang/highlight.py'}:HessLexer", "-f", "html",
                           str(REPO / "models" / "paper_study.hess")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert '<span class="kd">study</span>' in proc.stdout


def test_hess_check_highlights_the_source_line_on_a_colour_terminal(monkeypatch, capsys):
    path = REPO / "tests" / "data" / "editor" / "three_typos.hess"
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm-256color")
    assert cli.main(["check", str(path)]) == 1
    coloured = capsys.readouterr().err
    assert ANSI.search(coloured)
    monkeypatch.setenv("NO_COLOR", "1")
    assert cli.main(["check", str(path)]) == 1
    plain = capsys.readouterr().err
    assert not ANSI.search(plain)
    assert ANSI.sub("", coloured) == plain  # colour only: every caret stays in its column


def test_tui_error_panel_and_source_view_are_highlighted(tmp_path):
    from hessdsl.views.tui.app import HessApp
    from hessdsl.views.tui.screens import SourceView
    from hessdsl.views.tui.widgets import ErrorPanel

    broken = tmp_path / "broken.hess"
    broken.write_text("model M\n  parameter Real a = 1\n  Real x;\nend M;\n", encoding="utf-8")

    async def run():
        app = HessApp(str(broken), out_dir=tmp_path, poll_interval=0.1)
        async with app.run_test(size=(120, 40)) as pilot:
            while app.state != "error":
                await pilot.pause(0.05)
            text = app.query_one(ErrorPanel).query_one("#error-text").render()
            line = next(i for i, ln in enumerate(text.plain.splitlines())
                        if "parameter Real a" in ln)
            start = sum(len(ln) + 1 for ln in text.plain.splitlines()[:line])
            styled = [s for s in text.spans if start <= s.start < start + 30 and s.style]
            assert styled, "the quoted source line is not highlighted"
            await pilot.press("s")
            await pilot.pause(0.1)
            assert isinstance(app.screen, SourceView)
            syntax = app.screen.query_one("#source").content
            assert syntax.code == broken.read_text() and syntax.line_numbers
            assert isinstance(syntax.lexer, HessLexer)
            assert ">parameter<" in app.export_screenshot()  # drawn on the screen
            await pilot.press("escape")
            await pilot.pause(0.05)
            assert not isinstance(app.screen, SourceView)

    asyncio.run(asyncio.wait_for(run(), 60))
