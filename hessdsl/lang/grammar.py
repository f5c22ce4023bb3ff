"""The grammar's LALR parser, shared by the parser, the formatter and the highlighter."""

from __future__ import annotations

import functools

import lark

from hessdsl import diskcache
from hessdsl.resources import grammar_path


@functools.cache
def lark_parser() -> lark.Lark:
    """The LALR parser; its tables are kept in the cache folder (building them takes 0.2 s,
    loading them 0.01 s)."""
    grammar = grammar_path().read_text(encoding="utf-8")
    options = {"parser": "lalr", "propagate_positions": True, "maybe_placeholders": True}
    if diskcache.enabled():
        folder = diskcache.cache_dir()
        tables = folder / f"lark-{diskcache.digest(lark.__version__, grammar, repr(options))}"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            return lark.Lark(grammar, cache=str(tables), **options)
        except OSError:
            pass  # a cache folder that cannot be written: build the tables each time
    return lark.Lark(grammar, **options)
