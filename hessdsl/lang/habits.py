"""Modelica (and C/Python) habits that are syntax errors in `.hess`: say what to write instead.

A modeller who knows Modelica writes `x == 1;`, `x := 1;`, `annotation(…)` or `end;` out of
habit; the parser alone would say "unexpected ';'". When a syntax error's line shows one of
these habits, the diagnostic names the habit and the `.hess` way. A habit for a construct the
grammar does not have yet carries that construct's keyword in ``unless``: once the grammar
gains the keyword, the construct is real and its own syntax errors are reported plainly.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Habit:
    pattern: re.Pattern
    message: str
    hint: str
    unless: str = ""  # a keyword that makes the construct part of the language
    applies: Callable[[str], bool] = lambda line: True  # a further test of the whole line


def _no_plain_equals(line: str) -> bool:
    """True when the only '=' signs on the line belong to '==' (an equation without '=')."""
    return re.search(r"(?<![=<>!:])=(?!=)", line) is None


def _words(*words: str) -> re.Pattern:
    return re.compile(r"\b(?:" + "|".join(words) + r")\b")


HABITS: tuple[Habit, ...] = (
    Habit(re.compile(r"=="), "an equation is written with '=': '==' compares two values",
          "write e.g. 'x = 1;'", applies=_no_plain_equals),
    Habit(re.compile(r":="), "':=' assigns in algorithm sections; equations use '='",
          "write the assignment as an equation in an 'equation' section, e.g. 'x = 1;'"),
    Habit(_words("annotation"), "annotations are not supported yet",
          "remove 'annotation(…)'; a description string \"…\" documents a declaration",
          unless="annotation"),
    Habit(re.compile(r"^\s*algorithm\b"), "algorithm sections are not supported yet",
          "write the statements as equations in an 'equation' section ('x = …;')",
          unless="algorithm"),
    Habit(re.compile(r"^\s*for\b.*\bloop\b|^\s*end\s+for\b"),
          "for-equations are not supported yet", "write each equation out",
          unless="for"),
    Habit(re.compile(r"^\s*(?:when|elsewhen)\b|^\s*end\s+when\b"),
          "when-equations (events) are not supported: every step of the cycle is evaluated",
          "use an if-expression, e.g. 'y = if x > 1 then 1 else 0;'", unless="when"),
    Habit(re.compile(r"^\s*if\b.*\bthen\b[^;]*=|^\s*end\s+if\b|^\s*else\s+\w+\s*="),
          "if-equations are not supported: the condition goes inside one equation",
          "write an if-expression on one side, e.g. 'y = if x > 1 then 1 else 2;'"),
    Habit(re.compile(r"\bif\b[^;]*\bthen\b(?:(?!\belse\b)[^;])*;"),
          "an if-expression needs an 'else' branch", "e.g. 'y = if x > 1 then 1 else 0;'"),
    Habit(_words("protected", "public"),
          "'protected' and 'public' sections are not supported",
          "remove the keyword: every declaration of a class is visible"),
    Habit(_words("discrete", "inner", "outer", "encapsulated", "expandable", "stream"),
          "this Modelica prefix is not supported",
          "remove it; the prefixes are parameter, constant, input, output, flow, replaceable"),
    Habit(re.compile(r"^\s*end\s*;"), "'end' needs the name of the class it closes",
          "write 'end Name;' with the name after 'model', 'study', …"),
    Habit(re.compile(r"^\s*(?:partial\s+)?(?:model|record|connector|package|study|type)\s+"
                     r"\w+\s*;"),
          "no ';' after a class name: 'model M' opens the class and 'end M;' closes it",
          "remove the ';' after the name"),
    Habit(re.compile(r"\*\*"), "powers are written with '^'", "e.g. 'x^2'"),
    Habit(re.compile(r"&&|\|\||!(?!=)"), "logical operators are the words 'and', 'or', 'not'",
          "e.g. 'if a > 0 and b > 0 then …'"),
    Habit(re.compile(r"!="), "'not equal' is written '<>'", "e.g. 'if n <> 0 then …'"),
    Habit(re.compile(r"^\s*#"), "comments start with '//' (or '/* … */')",
          "write '// …'"),
    Habit(re.compile(r";\s*;"), "an empty statement", "remove the extra ';'"),
    Habit(re.compile(r"\)\s*\(\s*\w+\s*="),
          "attributes come right after the name, before the value",
          "write e.g. 'parameter Real x(min = 0) = 1;'"),
    Habit(re.compile(r"\b\d[\d.]*(?:e[+-]?\d+)?\s*\(\s*unit\s*="),
          "attributes come right after the name, before the value",
          "write e.g. 'parameter Real x(unit = \"V\") = 1;' or 'parameter Voltage x = 1 [V];'"),
    Habit(re.compile(r"\b\d[\d.]*\s*'[^']*'"), "units are written in square brackets",
          "e.g. '3.6 [V]'"),
)


def explain(line: str, column: int, keywords: Iterable[str]) -> tuple[Habit, int, int] | None:
    """The habit shown on ``line`` (1-based columns of the match) nearest before the error's
    ``column``, or None. Habits of constructs the grammar has (``keywords``) do not apply."""
    keywords = set(keywords)
    best = None
    for habit in HABITS:
        if habit.unless and habit.unless in keywords:
            continue
        if not habit.applies(line):
            continue
        for m in habit.pattern.finditer(line):
            text = m.group()
            start, end = m.start() + len(text) - len(text.lstrip()) + 1, m.end() + 1
            # the habit is at or before the place the parser stumbled
            if start <= max(column, 1) + 1 and (best is None or start > best[1]):
                best = (habit, start, end)
            break
    if best is None:
        return None
    return best
