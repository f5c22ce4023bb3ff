"""assert(condition, "message"): the library's datasheet rules and a user's own, checked for
every design point — an error at the user's value when every design breaks a rule, an
infeasible design (with the rule's message) when only some do; refused on variables."""

from __future__ import annotations

import json
from pathlib import Path

from hessdsl.lang.parser import parse
from hessdsl.lang.printer import unparse

RULES = Path(__file__).resolve().parent / "data" / "errors" / "asserts" / "rules.hess"


def test_assert_round_trips_through_the_printer():
    text = ('model M\n  parameter Real a = 1;\nequation\n'
            '  assert(a > 0 and a < 2, "a \\"must\\" lie in (0, 2)");\nend M;\n')
    tree = parse(text)
    (rule,) = tree.classes[0].equations
    assert rule.message == 'a "must" lie in (0, 2)'
    assert parse(unparse(tree)) == tree


def errors_of(err: str) -> list[str]:
    return [line for line in err.splitlines() if ": error: " in line]


def test_a_rule_every_design_breaks_is_an_error_at_the_users_value(run_cli):
    code, _, err = run_cli("check", RULES)
    assert code == 1
    every, on_variable, not_condition = errors_of(err)
    assert every.startswith(f"{RULES}:25:")  # spread = 2 in the study's modifier
    assert every.endswith("the cell's window must be wide enough for this study: it fails "
                          "with 'hess.he.cell.spread' = 2")
    assert f"note: {RULES}:10:3: the rule of 'hess.he.cell'" in err
    assert on_variable.startswith(f"{RULES}:34:10:") and "assert() on 'x', which is a " \
        "variable: only rules on parameters are checked" in on_variable
    assert not_condition.startswith(f"{RULES}:40:10:") and \
        "the first argument of assert() is a condition" in not_condition


def test_a_rule_some_designs_break_makes_those_designs_infeasible(run_cli, tmp_path):
    code, _, err = run_cli("run", RULES, "--name", "SomeDesigns", "--quiet", "--json",
                           tmp_path / "r.json")
    assert code == 0, err
    pairs = json.loads((tmp_path / "r.json").read_text())["pairs"]
    (wide,), (narrow,) = (p["points"] for p in pairs)
    assert wide["feasible"] and not narrow["feasible"]
    assert narrow["reason"] == ("design constraint: the cell's window must be wide enough for "
                                f"this study ({RULES}:10:3)")
