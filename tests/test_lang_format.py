"""`hess fmt`: the printer's canonical layout with the comments, blank-line groups and
descriptions of the source kept; idempotent on every shipped file and on generated programs
(with comments sprinkled in); `--check` and syntax errors as a user meets them."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_fuzz_check import SHIPPED, program

from hessdsl import cli
from hessdsl.diagnostics import HessError
from hessdsl.lang.format import WIDTH, comments, format_text
from hessdsl.lang.parser import parse

REPO = Path(__file__).resolve().parents[1]
FORMATTED = [p for p in SHIPPED if p.suffix == ".hess"] + sorted(
    (REPO / "examples").rglob("*.hess"))


def _parses(path: Path) -> bool:
    try:
        parse(path.read_text(encoding="utf-8"))
    except (HessError, UnicodeDecodeError):
        return False
    return True


CORPUS = [p for p in sorted((REPO / "tests" / "data").rglob("*.hess")) if _parses(p)]


def fmt(text: str) -> str:
    return format_text(text, "t.hess")


@pytest.mark.parametrize("path", sorted(set(FORMATTED)) + CORPUS, ids=lambda p: p.name)
def test_idempotent_and_meaning_kept_on_every_shipped_file(path):
    text = path.read_text(encoding="utf-8")
    once = fmt(text)
    assert fmt(once) == once
    assert parse(once) == parse(text)
    assert Counter(c.text for c in comments(once)) == Counter(c.text for c in comments(text))
    assert all(len(line) <= WIDTH or '"' in line for line in once.splitlines())


def test_comments_blank_lines_and_descriptions_are_kept():
    text = """// header

import HESS.*; // the library

model M "a model"   // trailing after the header
  // about a
  parameter Real a = 1 "first";   // after a

  /* a block
     comment */
  Real x;
equation
  x = a; // the equation
  // before end
end M; // done
// the very end
"""
    assert fmt(text) == """// header

import HESS.*; // the library

model M "a model" // trailing after the header
  // about a
  parameter Real a = 1 "first"; // after a

  /* a block
     comment */
  Real x;
equation
  x = a; // the equation
  // before end
end M; // done
// the very end
"""


def test_a_header_above_within_stays_at_the_top():
    text = "// header\n// two\n\nwithin HESS;\n\n// about A\nmodel A\nend A;\n"
    assert fmt(text) == text


def test_layout_is_normalised():
    text = ("model   M\nparameter Real a=1;Real x ;\n\n\n\nequation\n x=a+2*( a ) ;\n"
            "end M ;")
    assert fmt(text) == ("model M\n  parameter Real a = 1;\n  Real x;\nequation\n"
                         "  x = a + 2*a;\nend M;\n")


def test_a_long_modifier_list_wraps_aligned_or_indented():
    decl = ("  Topologies.SemiActiveHESS hess(he.cell = Cells.NCA_M35A, E_tot = 60 [kW*h], "
            "V_design = 400 [V],")
    rest = "P_design = car.motor.P_max) \"the storage system\";"
    assert fmt(f"study S\n{decl} {rest}\nend S;\n") == (
        f"study S\n{decl}\n{' ' * 33}{rest}\nend S;\n")  # as in models/paper_study.hess
    mods = ", ".join(f"parameter_{i} = {i} [V]" for i in range(12))
    out = fmt(f"model M\n  extends Base({mods});\nend M;\n").splitlines()
    assert out[1] == "  extends Base("
    assert all(ln.startswith("    parameter_") and len(ln) <= WIDTH for ln in out[2:-1])


def test_a_comment_inside_a_wrapped_statement_moves_before_it():
    text = "model M\n  Pack p(a = 1,\n    // the b\n    b = 2);\nend M;\n"
    assert fmt(text) == "model M\n  // the b\n  Pack p(a = 1, b = 2);\nend M;\n"


def test_comment_markers_inside_strings_and_units_are_not_comments():
    text = 'model M "see http://x.org /* not */"\n  parameter Real a = 1 [m/s] "//";\nend M;\n'
    assert fmt(text) == text
    assert comments(text) == []


def test_a_syntax_error_is_reported_and_the_file_left_alone(tmp_path, capsys):
    bad = tmp_path / "bad.hess"
    bad.write_text("model M\n  Real x\nend M;\n", encoding="utf-8")
    with pytest.raises(HessError):
        fmt(bad.read_text())
    assert cli.main(["fmt", str(bad)]) == 1
    assert f"{bad}:2:9: error: expected ';'" in capsys.readouterr().err
    assert bad.read_text() == "model M\n  Real x\nend M;\n"


def test_hess_fmt_rewrites_and_check_reports(tmp_path, capsys):
    ugly = tmp_path / "ugly.hess"
    ugly.write_text("model M Real x; equation x = 1; end M;", encoding="utf-8")
    assert cli.main(["fmt", "--check", str(ugly)]) == 1
    assert "not in the canonical layout" in capsys.readouterr().err
    assert cli.main(["fmt", str(ugly)]) == 0
    assert capsys.readouterr().out == f"reformatted {ugly}\n"
    assert ugly.read_text() == "model M\n  Real x;\nequation\n  x = 1;\nend M;\n"
    assert cli.main(["fmt", "--check", str(ugly)]) == 0


COMMENTS = st.sampled_from(["// c", "// ---- group ----", "/* block */", "/* two\n   lines */"])


@st.composite
def commented_program(draw) -> str:
    """A generated program with comments after lines, on lines of their own, blank lines."""
    out = []
    for line in draw(program()).splitlines():
        if draw(st.integers(0, 4)) == 0:
            out.append(draw(COMMENTS))
        if draw(st.integers(0, 5)) == 0:
            out.append("")
        out.append(line + (" " + draw(COMMENTS) if draw(st.integers(0, 3)) == 0 else ""))
    return "\n".join(out) + "\n"


@settings(max_examples=50, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(text=commented_program())
def test_idempotent_on_generated_programs_with_comments(text):
    try:
        tree = parse(text)
    except HessError:
        assume(False)
    once = fmt(text)
    assert parse(once) == tree
    assert fmt(once) == once
    assert Counter(c.text for c in comments(once)) == Counter(c.text for c in comments(text))
