"""Syntax errors: what the parser refused, as located messages that say what was expected
(a missing ';', a misspelt keyword, a Modelica habit), all of a file's errors in one pass."""

from __future__ import annotations

import functools
import re

import lark
from lark import Token
from lark.parsers.lalr_analysis import Shift

from hessdsl.diagnostics import Collector, Diagnostic, Span, did_you_mean, source_lines
from hessdsl.lang import habits
from hessdsl.lang.builtins import KEYWORDS, keyword_hint
from hessdsl.lang.grammar import lark_parser

# What the user typed instead of a terminal name, for "expected …" messages.
READABLE = {
    "SEMICOLON": "';'", "COMMA": "','", "LPAR": "'('", "RPAR": "')'", "LBRACE": "'{'",
    "RBRACE": "'}'", "EQUAL": "'='", "DOT": "'.'", "COLON": "':'", "CIRCUMFLEX": "'^'",
    "NAME": "a name", "NUMBER": "a number", "STRING": "a string", "UNIT": "a unit like [V]",
    "ADD_OP": "'+' or '-'", "MUL_OP": "'*' or '/'", "COMP_OP": "a comparison",
    "WILDCARD": "'.*'", "MINUS": "'-'", "PLUS": "'+'", "$END": "end of file",
}


def _readable(terminal: str) -> str:
    if terminal in READABLE:
        return READABLE[terminal]
    if terminal.isupper() and terminal.lower() in KEYWORDS:
        return f"'{terminal.lower()}'"
    return terminal



def _previous_token_end(text: str, pos: int) -> tuple[int, int]:
    """(line, column just after) the last non-blank character before ``pos``."""
    i = pos - 1
    while i >= 0 and text[i].isspace():
        i -= 1
    if i < 0:
        return 1, 1
    line = text.count("\n", 0, i) + 1
    col = i - (text.rfind("\n", 0, i) + 1) + 2
    return line, col



def _misspelt_keyword(text: str, line: int, token: str) -> list[str]:
    """A hint when the line of a syntax error starts with a near-miss of a keyword
    (`paramter Real a = 1;` reads as a declaration of type 'paramter' and fails later)."""
    lines = source_lines(text)
    if not 1 <= line <= len(lines):
        return []
    m = re.match(r"\s*([A-Za-z_][A-Za-z_0-9]*)", lines[line - 1])
    if m is None or m.group(1) == token:
        return []
    hint = keyword_hint(m.group(1))
    return [hint] if hint else []



def _unfinished_line(err: lark.exceptions.UnexpectedToken, text: str) -> tuple[int, int] | None:
    """Where a ';' is missing — (line, column) just after the statement — when the parser
    could take a ';' and the unexpected token starts a later line (or the file ends)."""
    tok = err.token
    pos = getattr(tok, "start_pos", None)
    if "SEMICOLON" not in err.expected or pos is None:
        return None
    prev_line, prev_col = _previous_token_end(text, pos)
    if tok.type == "$END" or prev_line < (err.line or 0):
        return prev_line, prev_col
    return None


def _syntax_error(path: str, err: lark.exceptions.LarkError, text: str) -> Diagnostic:
    line = getattr(err, "line", 0) or 0
    column = getattr(err, "column", 0) or 0
    habit = _habit(path, text, line, column)
    if habit is not None:
        return habit
    if isinstance(err, lark.exceptions.UnexpectedToken):
        tok = err.token
        expected = sorted({_readable(t) for t in err.expected if not t.startswith("__")})
        if tok.type == "$END":
            lines = source_lines(text) or [""]
            line, column = len(lines), len(lines[-1]) + 1
            what = "unexpected end of file"
        else:
            what = f"unexpected {'keyword ' if str(tok) in KEYWORDS else ''}'{tok}'"
        if str(tok) == "[" and READABLE["UNIT"] in expected:  # `3 [V;`: a unit left open
            return Diagnostic(Span(path, line, column, line, column + 1),
                              "unexpected character '['",
                              ("a unit like [V] must close with ']' on the same line",))
        hints = []
        unfinished = _unfinished_line(err, text)
        if unfinished is not None:
            prev_line, prev_col = unfinished
            return Diagnostic(
                Span(path, prev_line, prev_col, prev_line, prev_col + 1),
                "expected ';' at the end of the statement",
                (f"the next line starts with '{tok}', so this statement is unfinished"
                 if tok.type != "$END" else "the file ends in the middle of a statement",))
        if expected:
            shown = expected if len(expected) <= 8 else expected[:8] + ["…"]
            hints.append("expected " + ", ".join(shown))
        if tok.type == "NAME":
            hint = did_you_mean(str(tok), KEYWORDS)
            if hint and "a name" not in expected:
                hints.append(hint)
        if str(tok) in KEYWORDS and "a name" in expected:
            hints.append(f"'{tok}' is a keyword and cannot be used as a name")
        hints.extend(_misspelt_keyword(text, line, str(tok)))
        end = column + max(len(str(tok)), 1) if tok.type != "$END" else column + 1
        return Diagnostic(Span(path, line, column, line, end), what, tuple(hints))
    if isinstance(err, lark.exceptions.UnexpectedCharacters):
        ch = text[err.pos_in_stream] if 0 <= err.pos_in_stream < len(text) else "?"
        hints = []
        if ch == '"':
            hints.append("strings must close on the same line")
        elif ch == "[":
            hints.append("a unit like [V] must close with ']' on the same line")
        allowed = sorted({_readable(t) for t in (err.allowed or ()) if not t.startswith("__")})
        if allowed:
            hints.append("expected " + ", ".join(allowed[:8]))
        return Diagnostic(Span(path, line, column, line, column + 1),
                          f"unexpected character {ch!r}", tuple(hints))
    return Diagnostic(Span(path, line, column), f"syntax error: {err}")


def _habit(path: str, text: str, line: int, column: int) -> Diagnostic | None:
    """A Modelica habit on the line of a syntax error, named with what to write instead."""
    lines = source_lines(text)
    if not 1 <= line <= len(lines):
        return None
    found = habits.explain(lines[line - 1], column, KEYWORDS)
    if found is None:
        return None
    habit, start, end = found
    return Diagnostic(Span(path, line, start, line, end), habit.message, (habit.hint,))



MAX_SYNTAX_ERRORS = 50
"""Reported per file; past that the rest of a file is usually one error cascading."""


@functools.cache
def _statement_lists() -> tuple[frozenset[str], frozenset]:
    """(the keywords that start a statement, section or class — `end`, `equation`,
    `parameter`, `connect`, …; the parser states of a list of statements: class bodies and
    equation sections), read off the parse table: a statement list is a state that can end
    its class (`end` is a valid next token) and shifts a keyword, and those keywords are the
    statement keywords. Derived so that new statements of the grammar recover too."""
    parser = lark_parser()
    keywords = {t.name for t in parser.terminals
                if t.pattern.type == "str" and t.pattern.value.isidentifier()}
    table = parser.parse_interactive("").parser_state.parse_conf.states
    starters, lists = set(), set()
    for state, actions in table.items():
        if "END" in actions:
            shifted = {k for k, (action, _) in actions.items() if action is Shift} & keywords
            if shifted:
                starters |= shifted
                lists.add(state)
    return frozenset(starters), frozenset(lists)


def every_syntax_error(text: str, path: str) -> list[Diagnostic]:
    """The syntax errors of a text the parser refused, all of them in one pass (panic-mode
    recovery on Lark's interactive parser). A ';' missing at the end of a line is inserted;
    any other error drops the broken statement: the parser goes back to the enclosing class
    body (or the top level) and skips to the next ';' or statement keyword. Errors inside a
    statement already reported are not reported again."""
    found = Collector("syntax errors", MAX_SYNTAX_ERRORS)
    interactive = lark_parser().parse_interactive(text)
    state, lexer = interactive.parser_state, interactive.lexer_thread
    table = state.parse_conf.states
    resync, _ = _statement_lists()
    tokens = lexer.lex(state)
    pending: list[Token] = []  # a token to feed again, or one the lexer read out of place
    quiet = skipping = False  # quiet: the current statement has had its error
    fed, last_error = None, None

    def report(diagnostic: Diagnostic) -> None:
        nonlocal quiet
        if not quiet:
            found.add(diagnostic.span, diagnostic.message, *diagnostic.hints)
        quiet = True

    while True:
        if pending:
            tok = pending.pop()
        else:
            try:
                tok = next(tokens)
            except StopIteration:
                tok = None
            except lark.exceptions.UnexpectedCharacters as err:
                report(_syntax_error(path, err, text))
                _skip_characters(lexer.state, text)
                tokens = lexer.lex(state)
                continue
            except lark.exceptions.UnexpectedToken as err:  # a terminal of another context
                pending.append(err.token)
                tokens = lexer.lex(state)
                continue
        if tok is None:
            end = Token.new_borrow_pos("$END", "", fed) if fed else Token("$END", "", 0, 1, 1)
            try:
                state.feed_token(end, True)
            except lark.exceptions.UnexpectedToken as err:
                report(_syntax_error(path, err, text))
            break
        if skipping:
            if tok.type == "SEMICOLON":
                skipping = quiet = False  # the broken statement ends here
                continue
            if not (tok.type in resync and tok.type in table[state.position]):
                continue
            skipping = False
        try:
            state.feed_token(tok)
        except lark.exceptions.UnexpectedToken as err:
            first_try = last_error != tok.start_pos  # each token is retried at most once
            last_error = tok.start_pos
            if first_try and fed is not None and _unfinished_line(err, text) is not None:
                report(_syntax_error(path, err, text))
                try:
                    state.feed_token(Token.new_borrow_pos("SEMICOLON", ";", fed))
                    pending.append(tok)
                    quiet = False  # the statement is complete now
                    continue
                except lark.exceptions.UnexpectedToken:
                    pass
            report(_syntax_error(path, err, text))
            _back_to_statement_list(state)
            if tok.type == "SEMICOLON":
                quiet = False  # the broken statement ends here
            elif first_try and tok.type in resync and tok.type in table[state.position]:
                pending.append(tok)
            else:
                skipping = True
            continue
        fed = tok
        if tok.type == "SEMICOLON" or tok.type in resync:
            quiet = False
    return found.diagnostics()


def _back_to_statement_list(state) -> None:
    """Pop the parser stack to the list of statements around the broken one (a class body
    or an equation section), else to the top level."""
    _, lists = _statement_lists()
    while len(state.state_stack) > 1 and state.position not in lists:
        state.state_stack.pop()
        state.value_stack.pop()


def _skip_characters(lexer_state, text: str) -> None:
    """Past a character no token starts with; past the rest of the line for an unclosed
    string or unit, whose remainder would read as names."""
    pos = lexer_state.line_ctr.char_pos
    end = pos + 1
    if text[pos:pos + 1] in ('"', "["):
        newline = text.find("\n", pos)
        end = len(text) if newline < 0 else newline
    lexer_state.line_ctr.feed(text[pos:end])
