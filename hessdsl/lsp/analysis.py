"""What the language server knows about the open .hess files and what is under the cursor;
the answers (lookup.py, completion.py, outline.py) are plain values built on it (1-based lines
and columns, as in `Span`), no protocol types — hessdsl/lsp/server.py converts them.

Diagnostics are `hess check`'s own (`check_file` through a `Library` that reads the editor's
unsaved texts), so the editor shows the messages, locations and hints of the command line.
The check also leaves the parsed files, the class entries and the elaborated models behind;
hover, go-to-definition and completion answer from those (the last ones that parsed while the
user is typing), without parsing again.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

from hessdsl.compile.check import Checked, check_file
from hessdsl.diagnostics import Diagnostic, HessError, Span, source_lines
from hessdsl.lang import ast
from hessdsl.lang.builtins import BUILTIN_TYPES
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import ClassEntry, Library, library_roots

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

IDENT = re.compile(r"[A-Za-z_][A-Za-z_0-9]*")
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
            for p in IDENT.finditer(m.group()):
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


def quietly(lookup, *args):
    """A library lookup made for a query: a class whose file does not read is no class here
    (that file's error is its diagnostic), so that a query never raises."""
    try:
        return lookup(*args)
    except HessError:
        return None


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
            inner = quietly(self.lib.child, inner, c.name) or inner
        return top, inner

    def resolve_class(self, scope: ClassEntry | None, name: list[str]) -> ClassEntry | None:
        found = quietly(self.lib.resolve, scope, tuple(name), Span(self.model.tree.path),
                        self.model.tree)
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
                owner = quietly(self.lib.find, tuple(flat.components[full].split(".")))
            elif decl.type_name not in [(t,) for t in BUILTIN_TYPES]:
                owner = self.resolve_class(declaring, list(decl.type_name))
                if owner is not None and owner.kind == "type":
                    owner = None
            if i == len(path) - 1:
                return decl, declaring, owner
        return None


@dataclass
class Target:
    """What the name under the cursor is, as far as the syntax tells."""

    parts: list[str]  # the name up to the part under the cursor
    span: Span
    instance_prefix: list[str] | None  # component path it is relative to; None: a class name
    chain: list


def target_at(model: Model, text: str, pos: Pos) -> Target | None:
    found = dotted_name_at(text, pos)
    if found is None:
        return None
    parts, index, span = found
    chain = node_chain(model.tree, pos)
    names = parts[:index + 1]
    inner = next((n for n in reversed(chain) if not isinstance(n, ast.Expr)), None)
    if chain and isinstance(chain[-1], (ast.Ref, ast.Call)):
        return Target(names, span, [], chain)  # in scope: a component, else a class
    if isinstance(inner, ast.Declaration):
        on_type = inner.type_span.line and _start(span) < _start(inner.span)
        return Target(names, span, None if on_type else [], chain)
    if isinstance(inner, ast.Modification):
        prefix = []
        for n in chain:
            if isinstance(n, ast.Declaration):
                prefix = [n.name]
            elif isinstance(n, ast.Modification) and n is not inner:
                prefix += list(n.path)
            elif isinstance(n, ast.Extends):
                prefix = []
        return Target(names, span, prefix, chain)
    if isinstance(inner, (ast.Sweep, ast.Sustain)):
        return Target(names, span, [], chain)
    return Target(names, span, None, chain)  # extends, import, redeclare, class headers
