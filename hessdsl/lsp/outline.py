"""The document outline (classes, declarations, sweeps, equation sections) and the quick
fixes that apply a diagnostic's did-you-mean hint."""

from __future__ import annotations

import difflib
import re
from pathlib import Path

from hessdsl.diagnostics import Span, source_lines
from hessdsl.lang import ast
from hessdsl.lang.builtins import KEYWORDS
from hessdsl.lsp.analysis import IDENT, Analysis, Fix, Resolver, Symbol, quietly
from hessdsl.model.library import ClassEntry


def symbols(analysis: Analysis) -> list[Symbol]:
    model = analysis.model
    if model is None:
        return []
    r = Resolver(model)
    entries = {id(e.node): e for e in quietly(model.lib.entries_of_file, model.tree) or ()}
    return [_class_symbol(r, entries.get(id(c)), c) for c in model.tree.classes]


def _class_symbol(r: Resolver, entry: ClassEntry | None, c: ast.ClassDef) -> Symbol:
    name_span = Span(c.span.path, c.span.line, c.span.column, c.span.line, c.span.column)
    children = []
    for d in c.declarations:
        start = d.type_span if d.type_span.line else d.span
        kind = d.variability if d.variability != "input" else "variable"
        if not d.prefixes or d.prefixes == ("replaceable",):
            cls = r.resolve_class(entry, list(d.type_name)) if entry else None
            kind = "component" if cls is not None and cls.kind != "type" else "variable"
        children.append(Symbol(d.name, kind, Span(d.span.path, start.line, start.column,
                                                   d.span.end_line, d.span.end_column),
                               d.span, ".".join(d.type_name)))
    children += [_class_symbol(r, quietly(r.lib.child, entry, k.name) if entry else None, k)
                 for k in c.classes]
    for s in c.sweeps:
        children.append(Symbol(".".join(s.path), "sweep", s.span, s.span, "sweep"))
    for title, items in (("equation", c.equations), ("initial equation", c.initial_equations)):
        if items:
            span = Span(c.span.path, items[0].span.line, items[0].span.column,
                        items[-1].span.end_line, items[-1].span.end_column)
            children.append(Symbol(title, "equations", span, span, f"{len(items)} equations"))
    return Symbol(c.name, c.kind, c.span, name_span, c.description or "", children)


_MEANT = re.compile(r"did you mean ((?:'[^']+'(?: or )?)+)\?")
_NOT_KEYWORD = re.compile(r"^'([^']+)' is not a keyword")


def fixes(analysis: Analysis, span: Span) -> list[Fix]:
    """A replacement for each did-you-mean hint of the diagnostics touching ``span``."""
    lines = source_lines(analysis.text)
    out = []
    for d in analysis.diagnostics:
        if not _same_file(d.span.path, analysis.path) or d.span.line <= 0 or not (
                d.span.line <= span.end_line and span.line <= max(d.span.end_line,
                                                                    d.span.line)):
            continue
        for hint in d.hints:
            m = _MEANT.search(hint)
            if not m:
                continue
            wrong = _NOT_KEYWORD.match(hint)
            for candidate in re.findall(r"'([^']+)'", m.group(1)):
                target = _misspelt(lines, d.span, candidate, wrong.group(1) if wrong else None)
                if target is not None:
                    out.append(Fix(f"replace with '{candidate}'", target, candidate, d))
    return out


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return a == b


def _misspelt(lines: list[str], span: Span, candidate: str, word: str | None) -> Span | None:
    """The identifier on the diagnostic's line(s) closest to ``candidate`` (the one the
    diagnostic's range covers, if several are as close)."""
    best, best_key = None, None
    for line in range(span.line, max(span.end_line, span.line) + 1):
        if not 1 <= line <= len(lines):
            continue
        for m in IDENT.finditer(lines[line - 1]):
            ident = m.group()
            if ident == candidate or (word is not None and ident != word) or (
                    word is None and ident in KEYWORDS):
                continue
            ratio = difflib.SequenceMatcher(None, ident.lower(), candidate.lower()).ratio()
            inside = (line, m.start() + 1) >= (span.line, span.column)
            key = (ratio, inside)
            if ratio >= 0.5 and (best_key is None or key > best_key):
                best, best_key = Span(span.path, line, m.start() + 1, line, m.end() + 1), key
    return best
