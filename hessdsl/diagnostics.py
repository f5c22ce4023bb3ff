"""User-facing errors as values: a location, a message, hints; rendered once at the edge.

Every stage (parser, elaborator, unit checker, compiler, cycle reader, solver set-up)
reports user mistakes by raising :class:`HessError` carrying one or more
:class:`Diagnostic`. Only the CLI/TUI render them, with :func:`render`.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Span:
    """A region of a source file; lines and columns are 1-based, end is inclusive-exclusive."""

    path: str
    line: int = 0
    column: int = 0
    end_line: int = 0
    end_column: int = 0

    def __str__(self) -> str:
        if self.line <= 0:
            return self.path
        return f"{self.path}:{self.line}:{self.column}"


@dataclass(frozen=True)
class Note:
    """A second place that explains a diagnostic, e.g. the inherited equation it clashes with."""

    span: Span
    message: str


@dataclass(frozen=True)
class Diagnostic:
    """One user error (or warning) with where it happened and how to fix it.

    ``notes`` chain further places (each with its own location) after the user's line."""

    span: Span
    message: str
    hints: tuple[str, ...] = ()
    severity: str = "error"
    source_line: str | None = None  # filled in when the text is not on disk (e.g. tests)
    notes: tuple[Note, ...] = ()

    def __post_init__(self):
        # an empty did-you-mean ('' when nothing is close) is no hint: drop it
        object.__setattr__(self, "hints", tuple(h for h in self.hints if h))


class Located(str):
    """A design's reason that cites the model line it comes from: as text (the results
    contract, tables) it is ``message (path:line:col)``; ``diagnostic`` keeps the message and
    its span apart for the one renderer (the TUI shows it without reading the text back)."""

    diagnostic: Diagnostic

    def __new__(cls, message: str, span: Span, severity: str = "infeasible") -> Located:
        text = super().__new__(cls, f"{message} ({span})")
        text.diagnostic = Diagnostic(span, message, severity=severity)
        return text

    def __reduce__(self):  # pickled to and from executors' workers with its diagnostic
        d = self.diagnostic
        return Located, (d.message, d.span, d.severity)


class HessError(Exception):
    """Raised for user errors; carries every diagnostic found, not just the first."""

    def __init__(self, diagnostics: Diagnostic | list[Diagnostic]):
        if isinstance(diagnostics, Diagnostic):
            diagnostics = [diagnostics]
        self.diagnostics: list[Diagnostic] = list(diagnostics)
        super().__init__("\n".join(f"{d.span}: {d.message}" for d in self.diagnostics))


def error(span: Span, message: str, *hints: str) -> HessError:
    """Shorthand for a one-diagnostic error."""
    return HessError(Diagnostic(span, message, tuple(h for h in hints if h)))


def did_you_mean(name: str, candidates) -> str:
    """A 'did you mean …' hint for a misspelt name, or '' when nothing is close."""
    close = difflib.get_close_matches(name, sorted(set(candidates)), n=3, cutoff=0.6)
    if not close:
        lowered = {c.lower(): c for c in candidates}
        if name.lower() in lowered:
            close = [lowered[name.lower()]]
    if not close:
        return ""
    return "did you mean " + " or ".join(f"'{c}'" for c in close) + "?"


def source_lines(text: str) -> list[str]:
    """The lines of a source text as the parser counts them: LF, CRLF and a lone CR end a
    line; form feeds, U+2028 etc. do not (``str.splitlines`` would split there too, and the
    line shown under a diagnostic would not be the line it names)."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return lines


@dataclass
class SourceCache:
    """Source texts by path, so rendering can show the offending line without re-reading."""

    texts: dict[str, str] = field(default_factory=dict)

    def line(self, path: str, line: int) -> str | None:
        text = self.texts.get(path)
        if text is None:
            try:
                text = Path(path).read_text(encoding="utf-8", errors="replace")
            except OSError:
                return None
            self.texts[path] = text
        lines = source_lines(text)
        if 1 <= line <= len(lines):
            return lines[line - 1]
        return None


def render(diagnostic: Diagnostic, sources: SourceCache | None = None,
           highlight: Callable[[str], str] | None = None) -> str:
    """`path:line:col: error: message`, the source line, a caret under the column, hints.
    ``highlight`` colours the source line (for a terminal); it must not change its width."""
    sources = sources or SourceCache()
    span = diagnostic.span
    out = [f"{span}: {diagnostic.severity}: {_visible(diagnostic.message)}"]
    out += _quote(span, diagnostic.source_line, sources, "  ", highlight)
    out.extend(f"  hint: {_visible(h)}" for h in diagnostic.hints)
    for note in diagnostic.notes:
        out.append(f"  note: {note.span}: {_visible(note.message)}")
        out += _quote(note.span, None, sources, "    ", highlight)
    return "\n".join(out)


def _quote(span: Span, text: str | None, sources: SourceCache, indent: str,
           highlight: Callable[[str], str] | None = None) -> list[str]:
    """The source line of ``span`` and a caret under its columns (nothing without a line)."""
    if span.line <= 0:
        return []
    if text is None:
        text = sources.line(span.path, span.line)
    if text is None:
        return []
    # one column per character, as the parser counts them: control characters (form
    # feeds, escape sequences) would move the caret or the terminal
    text = "".join(c if c.isprintable() else " " for c in text.expandtabs(1))
    width = 1
    if span.end_line == span.line and span.end_column > span.column:
        width = span.end_column - span.column
    return [f"{indent}{highlight(text) if highlight else text}",
            indent + " " * max(span.column - 1, 0) + "^" + "~" * max(width - 1, 0)]


def _visible(text: str) -> str:
    """A message quoting user text stays one line: control characters are escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def render_all(diagnostics: list[Diagnostic], sources: SourceCache | None = None,
               highlight: Callable[[str], str] | None = None) -> str:
    sources = sources or SourceCache()
    return "\n".join(render(d, sources, highlight) for d in diagnostics)


class Collector:
    """Diagnostics of one kind (e.g. bad cells of a CSV file): keeps the first few, counts the
    rest, so a broken file gives a readable report rather than thousands of lines."""

    def __init__(self, what: str, limit: int = 5):
        self.what, self.limit = what, limit
        self.kept: list[Diagnostic] = []
        self.count = 0

    def add(self, span: Span, message: str, *hints: str) -> None:
        self.count += 1
        if len(self.kept) < self.limit:
            self.kept.append(Diagnostic(span, message, hints))

    def diagnostics(self) -> list[Diagnostic]:
        """The kept diagnostics; the last one says how many were left out."""
        kept = list(self.kept)
        if self.count > len(kept):
            last = kept[-1]
            more = f"{self.count - len(kept)} more {self.what} not shown ({self.count} in all)"
            kept[-1] = Diagnostic(last.span, last.message, (*last.hints, more))
        return kept
