"""What the language server knows about the open .hess files, and its answers: plain values
(1-based lines and columns, as in `Span`), no protocol types — hessdsl/lsp/server.py
converts them.

Diagnostics are `hess check`'s own (`check_file` through a `Library` that reads the editor's
unsaved texts), so the editor shows the messages, locations and hints of the command line.
The check also leaves the parsed files, the class entries and the elaborated models behind;
hover, go-to-definition and completion answer from those (the last ones that parsed while the
user is typing), without parsing again.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hessdsl.compile.check import Checked, check_file
from hessdsl.diagnostics import Diagnostic, HessError, Span, source_lines
from hessdsl.lang import ast
from hessdsl.lang.builtins import ATTRIBUTES, FUNCTIONS, KEYWORDS
from hessdsl.lang.printer import modifiers
from hessdsl.model import units
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatModel, FlatVar
from hessdsl.model.library import BUILTIN_TYPES, ClassEntry, Library, library_roots

Pos = tuple[int, int]  # (line, column), 1-based


@dataclass
class Location:
    path: str
    span: Span


@dataclass
class Hover:
    markdown: str
    span: Span  # the name hovered


@dataclass
class Completion:
    label: str
    kind: str  # class, package, component, parameter, constant, variable, function, unit
    detail: str = ""


@dataclass
class Symbol:
    name: str
    kind: str  # a class kind, component, parameter, constant, variable, equations, sweep
    span: Span  # the whole element
    name_span: Span
    detail: str = ""
    children: list[Symbol] = field(default_factory=list)


@dataclass
class Fix:
    title: str
    span: Span  # the text to replace
    new_text: str
    diagnostic: Diagnostic


@dataclass
class Model:
    """The parse and the elaborated classes of a file, from its last check that parsed."""

    lib: Library
    tree: ast.File
    checked: list[Checked]
    _values: dict = field(default_factory=dict, repr=False)

    def flats(self, qname: str) -> list[Checked]:
        return [c for c in self.checked if c.flat is not None and c.flat.name == qname]


@dataclass
class Analysis:
    path: str
    text: str
    diagnostics: list[Diagnostic]
    depends_on: set[str]
    model: Model | None  # None until the file has parsed once


class Workspace:
    """The open documents (unsaved texts by path) and their last analyses."""

    def __init__(self, lib_paths=()):
        self.lib_paths = list(lib_paths)
        self.buffers: dict[str, str] = {}
        self.analyses: dict[str, Analysis] = {}
        self._parsed: dict = {}  # path -> (text, tree): shared by every check

    def analyse(self, path: str) -> Analysis:
        lib = Library(library_roots(path, self.lib_paths), self.buffers, self._parsed)
        checked, problems, lib = check_file(path, self.lib_paths, lib)
        previous = self.analyses.get(path)
        tree = lib.files.get(path)
        model = Model(lib, tree, checked) if tree is not None else (
            previous.model if previous else None)
        text = self.buffers.get(path) or lib.texts.get(path, "")
        analysis = Analysis(path, text, problems, set(lib.texts) | {path}, model)
        self.analyses[path] = analysis
        return analysis

    def dependents(self, path: str) -> list[str]:
        """Open documents whose last check read ``path`` (and so may change with it)."""
        return [p for p, a in self.analyses.items()
                if p != path and p in self.buffers and path in a.depends_on]


# ---- names under the cursor ----------------------------------------------------------------

_IDENT = re.compile(r"[A-Za-z_][A-Za-z_0-9]*")
_DOTTED = re.compile(r"[A-Za-z_][A-Za-z_0-9]*(?:\s*\.\s*[A-Za-z_][A-Za-z_0-9]*)*")


def dotted_name_at(text: str, pos: Pos) -> tuple[list[str], int, Span] | None:
    """(parts of the dotted name at ``pos``, index of the part under the cursor, span of that
    part) — the cursor may sit just after the name."""
    lines = source_lines(text)
    line, column = pos
    if not 1 <= line <= len(lines):
        return None
    for m in _DOTTED.finditer(lines[line - 1]):
        if m.start() + 1 <= column <= m.end() + 1:
            parts, index, part_span = [], 0, None
            for p in _IDENT.finditer(m.group()):
                start = m.start() + p.start() + 1
                if start <= column <= start + len(p.group()):
                    index, part_span = len(parts), Span("", line, start, line,
                                                        start + len(p.group()))
                parts.append(p.group())
            if part_span is None:
                return None
            return parts, index, part_span
    return None


def _children(node) -> list:
    out = []
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        items = value if isinstance(value, tuple) else (value,)
        for item in items:
            if isinstance(item, tuple):  # (name, expr) keyword arguments, if branches
                out.extend(x for x in item if dataclasses.is_dataclass(x))
            elif dataclasses.is_dataclass(item) and not isinstance(item, Span):
                out.append(item)
    return out


def _start(span: Span) -> Pos:
    return span.line, span.column


def _contains(node, pos: Pos) -> bool:
    span = getattr(node, "span", None)
    if not isinstance(span, Span) or span.line <= 0:
        return False
    start = _start(span)
    if isinstance(node, ast.Declaration) and node.type_span.line > 0:
        start = min(start, _start(node.type_span))
    return start <= pos <= (span.end_line, span.end_column)


def node_chain(tree: ast.File, pos: Pos) -> list:
    """The nodes around ``pos``, outermost first."""
    chain: list = []
    level = list(tree.classes) + list(tree.imports)
    while True:
        inner = next((n for n in level if _contains(n, pos)), None)
        if inner is None:
            return chain
        chain.append(inner)
        level = _children(inner)


# ---- resolution ----------------------------------------------------------------------------


class Resolver:
    """Names of one file, resolved against its library and elaborated models."""

    def __init__(self, model: Model):
        self.model = model
        self.lib = model.lib

    def entry_of(self, chain: list) -> tuple[ClassEntry | None, ClassEntry | None]:
        """(the top-level class, the innermost class) of a node chain, as library entries."""
        classes = [n for n in chain if isinstance(n, ast.ClassDef)]
        if not classes:
            return None, None
        try:
            top = next(e for e in self.lib.entries_of_file(self.model.tree)
                       if e.node is classes[0])
        except (HessError, StopIteration):
            return None, None
        inner = top
        for c in classes[1:]:
            inner = self.lib.child(inner, c.name) or inner
        return top, inner

    def resolve_class(self, scope: ClassEntry | None, name: list[str]) -> ClassEntry | None:
        try:
            found = self.lib.resolve(scope, tuple(name), Span(self.model.tree.path),
                                     self.model.tree)
        except HessError:
            return None
        return found if isinstance(found, ClassEntry) else None

    def member(self, owner: ClassEntry, name: str, seen=()) -> tuple[ast.Declaration,
                                                                     ClassEntry] | None:
        """The declaration of ``name`` in a class or the classes it extends."""
        if owner.node is None or owner.qname in seen:
            return None
        decl = owner.node.declaration(name)
        if decl is not None:
            return decl, owner
        for ext in owner.node.extends:
            base = self.resolve_class(owner, list(ext.base))
            hit = base and self.member(base, name, (*seen, owner.qname))
            if hit:
                return hit
        return None

    def members(self, owner: ClassEntry, seen=()) -> list[tuple[ast.Declaration, ClassEntry]]:
        if owner.node is None or owner.qname in seen:
            return []
        out = []
        for ext in owner.node.extends:
            base = self.resolve_class(owner, list(ext.base))
            if base is not None:
                out += self.members(base, (*seen, owner.qname))
        return out + [(d, owner) for d in owner.node.declarations]

    def walk(self, root: ClassEntry, path: list[str], flat: FlatModel | None):
        """Follow a component path from ``root``: (declaration, declaring class, class of the
        element or None for a variable) of its last part, or None."""
        owner: ClassEntry | None = root
        for i, part in enumerate(path):
            if owner is None:
                return None
            hit = self.member(owner, part)
            if hit is None:
                return None
            decl, declaring = hit
            full = ".".join(path[:i + 1])
            owner = None
            if flat is not None and full in flat.components:  # the class after redeclaration
                owner = self.lib.find(tuple(flat.components[full].split(".")))
            elif decl.type_name not in [(t,) for t in BUILTIN_TYPES]:
                owner = self.resolve_class(declaring, list(decl.type_name))
                if owner is not None and owner.kind == "type":
                    owner = None
            if i == len(path) - 1:
                return decl, declaring, owner
        return None


@dataclass
class _Target:
    """What the name under the cursor is, as far as the syntax tells."""

    parts: list[str]  # the name up to the part under the cursor
    span: Span
    instance_prefix: list[str] | None  # component path it is relative to; None: a class name
    chain: list


def _target(model: Model, text: str, pos: Pos) -> _Target | None:
    found = dotted_name_at(text, pos)
    if found is None:
        return None
    parts, index, span = found
    chain = node_chain(model.tree, pos)
    names = parts[:index + 1]
    inner = next((n for n in reversed(chain) if not isinstance(n, ast.Expr)), None)
    if chain and isinstance(chain[-1], (ast.Ref, ast.Call)):
        return _Target(names, span, [], chain)  # in scope: a component, else a class
    if isinstance(inner, ast.Declaration):
        on_type = inner.type_span.line and _start(span) < _start(inner.span)
        return _Target(names, span, None if on_type else [], chain)
    if isinstance(inner, ast.Modification):
        prefix = []
        for n in chain:
            if isinstance(n, ast.Declaration):
                prefix = [n.name]
            elif isinstance(n, ast.Modification) and n is not inner:
                prefix += list(n.path)
            elif isinstance(n, ast.Extends):
                prefix = []
        return _Target(names, span, prefix, chain)
    if isinstance(inner, (ast.Sweep, ast.Sustain)):
        return _Target(names, span, [], chain)
    return _Target(names, span, None, chain)  # extends, import, redeclare, class headers


# ---- hover and definition --------------------------------------------------------------------


def _located(analysis: Analysis, pos: Pos):
    """(model, target, resolver, top-level class, innermost class) of the name at ``pos``."""
    model = analysis.model
    target = _target(model, analysis.text, pos) if model is not None else None
    if target is None:
        return None
    r = Resolver(model)
    return (model, target, r, *r.entry_of(target.chain))


def hover(analysis: Analysis, pos: Pos, others: list[Analysis] = ()) -> Hover | None:
    """What the name at ``pos`` is. ``others``: the other open files; a parameter of a model
    also shows its value in each open study that uses the model."""
    found = _located(analysis, pos)
    if found is None:
        return None
    model, target, r, top, scope = found
    span = dataclasses.replace(target.span, path=analysis.path)
    if target.instance_prefix is not None and top is not None:
        text = _instance_hover(model, r, top, scope, target)
        if text and scope is top:
            text += _in_studies(others, top.name, ".".join(target.instance_prefix +
                                                           target.parts))
        if text:
            return Hover(text, span)
    entry = r.resolve_class(scope, target.parts)
    if entry is not None:
        return Hover(_class_hover(entry), span)
    if len(target.parts) == 1 and target.parts[0] in FUNCTIONS:
        return Hover(f"built-in function `{target.parts[0]}()`", span)
    return None


def _instance_hover(model: Model, r: Resolver, top: ClassEntry, scope: ClassEntry | None,
                    target: _Target) -> str | None:
    path = target.instance_prefix + target.parts
    if scope is not top:  # in a nested class: its own elements, no elaborated model
        hit = r.walk(scope, target.parts, None) if scope else None
        return _declaration_hover(".".join(target.parts), *hit) if hit else None
    runs = model.flats(top.name)
    name = ".".join(path)
    flat = runs[0].flat if runs else None
    if flat is not None and name in flat.variables:
        hit = r.walk(top, path, flat)
        declared = ".".join(hit[0].type_name) if hit else flat.variables[name].base_type
        return _variable_hover(model, runs[0], flat.variables[name], declared)
    if flat is not None and name in flat.components:
        classes = list(dict.fromkeys(c.flat.components.get(name) for c in runs))
        entry = model.lib.find(tuple(classes[0].split(".")))
        head = f"**component** `{name}`: {_kind(entry)} `{classes[0]}`"
        if len(classes) > 1:
            head = (f"**component** `{name}`: one of " + ", ".join(f"`{c}`" for c in classes)
                    + " (a class sweep)")
        hit = r.walk(top, path, flat)
        desc = hit[0].description if hit else None
        return "\n\n".join(x for x in (head, desc, entry.node.description if entry and
                                       entry.node else None) if x)
    hit = r.walk(top, path, flat)
    return _declaration_hover(name, *hit) if hit else None


def _in_studies(others: list[Analysis], qname: str, name: str) -> str:
    """`in PaperStudy (hess.hp.E): = 30 kW·h at hess.gamma = 0.5` for each open study with a
    component of class ``qname``."""
    out = []
    for other in others:
        for run in other.model.checked if other.model else ():
            if not run.sweeps or run.flat is None:
                continue
            for path, cls in run.flat.components.items():
                var = run.flat.variables.get(f"{path}.{name}") if path else None
                if var is not None and var.is_parameter and (
                        cls == qname or qname in run.flat.component_bases.get(path, ())):
                    value = _value_text(other.model, run, var)
                    out.append(f"in `{run.flat.name}` (`{var.name}`): {value}")
            break  # the first class choice of a study: values rarely differ between them
    return "".join(f"\n\n{line}" for line in dict.fromkeys(out))


def _declaration_hover(name: str, decl: ast.Declaration, declaring: ClassEntry,
                       cls: ClassEntry | None) -> str:
    kind = " ".join(decl.prefixes) or ("component" if cls else "variable")
    head = f"**{kind}** `{name}`: `{'.'.join(decl.type_name)}`"
    lines = [head, decl.description or "", f"declared in `{declaring.name}`"]
    return "\n\n".join(x for x in lines if x)


def _kind(entry: ClassEntry | None) -> str:
    if entry is None:
        return "class"
    return ("partial " if entry.node is not None and entry.node.partial else "") + entry.kind


def _class_hover(entry: ClassEntry) -> str:
    out = [f"**{_kind(entry)}** `{entry.name}`"]
    if entry.node is not None and entry.node.description:
        out.append(entry.node.description)
    if entry.node is not None and entry.node.kind == "type" and entry.node.type_base:
        out.append(f"= `{'.'.join(entry.node.type_base)}{modifiers(entry.node.type_mods)}`")
    if entry.file is not None and entry.node is not None:
        out.append(f"declared in `{_short(entry.file.path)}:{entry.node.span.line}`")
    elif entry.directory is not None:
        out.append(f"the folder `{_short(str(entry.directory))}`")
    return "\n\n".join(out)


def _short(path: str) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return path


def _variable_hover(model: Model, run: Checked, var: FlatVar, declared: str) -> str:
    unit = f" [{var.unit}]" if var.unit else ""
    out = [f"**{var.variability}** `{var.name}`: `{declared}`{unit}"]
    if var.description:
        out.append(var.description)
    if var.is_parameter:
        out.append(_value_text(model, run, var))
    out.append(f"declared in `{_short(var.span.path)}:{var.span.line}`")
    return "\n\n".join(x for x in out if x)


def _value_text(model: Model, run: Checked, var: FlatVar) -> str:
    """`= 30 kW·h at hess.gamma = 0.5`: the value after modifiers, in the declared unit, with
    every value sweep at its middle value."""
    key = id(run)
    if key not in model._values:
        sweeps = [s for s in run.sweeps if s.kind == "value"]
        overrides = {s.path: np.array([s.values[len(s.values) // 2]]) for s in sweeps}
        try:
            env = evaluate_parameters(run.flat, overrides, 1)
        except (HessError, KeyError, TypeError, ValueError):
            env = {}
        at = [f"{s.path} = {s.labels[len(s.labels) // 2]}" for s in sweeps]
        model._values[key] = (env, " at " + ", ".join(at) if at else "")
    env, at = model._values[key]
    value = env.get(var.name)
    if isinstance(value, str):
        return f"= \"{value}\""
    if value is None or not np.isfinite(np.asarray(value, dtype=float)).all():
        return "no value (set it with a modifier)" if var.value is None else ""
    si = float(np.asarray(value, dtype=float).reshape(-1)[0])
    return "= " + _in_units(si, var) + at


def _in_units(si: float, var: FlatVar) -> str:
    if not var.unit:
        return f"{si:.6g}"
    info = units.unit(var.unit, var.span)
    shown = f"{(si - info.offset) / info.factor:.6g} {_pretty(var.unit)}"
    if not 0.1 <= abs((si - info.offset) / info.factor) < 10_000 and si != 0:
        for other in units.COMMON_UNITS:  # also in a unit that reads better
            alt = units.unit(other, var.span)
            v = (si - alt.offset) / alt.factor
            if alt.dims == info.dims and other != var.unit and 0.1 <= abs(v) < 10_000:
                return f"{shown} ({v:.6g} {_pretty(other)})"
    return shown


def _pretty(unit: str) -> str:
    return unit.replace("*", "·")


def definition(analysis: Analysis, pos: Pos) -> Location | None:
    found = _located(analysis, pos)
    if found is None:
        return None
    model, target, r, top, scope = found
    if target.instance_prefix is not None and scope is not None:
        flats = model.flats(top.name) if scope is top else []
        root = top if scope is top else scope
        path = (target.instance_prefix if scope is top else []) + target.parts
        hit = r.walk(root, path, flats[0].flat if flats else None)
        if hit is not None:
            decl, declaring, _ = hit
            span = decl.type_span if decl.type_span.line else decl.span
            return Location(declaring.file.path, span)
    entry = r.resolve_class(scope, target.parts)
    if entry is not None and entry.node is not None and entry.file is not None:
        s = entry.node.span  # the header line
        return Location(entry.file.path, Span(s.path, s.line, s.column, s.line, s.column))
    return None


# ---- completion ------------------------------------------------------------------------------

_TYPED = re.compile(r"((?:[A-Za-z_][A-Za-z_0-9]*\.)*)([A-Za-z_][A-Za-z_0-9]*)?$")
_CLASS_BEFORE = re.compile(r"(?:^|\W)(?:extends|import|redeclare|within)\s*$")
_DECL_START = re.compile(r"^\s*(?:(?:parameter|constant|input|output|replaceable|flow)\s+)*$")
_SECTION = re.compile(r"^\s*(?:(?:initial\s+)?(equation)\b|(?:partial\s+)?"
                      r"(?:model|record|connector|package|study)\s|end\s+\w+\s*;)")
_UNITS_IN_TEXT = re.compile(r"\[([^\]\n]+)\]|unit\s*=\s*\"([^\"\n]+)\"")


def complete(analysis: Analysis, pos: Pos) -> list[Completion]:
    lines = source_lines(analysis.text)
    if not 1 <= pos[0] <= len(lines) or analysis.model is None:
        return []
    before = lines[pos[0] - 1][:pos[1] - 1]
    model, r = analysis.model, Resolver(analysis.model)
    if before.rfind("[") > before.rfind("]"):
        return _units(model)
    m = _TYPED.search(before)
    qualifier = [p for p in m.group(1).split(".") if p]
    head = before[:m.start()]
    chain = node_chain(model.tree, (pos[0], 1)) or node_chain(model.tree, pos)
    top, scope = r.entry_of(chain)
    if scope is None:  # outside every class: classes (an import, a new class's header)
        return _classes(r, None, qualifier, model)
    statement = _statement_before(lines, pos)
    in_set = statement.lstrip().startswith("sweep") and statement.rfind("{") > \
        statement.rfind("}")
    if _CLASS_BEFORE.search(head) or in_set or (
            _DECL_START.match(head) and not _in_equations(lines, pos[0])):
        return _classes(r, scope, qualifier, model)
    prefix = _modifier_prefix(statement)
    if prefix and not qualifier and _is_variable(model, r, top, scope, prefix):
        return [Completion(a, "attribute") for a in ATTRIBUTES]
    found = _instance_members(model, r, top, scope, prefix + qualifier)
    if found is not None:
        if not qualifier and not prefix:
            found += [Completion(f, "function", "built-in") for f in FUNCTIONS]
            found += _classes(r, scope, [], model)
        return found
    return _classes(r, scope, qualifier, model)


def _statement_before(lines: list[str], pos: Pos) -> str:
    """The text of the statement the cursor is in, up to the cursor (strings blanked)."""
    text = "\n".join(lines[:pos[0] - 1] + [lines[pos[0] - 1][:pos[1] - 1]])
    text = re.sub(r'"(\\.|[^"\\\n])*"', '""', text)
    text = re.sub(r"//[^\n]*", "", text)
    cut = max(text.rfind(";"), text.rfind("\nequation"), text.rfind("\nend "))
    return text[cut + 1:]


def _modifier_prefix(statement: str) -> list[str]:
    """The component path a modifier name is written in: `Pack hess(he(E` → ['hess', 'he'],
    `extends Base(cell(` → ['cell']; [] when the cursor is in a value (`= …`), an equation
    or a sweep path."""
    stack: list[tuple[list[str] | None, int]] = []  # per open parenthesis: the dotted name
    boundary = 0  # before it, None for a call or parentheses in a value
    for i, ch in enumerate(statement):
        if ch == "(":
            segment = statement[boundary:i]
            words = re.findall(r"[A-Za-z_][\w.]*", segment)
            in_value = "=" in segment or (stack and stack[-1][0] is None)
            stack.append((None if in_value else (words[-1].split(".") if words else []), i))
        elif ch == ")" and stack:
            stack.pop()
        if ch in "(),":
            boundary = i + 1
    if not stack or "=" in statement[boundary:] or any(n is None for n, _ in stack):
        return []
    names = [n for n, _ in stack]
    if statement[:stack[0][1]].split()[:1] == ["extends"]:
        names = names[1:]
    return [p for n in names for p in n]


def _in_equations(lines: list[str], line: int) -> bool:
    for text in reversed(lines[:line - 1]):
        m = _SECTION.match(text)
        if m:
            return m.group(1) is not None
    return False


def _is_variable(model: Model, r: Resolver, top, scope, path: list[str]) -> bool:
    runs = model.flats(top.name) if scope is top else []
    if runs:
        return ".".join(path) in runs[0].flat.variables
    hit = r.walk(scope, path, None)
    return hit is not None and hit[2] is None


def _instance_members(model: Model, r: Resolver, top, scope, path: list[str]
                      ) -> list[Completion] | None:
    """Elements one level below a component path (the root's at []), or None when the path
    is no component."""
    runs = model.flats(top.name) if scope is top else []
    if runs:
        flat = runs[0].flat
        name = ".".join(path)
        if path and name not in flat.components:
            return None
        out: dict[str, Completion] = {}
        cut = len(name) + 1 if path else 0
        for full, var in flat.variables.items():
            if full.startswith(name + ".") or not path:
                rest = full[cut:]
                if "." in rest:
                    child = rest.split(".")[0]
                    cls = flat.components.get(".".join([*path, child]), "")
                    out.setdefault(child, Completion(child, "component", cls))
                else:
                    unit = f" [{var.unit}]" if var.unit else ""
                    kind = var.variability if var.is_parameter else "variable"
                    out[rest] = Completion(rest, kind, f"{var.base_type}{unit}")
        return list(out.values())
    owner = scope
    if path:
        hit = r.walk(scope, path, None)
        if hit is None or hit[2] is None:
            return None
        owner = hit[2]
    return [Completion(d.name, "component" if cls else (d.variability if d.variability in
                                                          ("parameter", "constant") else
                                                          "variable"),
                       ".".join(d.type_name))
            for d, declaring in r.members(owner)
            for cls in [None if d.type_name[-1] in BUILTIN_TYPES else d.type_name]]


def _classes(r: Resolver, scope: ClassEntry | None, qualifier: list[str], model: Model
             ) -> list[Completion]:
    if qualifier:
        entry = r.resolve_class(scope, qualifier) if scope is not None else \
            r.lib.find(tuple(qualifier))
        if entry is None:
            return []
        return [_class_item(r.lib, entry, n) for n in dict.fromkeys(r.lib.child_names(entry))]
    names: dict[str, Completion] = {t: Completion(t, "class", "built-in type")
                                    for t in BUILTIN_TYPES}
    s = scope
    files = [model.tree]
    while s is not None:
        if s.node is not None:
            for c in s.node.classes:
                names.setdefault(c.name, Completion(c.name, _kind_of(c), s.name))
            _imported(r.lib, s.node.imports, names)
        if s.file is not None and s.file not in files:
            files.append(s.file)
        s = s.parent
    for f in files:
        _imported(r.lib, f.imports, names)
        for c in f.classes:
            names.setdefault(c.name, Completion(c.name, _kind_of(c), Path(f.path).name))
    for root in r.lib.roots:
        for p in sorted(root.glob("*.hess")):
            names.setdefault(p.stem, Completion(p.stem, "class", str(root)))
        for p in sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")):
            names.setdefault(p.name, Completion(p.name, "package", str(root)))
    return list(names.values())


def _kind_of(c: ast.ClassDef) -> str:
    return "package" if c.kind == "package" else "class"


def _class_item(lib: Library, parent: ClassEntry, name: str) -> Completion:
    try:
        child = lib.child(parent, name)
    except HessError:
        child = None
    kind = "package" if child is not None and child.kind == "package" else "class"
    detail = child.node.description if child is not None and child.node is not None else ""
    return Completion(name, kind, detail or "")


def _imported(lib: Library, imports, names: dict[str, Completion]) -> None:
    for imp in imports:
        if imp.alias is not None:
            names.setdefault(imp.alias, Completion(imp.alias, "class", ".".join(imp.path)))
        elif imp.wildcard:
            pkg = lib.find(imp.path)
            if pkg is not None:
                for n in lib.child_names(pkg):
                    names.setdefault(n, _class_item(lib, pkg, n))
        else:
            names.setdefault(imp.path[-1], Completion(imp.path[-1], "class",
                                                      ".".join(imp.path)))


def _units(model: Model) -> list[Completion]:
    found = dict.fromkeys(units.COMMON_UNITS)
    for text in model.lib.texts.values():
        for m in _UNITS_IN_TEXT.finditer(text):
            found.setdefault((m.group(1) or m.group(2)).strip())
    return [Completion(u, "unit") for u in found if u]


# ---- outline and quick fixes -----------------------------------------------------------------


def symbols(analysis: Analysis) -> list[Symbol]:
    model = analysis.model
    if model is None:
        return []
    r = Resolver(model)
    try:
        entries = {id(e.node): e for e in model.lib.entries_of_file(model.tree)}
    except HessError:
        entries = {}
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
    children += [_class_symbol(r, r.lib.child(entry, k.name) if entry else None, k)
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
        for m in _IDENT.finditer(lines[line - 1]):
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
