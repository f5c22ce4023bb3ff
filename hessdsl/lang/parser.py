"""Text → Lark parse tree → AST. Syntax errors become diagnostics with a location."""

from __future__ import annotations

import lark

from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.lang import ast
from hessdsl.lang.grammar import lark_parser
from hessdsl.lang.syntax_errors import every_syntax_error
from hessdsl.lang.to_ast import ToAst, meta_span

MAX_NESTING = 150
"""Deeper parse trees (a sum of hundreds of terms, packages in packages in …) are refused:
every later stage walks them recursively and would hit Python's recursion limit."""


def _check_depth(tree: lark.Tree, path: str) -> None:
    stack = [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_NESTING:
            meta = node.meta
            raise HessError(Diagnostic(
                meta_span(path, meta), f"nested more than {MAX_NESTING} levels deep",
                ("split long expressions with intermediate variables, and deep class or "
                 "modifier nesting into separate classes",)))
        stack.extend((c, depth + 1) for c in node.children if isinstance(c, lark.Tree))


def parse(text: str, path: str = "<string>") -> ast.File:
    """Parse one .hess text; raises HessError with a located diagnostic for every syntax
    error."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # line numbers as source_lines
    try:
        tree = lark_parser().parse(text)
    except lark.exceptions.UnexpectedInput:
        raise HessError(every_syntax_error(text, path)) from None
    _check_depth(tree, path)
    try:
        return ToAst(path).transform(tree)
    except lark.exceptions.VisitError as err:
        if isinstance(err.orig_exc, HessError):
            raise err.orig_exc from None
        raise

