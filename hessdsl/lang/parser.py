"""Text → Lark parse tree → AST. Syntax errors become diagnostics with a location."""

from __future__ import annotations

import difflib
import functools
import re

import lark
from lark import Token, Transformer, v_args
from lark.parsers.lalr_analysis import Shift

from hessdsl import diskcache
from hessdsl.diagnostics import (
    Collector,
    Diagnostic,
    HessError,
    Span,
    did_you_mean,
    source_lines,
)
from hessdsl.lang import ast, habits
from hessdsl.resources import grammar_path

KEYWORDS = (
    "model record connector package study type end within import extends parameter constant "
    "input output replaceable constrainedby redeclare partial flow equation initial connect if "
    "then elseif else and or not true false sweep in objective sustain for loop function "
    "algorithm assert"
).split()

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


@functools.cache
def _lark() -> lark.Lark:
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


def _span(path: str, meta) -> Span:
    if getattr(meta, "empty", False) or not hasattr(meta, "line"):
        return Span(path)
    return Span(path, meta.line, meta.column, meta.end_line, meta.end_column)


def _tok_span(path: str, tok: Token) -> Span:
    return Span(path, tok.line or 0, tok.column or 0, tok.end_line or 0, tok.end_column or 0)


def _unit_text(tok: Token | None) -> str | None:
    return None if tok is None else str(tok)[1:-1].strip()


_SIMPLE_ESCAPES = {"\\": "\\", '"': '"', "'": "'", "?": "?", "n": "\n", "t": "\t",
                   "r": "\r", "a": "\a", "b": "\b", "f": "\f", "v": "\v"}
_ESCAPE = re.compile(r"\\(?:x([0-9A-Fa-f]{2})|u([0-9A-Fa-f]{4})|U([0-9A-Fa-f]{8})|(.))")


def _unquote(tok: Token, path: str = "<string>") -> str:
    """The value of a string literal; an unknown escape is a located user error."""
    text = str(tok)[1:-1]
    if "\\" not in text:
        return text

    def replace(m: re.Match) -> str:
        code = m.group(1) or m.group(2) or m.group(3)
        if code is not None and int(code, 16) <= 0x10FFFF and \
                not 0xD800 <= int(code, 16) <= 0xDFFF:  # a lone surrogate cannot be printed
            return chr(int(code, 16))
        if m.group(4) in _SIMPLE_ESCAPES:
            return _SIMPLE_ESCAPES[m.group(4)]
        column = (tok.column or 0) + 1 + m.start()
        raise HessError(Diagnostic(
            Span(path, tok.line or 0, column, tok.line or 0, column + len(m.group(0))),
            f"unknown escape '{m.group(0)}' in a string",
            ("escapes are \\\\ \\\" \\n \\t \\r \\xNN \\uNNNN; write \\\\ for a backslash",)))

    return _ESCAPE.sub(replace, text)


def _check_not_keyword(path: str, tok: Token) -> None:
    if str(tok) in KEYWORDS:
        raise HessError(Diagnostic(_tok_span(path, tok),
                                   f"'{tok}' is a keyword and cannot be used as a name",
                                   ("choose another name",)))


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


class _ToAst(Transformer):
    """Builds AST nodes; `self.path` stamps every span."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def sp(self, meta) -> Span:
        return _span(self.path, meta)

    # -- names and leaves
    @v_args(meta=True)
    def name(self, meta, parts):
        for p in parts:
            _check_not_keyword(self.path, p)
        return ast.Ref(tuple(str(p) for p in parts), span=self.sp(meta))

    @v_args(meta=True)
    def number(self, meta, children):
        tok, unit = children
        return ast.Num(float(tok), str(tok), _unit_text(unit), span=self.sp(meta))

    @v_args(meta=True)
    def string(self, meta, children):
        return ast.Str(_unquote(children[0], self.path), span=self.sp(meta))

    @v_args(meta=True)
    def true(self, meta, _):
        return ast.Bool(True, span=self.sp(meta))

    @v_args(meta=True)
    def false(self, meta, _):
        return ast.Bool(False, span=self.sp(meta))

    def ref(self, children):
        return children[0]

    @v_args(meta=True)
    def cref(self, meta, children):
        names, subs = children[0::2], children[1::2]
        for p in names:
            _check_not_keyword(self.path, p)
        subscripts = tuple(s or () for s in subs) if any(subs) else ()
        return ast.Ref(tuple(str(p) for p in names), subscripts, span=self.sp(meta))

    def subscripts(self, children):
        return tuple(children)

    @v_args(meta=True)
    def colon(self, meta, _):
        return ast.Colon(span=self.sp(meta))

    @v_args(meta=True)
    def range_expr(self, meta, children):
        start, second, third = children
        step, stop = (None, second) if third is None else (second, third)
        unit = None
        if isinstance(stop, ast.Num) and stop.unit is not None:
            # `0:50:1200 [rad/s]`: the unit after a range is the whole range's, as in sweeps
            unit, stop = stop.unit, ast.Num(stop.value, stop.text, span=stop.span)
        return ast.Range(start, step, stop, unit, span=self.sp(meta))

    def description(self, children):
        return _unquote(children[0], self.path)

    # -- expressions
    @v_args(meta=True)
    def call(self, meta, children):
        func, *args = children
        if func.subscripts:
            raise HessError(Diagnostic(func.span, "a function name has no subscripts"))
        positional, named = [], []
        for a in args:
            if a is None:
                continue
            if isinstance(a, tuple):
                named.append(a)
            else:
                positional.append(a)
        return ast.Call(func.name, tuple(positional), tuple(named), span=self.sp(meta))

    def named_arg(self, children):
        return (str(children[0]), children[1])

    @v_args(meta=True)
    def binary(self, meta, children):
        left, op, right = children
        return ast.Binary(str(op), left, right, span=self.sp(meta))

    @v_args(meta=True)
    def compare(self, meta, children):
        left, op, right = children
        return ast.Binary(str(op), left, right, span=self.sp(meta))

    @v_args(meta=True)
    def pow_op(self, meta, children):
        return ast.Binary("^", children[0], children[1], span=self.sp(meta))

    @v_args(meta=True)
    def and_op(self, meta, children):
        return ast.Binary("and", children[0], children[1], span=self.sp(meta))

    @v_args(meta=True)
    def or_op(self, meta, children):
        return ast.Binary("or", children[0], children[1], span=self.sp(meta))

    @v_args(meta=True)
    def not_op(self, meta, children):
        return ast.Unary("not", children[0], span=self.sp(meta))

    @v_args(meta=True)
    def neg(self, meta, children):
        return ast.Unary("-", children[0], span=self.sp(meta))

    @v_args(meta=True)
    def pos(self, meta, children):
        return ast.Unary("+", children[0], span=self.sp(meta))

    @v_args(meta=True)
    def if_expr(self, meta, children):
        cond, then, *rest = children
        otherwise = rest.pop()
        branches = [(cond, then), *rest]
        return ast.If(tuple(branches), otherwise, span=self.sp(meta))

    def elseif_clause(self, children):
        return (children[0], children[1])

    @v_args(meta=True)
    def set_literal(self, meta, children):
        *items, unit = children
        return ast.SetLit(tuple(i for i in items if i is not None), _unit_text(unit),
                          span=self.sp(meta))

    @v_args(meta=True)
    def range_literal(self, meta, children):
        start, step, stop, unit = children
        unit = _unit_text(unit)
        if unit is None and isinstance(stop, ast.Num) and stop.unit is not None:
            # `300:50:500 [V]`: the number before the unit takes it first (LALR shifts); the
            # unit written after a range belongs to the whole range
            unit = stop.unit
            stop = ast.Num(stop.value, stop.text, span=stop.span)
        return ast.Range(start, step, stop, unit, span=self.sp(meta))

    def sweep_values(self, children):
        return children[0]

    # -- modifiers and declarations
    def class_mod(self, children):
        return tuple(c for c in children if c is not None)

    def binding(self, children):
        return children[0]

    @v_args(meta=True)
    def modification(self, meta, children):
        name, mods, value, desc = children
        return ast.Modification(name.name, value, mods or (), desc, span=self.sp(meta))

    @v_args(meta=True)
    def redeclaration(self, meta, children):
        cls, comp, mods = children
        return ast.Redeclaration((str(comp),), cls.name, mods or (), span=self.sp(meta))

    @v_args(meta=True)
    def component(self, meta, children):
        name, subs, mods, value, desc = children
        _check_not_keyword(self.path, name)
        return (str(name), subs or (), mods or (), value, desc, self.sp(meta))

    @v_args(meta=True)
    def declaration(self, meta, children):
        prefixes = []
        i = 0
        while isinstance(children[i], Token):
            prefixes.append(str(children[i]))
            i += 1
        type_ref = children[i]
        *components, constraint = children[i + 1:]
        name_, mods_, span_, desc_ = constraint or (None, (), ast.NO_SPAN, None)
        decls = []
        for name, subs, mods, value, desc, span in components:
            if desc is not None and desc_ is not None:
                raise HessError(Diagnostic(span_, f"'{name}' has a description and so does its "
                                                  "constraining clause",
                                           ("keep one: after the constraining clause, as in "
                                            "Modelica libraries",)))
            decls.append(ast.Declaration(tuple(prefixes), type_ref.name, name, mods, value,
                                         desc if desc is not None else desc_, span=span,
                                         type_span=type_ref.span, constraint=name_,
                                         constraint_mods=mods_, constraint_span=span_,
                                         subscripts=subs))
        return decls

    @v_args(meta=True)
    def constraining_clause(self, meta, children):
        base, mods, desc = children
        return base.name, mods or (), self.sp(meta), desc

    @v_args(meta=True)
    def extends_clause(self, meta, children):
        base, mods = children
        return ast.Extends(base.name, mods or (), span=self.sp(meta))

    @v_args(meta=True)
    def import_name(self, meta, children):
        return ast.Import(children[0].name, span=self.sp(meta))

    @v_args(meta=True)
    def import_all(self, meta, children):
        return ast.Import(children[0].name, wildcard=True, span=self.sp(meta))

    @v_args(meta=True)
    def import_alias(self, meta, children):
        return ast.Import(children[1].name, alias=str(children[0]), span=self.sp(meta))

    @v_args(meta=True)
    def sweep_stmt(self, meta, children):
        return ast.Sweep(children[0].name, children[1], span=self.sp(meta))

    @v_args(meta=True)
    def objective_stmt(self, meta, children):
        return ast.Objective(children[0], children[1], span=self.sp(meta))

    @v_args(meta=True)
    def sustain_stmt(self, meta, children):
        return ast.Sustain(tuple(c.name for c in children), span=self.sp(meta))

    @v_args(meta=True)
    def equation(self, meta, children):
        lhs, rhs, desc = children
        return ast.Equation(lhs, rhs, desc, span=self.sp(meta))

    @v_args(meta=True)
    def assert_equation(self, meta, children):
        condition, message = children
        return ast.Assert(condition, _unquote(message, self.path), span=self.sp(meta))

    @v_args(meta=True)
    def connect(self, meta, children):
        return ast.Connect(children[0], children[1], span=self.sp(meta))

    @v_args(meta=True)
    def for_equation(self, meta, children):
        iterator, values, *equations = children
        _check_not_keyword(self.path, iterator)
        return ast.For(str(iterator), values, tuple(equations), span=self.sp(meta))

    def equation_section(self, children):
        return ("equation", tuple(children))

    def initial_section(self, children):
        return ("initial", tuple(children))

    def algorithm_section(self, children):
        return ("algorithm", tuple(children))

    @v_args(meta=True)
    def statement(self, meta, children):
        target, value, desc = children
        return ast.Assign(target, value, desc, span=self.sp(meta))

    # -- classes
    @v_args(meta=True)
    def type_def(self, meta, children):
        name, base, mods, desc = children
        return ast.ClassDef("type", str(name), desc, type_base=base.name, type_mods=mods or (),
                            span=self.sp(meta))

    @v_args(meta=True)
    def class_def(self, meta, children):
        partial = children[0] is not None
        i = 1
        kind, name, desc = str(children[i]), children[i + 1], children[i + 2]
        end_name = children[-1]
        span = self.sp(meta)
        if str(end_name) != str(name):
            raise HessError(Diagnostic(
                _tok_span(self.path, end_name),
                f"'end {end_name};' closes {kind} '{name}'",
                (f"write 'end {name};'",)))
        buckets: dict[str, list] = {k: [] for k in
                                    ("extends", "decl", "cls", "imp", "sweep", "obj",
                                              "sustain")}
        equations: list = []
        initial: list = []
        algorithm: list = []
        for el in children[i + 3:-1]:
            if isinstance(el, list):
                buckets["decl"].extend(el)
            elif isinstance(el, ast.Extends):
                buckets["extends"].append(el)
            elif isinstance(el, ast.ClassDef):
                buckets["cls"].append(el)
            elif isinstance(el, ast.Import):
                buckets["imp"].append(el)
            elif isinstance(el, ast.Sweep):
                buckets["sweep"].append(el)
            elif isinstance(el, ast.Objective):
                buckets["obj"].append(el)
            elif isinstance(el, ast.Sustain):
                buckets["sustain"].append(el)
            elif isinstance(el, tuple) and el and el[0] == "equation":
                equations.extend(el[1])
            elif isinstance(el, tuple) and el and el[0] == "initial":
                initial.extend(el[1])
            elif isinstance(el, tuple) and el and el[0] == "algorithm":
                algorithm.extend(el[1])
        return ast.ClassDef(
            kind, str(name), desc, partial,
            extends=tuple(buckets["extends"]), declarations=tuple(buckets["decl"]),
            classes=tuple(buckets["cls"]), imports=tuple(buckets["imp"]),
            equations=tuple(equations), initial_equations=tuple(initial),
            algorithm=tuple(algorithm), sweeps=tuple(buckets["sweep"]),
            objectives=tuple(buckets["obj"]), sustains=tuple(buckets["sustain"]), span=span)

    def within_clause(self, children):
        return ("within", children[0].name)

    def start(self, children):
        within = None
        imports, classes = [], []
        for c in children:
            if isinstance(c, tuple) and c[0] == "within":
                within = c[1]
            elif isinstance(c, ast.Import):
                imports.append(c)
            elif isinstance(c, ast.ClassDef):
                classes.append(c)
        return ast.File(self.path, within, tuple(imports), tuple(classes))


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


def keyword_hint(word: str) -> str:
    """"'equaton' is not a keyword: did you mean 'equation'?" for a near-miss, else ''."""
    if word in KEYWORDS:
        return ""
    close = difflib.get_close_matches(word, KEYWORDS, n=1, cutoff=0.65)
    return f"'{word}' is not a keyword: did you mean '{close[0]}'?" if close else ""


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
                _span(path, meta), f"nested more than {MAX_NESTING} levels deep",
                ("split long expressions with intermediate variables, and deep class or "
                 "modifier nesting into separate classes",)))
        stack.extend((c, depth + 1) for c in node.children if isinstance(c, lark.Tree))


MAX_SYNTAX_ERRORS = 50
"""Reported per file; past that the rest of a file is usually one error cascading."""


@functools.cache
def _statement_lists() -> tuple[frozenset[str], frozenset]:
    """(the keywords that start a statement, section or class — `end`, `equation`,
    `parameter`, `connect`, …; the parser states of a list of statements: class bodies and
    equation sections), read off the parse table: a statement list is a state that can end
    its class (`end` is a valid next token) and shifts a keyword, and those keywords are the
    statement keywords. Derived so that new statements of the grammar recover too."""
    parser = _lark()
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


def _every_syntax_error(text: str, path: str) -> list[Diagnostic]:
    """The syntax errors of a text the parser refused, all of them in one pass (panic-mode
    recovery on Lark's interactive parser). A ';' missing at the end of a line is inserted;
    any other error drops the broken statement: the parser goes back to the enclosing class
    body (or the top level) and skips to the next ';' or statement keyword. Errors inside a
    statement already reported are not reported again."""
    found = Collector("syntax errors", MAX_SYNTAX_ERRORS)
    interactive = _lark().parse_interactive(text)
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


def parse(text: str, path: str = "<string>") -> ast.File:
    """Parse one .hess text; raises HessError with a located diagnostic for every syntax
    error."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # line numbers as source_lines
    try:
        tree = _lark().parse(text)
    except lark.exceptions.UnexpectedInput:
        raise HessError(_every_syntax_error(text, path)) from None
    _check_depth(tree, path)
    try:
        return _ToAst(path).transform(tree)
    except lark.exceptions.VisitError as err:
        if isinstance(err.orig_exc, HessError):
            raise err.orig_exc from None
        raise

