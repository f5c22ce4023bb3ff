"""Reading .hess files, and their parsed form kept on disk.

Parsing the standard library's 30 files costs 0.3 s; a file whose text was parsed before (by
this parser: its code, the grammar and Lark's version are part of the key) is read back
instead, and Lark itself is not even imported.
"""

from __future__ import annotations

import functools
from pathlib import Path

from hessdsl import __version__, diskcache
from hessdsl.diagnostics import Diagnostic, HessError, Span, source_lines
from hessdsl.lang import ast
from hessdsl.resources import grammar_path

MAX_SOURCE_BYTES = 1024 * 1024
"""Larger .hess files are refused: models are text written by people, not data dumps."""


def read_source(path: str | Path) -> str:
    """Read a .hess file as UTF-8; unreadable or undecodable files are user errors."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_SOURCE_BYTES:
            raise HessError(Diagnostic(Span(str(path)), f"file is {size / 2**20:.1f} MiB; .hess "
                                                        f"files are limited to "
                                                        f"{MAX_SOURCE_BYTES // 2**20} MiB",
                                       ("put large tables (cycles) in CSV files",)))
        with p.open("rb") as f:  # at most the limit: /dev/zero or a pipe has no st_size
            data = f.read(MAX_SOURCE_BYTES + 1)
        if len(data) > MAX_SOURCE_BYTES:
            raise HessError(Diagnostic(Span(str(path)), f"file is larger than "
                                                        f"{MAX_SOURCE_BYTES // 2**20} MiB, the "
                                                        "limit for .hess files",
                                       ("put large tables (cycles) in CSV files",)))
    except OSError as err:
        raise HessError(Diagnostic(Span(str(path)), f"cannot read file: {err.strerror}")) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        before = data[: err.start].removeprefix(b"\xef\xbb\xbf")
        before = before.replace(b"\r\n", b"\n").replace(b"\r", b"\n")  # as parse() counts
        line = before.count(b"\n") + 1
        col = len(before[before.rfind(b"\n") + 1:].decode("utf-8", "replace")) + 1
        raise HessError(Diagnostic(Span(str(path), line, col),
                                   f"file is not valid UTF-8 (byte 0x{data[err.start]:02x})",
                                   ("save the file as UTF-8",))) from None
    if "\x00" in text:
        lines = source_lines(text)
        line = next(i for i, t in enumerate(lines, 1) if "\x00" in t)
        col = lines[line - 1].index("\x00") + 1
        raise HessError(Diagnostic(Span(str(path), line, col, line, col + 1),
                                   "file contains NUL bytes; is it a text file?"))
    return text



@functools.cache
def _parser_digest() -> str:
    here = Path(__file__).parent
    parser_code = ("ast.py", "builtins.py", "grammar.py", "habits.py", "parser.py", "to_ast.py")
    return diskcache.digest(__version__, diskcache.installed("lark"), diskcache.source_digest(
        grammar_path(), *(here / f for f in parser_code)))


def parsed(text: str, path: str, keep: bool = True) -> ast.File:
    """``parse(text, path)``, from the cache folder when this text was parsed at this path
    before (the tree's spans name the path). A file with syntax errors is parsed each time:
    its diagnostics are raised, not cached. ``keep=False``: a text that is not a saved file
    (an editor's buffer, changing at every key) is parsed without filling the cache."""
    key = diskcache.digest(_parser_digest(), path, text)
    tree = diskcache.load_pickle("parsed", key) if keep else None
    if isinstance(tree, ast.File):
        return tree
    from hessdsl.lang.parser import parse  # lark: only for a text not in the cache

    tree = parse(text, path)
    if keep:
        diskcache.store_pickle("parsed", key, tree)
    return tree
