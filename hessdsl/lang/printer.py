"""AST → .hess text: the inverse of the parser, for round trips and generated models.

``parse(unparse(tree)) == tree`` for every tree the parser produces (spans aside). Expressions
get the fewest parentheses their precedence needs; from loosest to tightest binding:

    if … then … else  <  or  <  and  <  not  <  comparison  <  + -  <  * /  <  unary -  <  ^

Binary operators are left-associative except ``^``, which is right-associative and whose
base must be an atom (``-x^2`` is ``-(x^2)``; ``(-x)^2`` keeps its parentheses). Comparisons
do not chain. Class elements are printed in a fixed order (imports, extends, declarations,
nested classes, sweeps, objective, equations, initial equations), one declaration per line.
"""

from __future__ import annotations

from hessdsl.lang import ast

INDENT = "  "
LINE_WIDTH = 100
"""Longer extends clauses are printed one modifier per line (as a person writes them)."""

# Precedence levels: a sub-expression is wrapped in parentheses when its level is lower
# than the level its position requires.
IF, OR, AND, NOT, COMPARE, ADD, MUL, UNARY, POWER, ATOM = range(10)

_BINARY_LEVEL = {"or": OR, "and": AND, "+": ADD, "-": ADD, "*": MUL, "/": MUL, "^": POWER,
                 "<": COMPARE, "<=": COMPARE, ">": COMPARE, ">=": COMPARE, "==": COMPARE,
                 "<>": COMPARE}

_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\r": "\\r", "\t": "\\t"}


def quote(text: str) -> str:
    """A .hess string literal whose value is ``text`` (escapes as the parser reads them)."""
    out = []
    for ch in text:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\x{ord(ch):02x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def name(parts: ast.Name) -> str:
    return ".".join(parts)


def _unit(unit: str | None) -> str:
    return "" if unit is None else f" [{unit}]"


# ---- expressions -------------------------------------------------------------------------


def level(e: ast.Expr) -> int:
    """How tightly an expression binds when printed without parentheses."""
    if isinstance(e, ast.If):
        return IF
    if isinstance(e, ast.Binary):
        return _BINARY_LEVEL[e.op]
    if isinstance(e, ast.Unary):
        return NOT if e.op == "not" else UNARY
    return ATOM


def expr(e: ast.Expr, required: int = IF) -> str:
    """Text of ``e``, in parentheses when it binds looser than ``required``."""
    text = _expr(e)
    return f"({text})" if level(e) < required else text


def _numbers(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


def _expr(e: ast.Expr) -> str:
    if isinstance(e, ast.Num):
        return e.text + _unit(e.unit)
    if isinstance(e, ast.Str):
        return quote(e.value)
    if isinstance(e, ast.Bool):
        return "true" if e.value else "false"
    if isinstance(e, ast.Ref):
        return cref(e)
    if isinstance(e, ast.Colon):
        return ":"
    if isinstance(e, ast.Table):  # an elaborated lookup: its points written out
        points = [_numbers(g) for g in e.grid]
        if len(e.grid) == 2:
            n = len(e.grid[1])
            rows = [_numbers(e.values[i:i + n]) for i in range(0, len(e.values), n)]
            points.append("{" + ", ".join(rows) + "}")
        else:
            points.append(_numbers(e.values))
        args = points + [expr(a) for a in e.args] + [f"extrapolation = {quote(e.extrapolation)}"]
        return f"interpolate({', '.join(args)})"
    if isinstance(e, ast.Call):
        args = [expr(a) for a in e.args] + [f"{k} = {expr(v)}" for k, v in e.kwargs]
        return f"{name(e.func)}({', '.join(args)})"
    if isinstance(e, ast.Unary):
        if e.op == "not":
            return "not " + expr(e.operand, NOT)
        operand = expr(e.operand, UNARY)
        # "- -x" rather than "--x": clearer, and safe should '--' ever become a token
        sep = " " if operand[:1] in "+-" else ""
        return e.op + sep + operand
    if isinstance(e, ast.Binary):
        lvl = _BINARY_LEVEL[e.op]
        if e.op == "^":  # right-associative; the base is an atom, the exponent a unary
            return f"{expr(e.left, ATOM)}^{expr(e.right, UNARY)}"
        if lvl == COMPARE:  # comparisons do not chain: both sides are arithmetic
            return f"{expr(e.left, ADD)} {e.op} {expr(e.right, ADD)}"
        if lvl == MUL:  # written tight, as in the standard library: m*a + 0.5*rho*v^2
            return f"{expr(e.left, MUL)}{e.op}{expr(e.right, UNARY)}"
        return f"{expr(e.left, lvl)} {e.op} {expr(e.right, lvl + 1)}"
    if isinstance(e, ast.If):
        (cond, value), *rest = e.branches
        out = f"if {expr(cond)} then {expr(value)}"
        for c, v in rest:
            out += f" elseif {expr(c)} then {expr(v)}"
        return out + f" else {expr(e.otherwise)}"
    if isinstance(e, ast.SetLit):
        return "{" + ", ".join(expr(i) for i in e.items) + "}" + _unit(e.unit)
    if isinstance(e, ast.Range):
        step = "" if e.step is None else f"{expr(e.step, ADD)}:"
        return f"{expr(e.start, ADD)}:{step}{expr(e.stop, ADD)}" + _unit(e.unit)
    raise TypeError(f"cannot print {type(e).__name__}")


# ---- modifiers and elements --------------------------------------------------------------


def _description(text: str | None) -> str:
    return "" if text is None else " " + quote(text)


def modifier(m: ast.Mod) -> str:
    if isinstance(m, ast.Redeclaration):
        return f"redeclare {name(m.class_name)} {name(m.path)}{modifiers(m.mods)}"
    out = name(m.path) + modifiers(m.mods)
    if m.value is not None:
        out += " = " + expr(m.value)
    return out + _description(m.description)


def modifiers(mods: tuple[ast.Mod, ...]) -> str:
    return "(" + ", ".join(modifier(m) for m in mods) + ")" if mods else ""


def subscripts(items: tuple[ast.Expr, ...]) -> str:
    return "[" + ", ".join(expr(i) for i in items) + "]" if items else ""


def cref(r: ast.Ref) -> str:
    """`p[2].cell.V`: each part with its subscripts."""
    subs = r.subscripts or ((),) * len(r.name)
    return ".".join(part + subscripts(s) for part, s in zip(r.name, subs, strict=True))


def declaration(d: ast.Declaration) -> str:
    prefixes = "".join(p + " " for p in d.prefixes)
    out = f"{prefixes}{name(d.type_name)} {d.name}{subscripts(d.subscripts)}{modifiers(d.mods)}"
    if d.value is not None:
        out += " = " + expr(d.value)
    if d.constraint is not None:
        out += f" constrainedby {name(d.constraint)}{modifiers(d.constraint_mods)}"
    return out + _description(d.description) + ";"


def _range_bound(e: ast.Expr) -> str:
    """A bound of a sweep range: a signed number, or an expression in parentheses."""
    if isinstance(e, ast.Num) or (isinstance(e, ast.Unary) and e.op in "+-" and
                                  _range_bound(e.operand)[0] != "("):
        return expr(e)
    return f"({expr(e)})"


def sweep_values(v: ast.SetLit | ast.Range) -> str:
    if isinstance(v, ast.SetLit):
        return expr(v)
    bounds = ":".join(_range_bound(b) for b in (v.start, v.step, v.stop))
    return bounds + _unit(v.unit)


def import_clause(i: ast.Import) -> str:
    if i.alias is not None:
        return f"import {i.alias} = {name(i.path)};"
    return f"import {name(i.path)}{'.*' if i.wildcard else ''};"


def equation(e: ast.Equation | ast.Connect | ast.For | ast.Assert, indent: str = "") -> str:
    if isinstance(e, ast.Assert):
        return f"assert({expr(e.condition)}, {expr(ast.Str(e.message))});"
    if isinstance(e, ast.Connect):
        return f"connect({cref(e.a)}, {cref(e.b)});"
    if isinstance(e, ast.For):
        inner = [f"{indent}{INDENT}{equation(x, indent + INDENT)}" for x in e.equations]
        return "\n".join([f"for {e.iterator} in {expr(e.range)} loop", *inner,
                          f"{indent}end for;"])
    return f"{expr(e.lhs)} = {expr(e.rhs)}{_description(e.description)};"


def extends_clause(x: ast.Extends, indent: str) -> str:
    """On one line when it fits in LINE_WIDTH, else one modifier per line."""
    line = f"{indent}extends {name(x.base)}{modifiers(x.mods)};"
    if len(line) <= LINE_WIDTH or not x.mods:
        return line
    body = ",\n".join(indent + INDENT + modifier(m) for m in x.mods)
    return f"{indent}extends {name(x.base)}(\n{body});"


def class_def(c: ast.ClassDef, indent: str = "") -> str:
    if c.kind == "type":
        return (f"{indent}type {c.name} = {name(c.type_base or ('Real',))}"
                f"{modifiers(c.type_mods)}{_description(c.description)};")
    inner = indent + INDENT
    lines = [f"{indent}{'partial ' if c.partial else ''}{c.kind} {c.name}"
             f"{_description(c.description)}"]
    lines += [inner + import_clause(i) for i in c.imports]
    lines += [extends_clause(x, inner) for x in c.extends]
    lines += [inner + declaration(d) for d in c.declarations]
    lines += [class_def(k, inner) for k in c.classes]
    lines += [f"{inner}sweep {name(s.path)} in {sweep_values(s.values)};" for s in c.sweeps]
    lines += [inner + objective(o) for o in c.objectives]
    lines += [inner + sustain(x) for x in c.sustains]
    for keyword, items in (("equation", c.equations), ("initial equation", c.initial_equations)):
        if items:
            lines.append(f"{indent}{keyword}")
            lines += [inner + equation(e, inner) for e in items]
    if c.algorithm:
        lines.append(f"{indent}algorithm")
        lines += [f"{inner}{cref(a.target)} := {expr(a.value)}{_description(a.description)};"
                  for a in c.algorithm]
    lines.append(f"{indent}end {c.name};")
    return "\n".join(lines)


def objective(o: ast.Objective) -> str:
    return f"objective {expr(o.expr)}{_description(o.description)};"


def sustain(x: ast.Sustain) -> str:
    return f"sustain {', '.join(name(p) for p in x.paths)};"


def file(f: ast.File) -> str:
    parts = []
    if f.within is not None:
        parts.append(f"within {name(f.within)};")
    if f.imports:
        parts.append("\n".join(import_clause(i) for i in f.imports))
    parts += [class_def(c) for c in f.classes]
    return "\n\n".join(parts) + "\n"


def unparse(node) -> str:
    """.hess text of a File, ClassDef, Expr or any class element."""
    if isinstance(node, ast.File):
        return file(node)
    if isinstance(node, ast.ClassDef):
        return class_def(node) + "\n"
    if isinstance(node, ast.Expr):
        return expr(node)
    if isinstance(node, ast.Declaration):
        return declaration(node)
    if isinstance(node, (ast.Modification, ast.Redeclaration)):
        return modifier(node)
    if isinstance(node, (ast.Equation, ast.Connect, ast.For, ast.Assert)):
        return equation(node)
    if isinstance(node, ast.Import):
        return import_clause(node)
    if isinstance(node, ast.Extends):
        return f"extends {name(node.base)}{modifiers(node.mods)};"
    if isinstance(node, ast.Sweep):
        return f"sweep {name(node.path)} in {expr(node.values)};"
    if isinstance(node, ast.Objective):
        return objective(node)
    if isinstance(node, ast.Sustain):
        return sustain(node)
    raise TypeError(f"cannot print {type(node).__name__}")
