"""Lark parse tree → AST: one transformer rule per grammar rule, each node stamped with its
span; names that are keywords and unknown string escapes are refused at their place."""

from __future__ import annotations

import re

from lark import Token, Transformer, v_args

from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.lang import ast
from hessdsl.lang.builtins import KEYWORDS


def meta_span(path: str, meta) -> Span:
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



def _node(make):
    """A rule whose children are, in order, the fields of the node ``make`` builds."""

    @v_args(meta=True)
    def rule(self, meta, children):
        return make(*children, span=self.sp(meta))

    return rule


def _operator(make, op: str):
    """A rule for a fixed operator (`not`, unary `-`, `^`, `and`, …) on its operands."""

    @v_args(meta=True)
    def rule(self, meta, children):
        return make(op, *children, span=self.sp(meta))

    return rule


# The ClassDef field that collects each kind of class member (declarations and sections aside).
_MEMBER_OF = {ast.Extends: "extends", ast.ClassDef: "classes", ast.Import: "imports",
              ast.Sweep: "sweeps", ast.Objective: "objectives", ast.Sustain: "sustains"}
_MEMBER_FIELDS = ("declarations", "equations", "initial_equations", "algorithm",
                  *_MEMBER_OF.values())


class ToAst(Transformer):
    """Builds AST nodes; `self.path` stamps every span."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def sp(self, meta) -> Span:
        return meta_span(self.path, meta)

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

    compare = binary
    pow_op = _operator(ast.Binary, "^")
    and_op = _operator(ast.Binary, "and")
    or_op = _operator(ast.Binary, "or")
    not_op = _operator(ast.Unary, "not")
    neg = _operator(ast.Unary, "-")
    pos = _operator(ast.Unary, "+")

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

    objective_stmt = _node(ast.Objective)

    @v_args(meta=True)
    def sustain_stmt(self, meta, children):
        return ast.Sustain(tuple(c.name for c in children), span=self.sp(meta))

    equation = _node(ast.Equation)

    @v_args(meta=True)
    def assert_equation(self, meta, children):
        condition, message = children
        return ast.Assert(condition, _unquote(message, self.path), span=self.sp(meta))

    connect = _node(ast.Connect)

    @v_args(meta=True)
    def for_equation(self, meta, children):
        iterator, values, *equations = children
        _check_not_keyword(self.path, iterator)
        return ast.For(str(iterator), values, tuple(equations), span=self.sp(meta))

    def equation_section(self, children):
        return ("equations", tuple(children))

    def initial_section(self, children):
        return ("initial_equations", tuple(children))

    def algorithm_section(self, children):
        return ("algorithm", tuple(children))

    statement = _node(ast.Assign)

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
        members: dict[str, list] = {field: [] for field in _MEMBER_FIELDS}
        for el in children[i + 3:-1]:
            if isinstance(el, list):
                members["declarations"].extend(el)
            elif isinstance(el, tuple) and el and el[0] in members:  # a section's equations
                members[el[0]].extend(el[1])
            elif type(el) in _MEMBER_OF:
                members[_MEMBER_OF[type(el)]].append(el)
        return ast.ClassDef(kind, str(name), desc, partial, span=span,
                            **{f: tuple(items) for f, items in members.items()})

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
