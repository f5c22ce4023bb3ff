"""Syntax highlighting of .hess text: a Pygments lexer built from the grammar.

Registered as the Pygments plugin lexer `hess` (pyproject entry point), so `pygmentize -l
hess`, Sphinx and MkDocs highlight .hess; the TUI and `hess check` on a terminal use it too.
The keywords, and the patterns of names, numbers, units, strings and comments, are the
grammar's own terminals, so a keyword added to grammar/hess.lark is highlighted at once;
keywords are grouped by the rules they appear in (class kinds, declaration prefixes, the
operator words and the constants of expressions).
"""

from __future__ import annotations

import functools

from pygments import highlight
from pygments.formatters import TerminalFormatter
from pygments.lexer import RegexLexer, words
from pygments.token import Comment, Keyword, Name, Number, Operator, Punctuation, String, Whitespace
from rich.syntax import Syntax

from hessdsl.lang.builtins import BUILTIN_TYPES, FUNCTIONS
from hessdsl.lang.grammar import lark_parser


@functools.cache
def grammar_keywords() -> dict[str, object]:
    """Every keyword of the grammar with its Pygments token type."""
    parser = lark_parser()
    keywords = {t.name: t.pattern.value for t in parser.terminals
                if t.pattern.type == "str" and t.pattern.value.isidentifier()}
    kinds: dict[str, object] = {}
    for rule in parser.rules:
        for sym in rule.expansion:
            if sym.name not in keywords:
                continue
            if rule.origin.name == "class_kind":
                kinds[sym.name] = Keyword.Declaration
            elif rule.origin.name == "decl_prefix":
                kinds[sym.name] = Keyword.Reserved
            elif rule.alias and rule.alias.endswith("_op"):
                kinds[sym.name] = Operator.Word
            elif rule.alias == keywords[sym.name] and len(rule.expansion) == 1:  # -> true
                kinds[sym.name] = Keyword.Constant
    return {word: kinds.get(name, Keyword) for name, word in keywords.items()}


def _tokens() -> dict:
    terminal = {t.name: t.pattern.to_regexp() for t in lark_parser().terminals}
    by_kind: dict[object, list[str]] = {}
    for word, kind in grammar_keywords().items():
        by_kind.setdefault(kind, []).append(word)
    return {"root": [
        (r"\s+", Whitespace),
        (terminal["COMMENT"], Comment.Single),
        (terminal["BLOCK_COMMENT"], Comment.Multiline),
        (terminal["STRING"], String.Double),
        (terminal["UNIT"], String.Symbol),
        (terminal["NUMBER"], Number),
        *[(words(sorted(ws), suffix=r"\b"), kind) for kind, ws in by_kind.items()],
        (words(BUILTIN_TYPES, suffix=r"\b"), Keyword.Type),
        (words(FUNCTIONS, suffix=r"\b(?=\s*\()"), Name.Builtin),
        (terminal["NAME"], Name),
        (r"<=|>=|==|<>|\.\*|[-+*/^<>=:]", Operator),
        (r"[;,.(){}]", Punctuation),
    ]}


class HessLexer(RegexLexer):
    """The .hess modelling language of hessdsl."""

    name = "hess"
    aliases = ["hess", "hessdsl"]
    filenames = ["*.hess"]
    mimetypes = ["text/x-hess"]
    tokens = _tokens()


def terminal_highlighter():
    """A function colouring one line of .hess for an ANSI terminal."""
    lexer, formatter = HessLexer(stripnl=False, ensurenl=False), TerminalFormatter()
    return lambda line: highlight(line, lexer, formatter)


def rich_text(source: str):
    """A `rich.text.Text` of .hess source, highlighted (for Textual widgets)."""
    return Syntax(source, HessLexer(), theme="ansi_dark").highlight(source)
