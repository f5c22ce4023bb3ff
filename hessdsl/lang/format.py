"""`hess fmt`: the canonical layout of a .hess file — the printer's text, with the comments,
blank-line groups and description strings of the source kept.

The printer turns the syntax tree back into text; comments are not in the tree, so they are
re-attached by position: the source and the printed text parse to trees of the same shape,
walked in parallel, so every node has a source span and a printed span. A comment on its own
line goes before the printed line of the statement that follows it (or before the `end` of
its class); a comment after code goes at the end of the printed line where the code before
it ends. One blank line is kept where the source had one or more before a statement or a
comment. Lines whose code (a description aside) is longer than ``WIDTH`` break between the
modifiers of a declaration, aligned after the opening parenthesis. The result parses to the
same tree as the source (checked), and formatting it again changes nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass, field

from hessdsl.diagnostics import Span, source_lines
from hessdsl.lang import ast, printer
from hessdsl.lang.grammar import lark_parser
from hessdsl.lang.parser import parse

WIDTH = 100
_WITHIN = re.compile(r"^\s*within\b")


@dataclass
class Comment:
    text: str  # as written, `//…` or `/*…*/`
    line: int
    column: int
    own_line: bool  # nothing but blanks before it on its line
    blank_before: bool  # the line above is empty

    @property
    def end_line(self) -> int:
        return self.line + self.text.count("\n")


@dataclass
class _Line:
    """Notes for one line of the printed text."""

    before: list[tuple[Comment | None, str]] = field(default_factory=list)  # (None: a blank
    # line, extra indent)
    trailing: list[Comment] = field(default_factory=list)
    blank_before: bool = False


@functools.cache
def _comment_scanner() -> re.Pattern:
    """Comments, and the tokens that may contain comment markers (strings, units), from the
    grammar's own terminals: a `//` inside a string is no comment."""
    terminals = {t.name: t.pattern.to_regexp() for t in lark_parser().terminals}
    return re.compile("|".join(f"(?P<{n}>{terminals[n]})"
                               for n in ("STRING", "UNIT", "COMMENT", "BLOCK_COMMENT")))


def comments(text: str) -> list[Comment]:
    lines = source_lines(text)
    found = []
    for m in _comment_scanner().finditer(text):
        if m.lastgroup not in ("COMMENT", "BLOCK_COMMENT"):
            continue
        line = text.count("\n", 0, m.start()) + 1
        column = m.start() - (text.rfind("\n", 0, m.start()) + 1) + 1
        own = not lines[line - 1][:column - 1].strip()
        blank = line > 1 and not lines[line - 2].strip()
        found.append(Comment(m.group().rstrip(), line, column, own, blank))
    return found


def _nodes(a, b, out: list[tuple[object, object]]) -> None:
    """(source node, printed node) pairs of two trees of the same shape, in pre-order."""
    if isinstance(a, (tuple, list)):
        for x, y in zip(a, b, strict=True):
            _nodes(x, y, out)
    elif dataclasses.is_dataclass(a) and not isinstance(a, Span):
        span = getattr(a, "span", None)
        if isinstance(span, Span) and span.line > 0:
            out.append((a, b))
        for f in dataclasses.fields(a):
            _nodes(getattr(a, f.name), getattr(b, f.name), out)


def _start(node) -> tuple[int, int]:
    return node.span.line, node.span.column


def _end(node) -> tuple[int, int]:
    return node.span.end_line, node.span.end_column


def format_text(text: str, path: str = "<string>") -> str:
    """The canonical text of a .hess source; raises HessError on a syntax error."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    tree = parse(text, path)
    printed = printer.unparse(tree)
    pairs: list[tuple[object, object]] = []
    _nodes(tree, parse(printed, path), pairs)
    src_lines, out_lines = source_lines(text), printed.split("\n")
    notes = [_Line() for _ in out_lines]

    # statements: the outermost node starting on each source line (a declaration's span
    # begins at its name, after `parameter Real`)
    owners: dict[int, tuple[object, object]] = {}
    for node, twin in pairs:
        owners.setdefault(node.span.line, (node, twin))
    for line, (_, twin) in owners.items():
        if line > 1 and not src_lines[line - 2].strip():
            notes[twin.span.line - 1].blank_before = True
    classes = [(n, t) for n, t in pairs if isinstance(n, ast.ClassDef)]
    starts = sorted(owners.items())
    within = next((n for n, line in enumerate(src_lines, 1) if _WITHIN.match(line)), None)
    head: list[Comment] = []  # above `within`: the file's header, kept first
    tail: list[Comment] = []
    for c in comments(text):
        if within is not None and c.end_line < within:
            head.append(c)
            continue
        if not c.own_line:
            ending = [(n, t) for n, t in pairs
                      if n.span.end_line == c.line and n.span.end_column <= c.column]
            if ending:
                _, twin = max(ending, key=lambda p: _end(p[0]))
                notes[twin.span.end_line - 1].trailing.append(c)
                continue
            if c.line in owners:  # after a class header: `model M "…"  // note`
                notes[owners[c.line][1].span.line - 1].trailing.append(c)
                continue
        _place_own_line(c, starts, classes, notes, tail)
    body = _render(out_lines, notes)
    if head:
        body = "".join(("\n" if c.blank_before else "") + c.text + "\n" for c in head) + (
            "\n" if within > 1 and not src_lines[within - 2].strip() else "") + body
    if tail:
        body = body.rstrip("\n") + "\n" + "".join(
            ("\n" if c.blank_before else "") + c.text + "\n" for c in tail)
    body = re.sub(r"\n{3,}", "\n\n", body).strip("\n") + "\n"
    if parse(body, path) != tree:  # a bug in the layout, never the user's
        raise AssertionError(f"hess fmt changed the meaning of {path}")
    return body


def _place_own_line(c: Comment, starts, classes, notes: list[_Line],
                    tail: list[Comment]) -> None:
    """Before the next statement of the comment's class, else before that class's `end`."""
    inner = None
    for node, twin in classes:  # the innermost class around the comment
        if _start(node) < (c.line, c.column) and (c.line, c.column) < _end(node):
            inner = (node, twin)
    nxt = next(((n, t) for line, (n, t) in starts if line > c.end_line), None)
    extra = ""
    if nxt is not None and (inner is None or _end(nxt[0]) <= _end(inner[0])):
        target = nxt[1].span.line - 1
    elif inner is not None:
        target, extra = inner[1].span.end_line - 1, printer.INDENT  # before `end Name;`
    else:
        tail.append(c)
        return
    notes[target].before += [(None, ""), (c, extra)] if c.blank_before else [(c, extra)]


def _render(lines: list[str], notes: list[_Line]) -> str:
    out: list[str] = []
    for text, note in zip(lines, notes, strict=True):
        indent = text[:len(text) - len(text.lstrip())]
        if note.blank_before and not note.before:
            out.append("")
        for c, extra in note.before:
            out.append("" if c is None else _indent_comment(c.text, indent + extra))
        if note.before and note.blank_before:
            out.append("")
        segments = _wrap(text)
        if note.trailing:
            segments[-1] += " " + " ".join(c.text for c in note.trailing)
        out.extend(segments)
    return "\n".join(out)


def _indent_comment(text: str, indent: str) -> str:
    first, *rest = text.split("\n")
    return "\n".join([indent + first.lstrip(), *rest])


def _wrap(line: str) -> list[str]:
    """A line over WIDTH broken between the items of its first bracket that holds several
    (modifiers, set elements, arguments), filling each line as far as it goes: aligned after
    the bracket when that takes two lines, else on lines of their own, indented one step;
    pieces still too long are broken the same way."""
    if _code_width(line) <= WIDTH:
        return [line]
    for start in _openings(line):
        parts, rest = _items(line, start)
        if len(parts) > 1:
            break
    else:
        return [line]
    aligned = _fill(line[:start], parts, " " * start, rest)
    if len(aligned) > 2:
        indent = line[:len(line) - len(line.lstrip())] + printer.INDENT
        aligned = [line[:start], *_fill(indent, parts, indent, rest)]
    # an item that is itself too long (a table's row, an array in a modifier) is broken in turn
    return [part for piece in aligned
            for part in (_wrap(piece) if piece != line else [piece])]


_DESCRIPTION = re.compile(r' "(?:\\.|[^"\\])*"(;?)$')


def _code_width(line: str) -> int:
    """The width of a line without its trailing description: a long description string stays
    on the line of its statement."""
    m = _DESCRIPTION.search(line)
    return len(line) if m is None else m.start() + len(m.group(1))


def _fill(first: str, parts: list[str], indent: str, rest: str) -> list[str]:
    out, current = [], first + parts[0]
    for k, part in enumerate(parts[1:], start=2):
        after = len(rest) if k == len(parts) else 0  # the last item carries the `) …;`
        if len(current) + 1 + len(part) + after > WIDTH:
            out.append(current)
            current = indent + part
        else:
            current += " " + part
    out.append(current + rest)
    return out


def _scan(line: str, start: int = 0):
    """(index, character) of a printed line outside string literals."""
    i, quoted = start, False
    while i < len(line):
        ch = line[i]
        if quoted:
            if ch == "\\":
                i += 1
            quoted = ch != '"'
        elif ch == '"':
            quoted = True
        else:
            yield i, ch
        i += 1


def _openings(line: str) -> list[int]:
    """Where the text after each `(` or `{` of the line begins."""
    return [i + 1 for i, ch in _scan(line) if ch in "({"]


def _items(line: str, start: int) -> tuple[list[str], str]:
    """The comma-separated items of the bracket opened before ``start`` (each but the last
    with its comma), and the text from its closing bracket on."""
    parts, depth, begin = [], 0, start
    for i, ch in _scan(line, start):
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            if depth == 0:
                return [*parts, line[begin:i]], line[i:]
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(line[begin:i + 1])
            begin = i + 2  # the printer writes ", "
    return [], ""
