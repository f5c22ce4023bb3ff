"""Every syntax error of a file in one pass: the parser recovers after each error (a missing
';' is inserted, a broken statement is dropped up to its ';'), so `hess check` lists them all,
each located, without cascades of follow-on errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from hessdsl import cli
from hessdsl.diagnostics import HessError
from hessdsl.lang.parser import parse
from hessdsl.lang.syntax_errors import MAX_SYNTAX_ERRORS

DATA = Path(__file__).resolve().parent / "data" / "editor"


def errors(text: str) -> list[tuple[int, int, str]]:
    with pytest.raises(HessError) as info:
        parse(text, "t.hess")
    return [(d.span.line, d.span.column, d.message) for d in info.value.diagnostics]


def test_hess_check_lists_the_three_syntax_errors_of_a_file(capsys):
    path = DATA / "three_typos.hess"
    assert cli.main(["check", str(path)]) == 1
    err = capsys.readouterr().err
    headers = [ln for ln in err.splitlines() if not ln.startswith("  ")]
    assert headers == [
        f"{path}:3:43: error: expected ';' at the end of the statement",
        f"{path}:4:26: error: unexpected '\"cells in parallel\"'",
        f"{path}:9:7: error: unexpected character '$'",
    ], err
    assert "Traceback" not in err


def test_the_first_error_is_reported_as_without_recovery():
    text = "model M\n  Real x;\nequation\n  x = (1 + 2;\nend M;\n"
    assert errors(text) == [(4, 13, "unexpected ';'")]


def test_a_missing_semicolon_is_inserted_and_the_next_line_parses():
    text = ("model M\n  parameter Real a = 1\n  parameter Real b = 2\n"
            "  parameter Real c = 3;\nend M;\n")
    assert errors(text) == [(2, 23, "expected ';' at the end of the statement"),
                            (3, 23, "expected ';' at the end of the statement")]


def test_a_broken_statement_reports_once_and_the_rest_of_the_class_is_checked():
    text = ("model M\n  Real x;\nequation\n  x = (1 + 2) 3 4 5;\n  x = 1 + ;\n"
            "  connect(a b);\nend M;\n")
    assert [e[0] for e in errors(text)] == [4, 5, 6]


def test_errors_in_several_classes_and_sections():
    text = ("model A\n  Real 1x;\nend A;\n\nmodel B\n  parameter Real p = ;\n"
            "initial equation\n  p = = 2;\nend B;\n")
    assert [e[0] for e in errors(text)] == [2, 6, 8]


def test_an_unclosed_string_skips_its_line_only():
    text = 'model M "oops\n  Real x;\n  Real 2;\nend M;\n'
    assert [(line, msg) for line, _, msg in errors(text)] == [
        (1, "unexpected character '\"'"), (3, "unexpected '2'")]


def test_end_of_file_inside_a_class_after_an_error():
    text = "model M\n  Real x = (;\n"
    assert [(line, msg) for line, _, msg in errors(text)] == [
        (2, "unexpected ';'"), (2, "unexpected end of file")]


def test_the_number_of_reported_errors_is_bounded():
    text = "model M\n" + "  Real 1;\n" * (MAX_SYNTAX_ERRORS + 20) + "end M;\n"
    found = errors(text)
    assert len(found) == MAX_SYNTAX_ERRORS
    with pytest.raises(HessError) as info:
        parse(text, "t.hess")
    assert "20 more syntax errors not shown" in info.value.diagnostics[-1].hints[-1]
