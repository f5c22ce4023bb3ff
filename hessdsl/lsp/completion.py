"""Completion: the classes, components, attributes, functions and units that may follow
what is typed at the cursor, from the scope it is typed in."""

from __future__ import annotations

import re
from pathlib import Path

from hessdsl.diagnostics import source_lines
from hessdsl.lang import ast
from hessdsl.lang.builtins import ATTRIBUTES, BUILTIN_TYPES, FUNCTIONS
from hessdsl.lsp.analysis import (
    Analysis,
    Completion,
    Model,
    Pos,
    Resolver,
    node_chain,
    quietly,
)
from hessdsl.model import units
from hessdsl.model.library import ClassEntry, Library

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
            quietly(r.lib.find, tuple(qualifier))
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
    child = quietly(lib.child, parent, name)
    kind = "package" if child is not None and child.kind == "package" else "class"
    detail = child.node.description if child is not None and child.node is not None else ""
    return Completion(name, kind, detail or "")


def _imported(lib: Library, imports, names: dict[str, Completion]) -> None:
    for imp in imports:
        if imp.alias is not None:
            names.setdefault(imp.alias, Completion(imp.alias, "class", ".".join(imp.path)))
        elif imp.wildcard:
            pkg = quietly(lib.find, imp.path)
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
