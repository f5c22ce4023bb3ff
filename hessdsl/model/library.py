"""Finding classes: library roots, packages as folders, `within`, `import` and lexical scope.

A class `A.B.C` lives in `ROOT/A/B/C.hess` (one class per file, starting `within A.B;`), or
nested in a package class defined in `ROOT/A/B.hess` or `ROOT/A/B/package.hess`. Roots are
searched in order: the folder of the file being checked, `--lib` folders, `HESS_PATH`, and the
standard library shipped with hessdsl.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast
from hessdsl.lang.builtins import BUILTIN_TYPES, keyword_hint
from hessdsl.lang.source import parsed, read_source
from hessdsl.resources import stdlib_root


@dataclass(eq=False)
class ClassEntry:
    """A class (or a folder package) with its place in the package tree."""

    qname: tuple[str, ...]
    node: ast.ClassDef | None  # None: a folder without package.hess
    file: ast.File | None
    parent: ClassEntry | None
    directory: Path | None = None
    _children: dict[str, ClassEntry | None] = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return ".".join(self.qname)

    @property
    def kind(self) -> str:
        return self.node.kind if self.node else "package"

    def __hash__(self) -> int:
        return hash(self.qname)


@dataclass(frozen=True)
class BuiltinType:
    name: str


def library_roots(main_file: str | Path | None = None, extra: list[str | Path] = ()) -> list[Path]:
    roots: list[Path] = []
    if main_file is not None:
        roots.append(Path(main_file).resolve().parent)
    roots.extend(Path(p).resolve() for p in extra)
    roots.extend(Path(p).resolve() for p in os.environ.get("HESS_PATH", "").split(os.pathsep) if p)
    roots.append(stdlib_root().resolve())
    unique: list[Path] = []
    for r in roots:
        if r not in unique:
            unique.append(r)
    return unique


class Library:
    """Loads and caches files; resolves qualified and scoped class names."""

    def __init__(self, roots: list[Path], buffers: dict[str, str] | None = None,
                 parsed: dict[str, tuple[str, ast.File]] | None = None):
        self.roots = roots
        self.buffers = buffers or {}  # unsaved editor texts by path, read instead of the files
        self._parsed = parsed if parsed is not None else {}  # path -> (text, tree), which a
        # language server keeps across checks so that an edit re-parses one file only
        self.files: dict[str, ast.File] = {}
        self.texts: dict[str, str] = {}
        self._top: dict[str, ClassEntry | None] = {}
        self._file_entries: dict[tuple[str, str], ClassEntry] = {}
        self._resolved: dict[tuple, tuple] = {}  # see resolve
        # every file and folder a lookup looked for, and whether it was there: a model built
        # from this library stays valid while the texts and these answers stay the same
        self.probes: dict[tuple[str, str], bool] = {}

    def _exists(self, path: Path, kind: str) -> bool:
        found = path.is_file() if kind == "file" else path.is_dir()
        self.probes[(str(path), kind)] = found
        return found

    # -- files
    def load_file(self, path: str | Path) -> ast.File:
        key = str(Path(path))
        if key not in self.files:
            text = self.buffers.get(key)
            saved = text is None
            if saved:
                text = read_source(key)
            self.texts[key] = text
            known = self._parsed.get(key)
            if known is None or known[0] != text:
                known = self._parsed[key] = (text, parsed(text, key, keep=saved))
            self.files[key] = known[1]
        return self.files[key]

    def add_text(self, text: str, path: str) -> ast.File:
        """Register an in-memory file (tests, the TUI editor buffer)."""
        self.texts[path] = text
        self.files[path] = parsed(text, path, keep=False)
        return self.files[path]

    def entries_of_file(self, f: ast.File) -> list[ClassEntry]:
        """Entries for the top-level classes of a file, placed under its `within` package."""
        parent = None
        if f.within:
            parent = self.find(f.within)
            if parent is None:
                raise HessError(Diagnostic(Span(f.path, 1, 1),
                                           f"'within {'.'.join(f.within)}': no such package",
                                           ("check the package path and the library roots",)))
        out = []
        for c in f.classes:
            key = (f.path, c.name)
            if key in self._file_entries:
                out.append(self._file_entries[key])
                continue
            qname = (parent.qname if parent else ()) + (c.name,)
            existing = parent._children.get(c.name) if parent is not None else None
            if existing is not None and existing.node is c:
                entry = existing  # already found through its package folder
            else:
                directory = None
                if parent is not None and parent.directory is not None:
                    d = parent.directory / c.name
                    directory = d if self._exists(d, "dir") else None
                elif parent is None and Path(f.path).name == "package.hess":
                    directory = Path(f.path).parent  # a root package: its folder holds the rest
                entry = ClassEntry(qname, c, f, parent, directory)
                if parent is not None:
                    parent._children.setdefault(c.name, entry)
                elif self._top.get(c.name) is None:
                    self._top[c.name] = entry  # a top-level class of a loaded file: global
            self._file_entries[key] = entry
            out.append(entry)
        return out

    def _in_file(self, f: ast.File, name: str) -> ClassEntry | None:
        """A top-level class of file ``f``: the classes of one file see each other."""
        if not any(c.name == name for c in f.classes):
            return None
        if (f.path, name) not in self._file_entries:
            self.entries_of_file(f)
        return self._file_entries.get((f.path, name))

    def check_imports(self, f: ast.File) -> list[Diagnostic]:
        """Every import of a file (and of its classes) must name an existing class or package,
        whether or not a lookup goes through it."""
        problems: list[Diagnostic] = []
        imports = list(f.imports)
        todo = list(f.classes)
        while todo:
            c = todo.pop(0)
            imports.extend(c.imports)
            todo.extend(c.classes)
        for imp in imports:
            try:
                self._import_target(imp, imp.path)
            except HessError as err:
                problems.extend(d for d in err.diagnostics if d not in problems)
        return problems

    # -- qualified lookup
    def find(self, qname: tuple[str, ...]) -> ClassEntry | None:
        entry = self._top_level(qname[0])
        for part in qname[1:]:
            if entry is None:
                return None
            entry = self.child(entry, part)
        return entry

    def _top_level(self, name: str) -> ClassEntry | None:
        if name not in self._top:
            self._top[name] = None
            try:
                for root in self.roots:
                    entry = self._entry_in_folder(root, name, (name,), None)
                    if entry is not None:
                        self._top[name] = entry
                        break
            except HessError:
                del self._top[name]  # a broken file is its error at every lookup, not absent
                raise
        return self._top[name]

    def _entry_in_folder(self, folder: Path, name: str, qname, parent) -> ClassEntry | None:
        file = folder / f"{name}.hess"
        sub = folder / name
        if self._exists(file, "file"):
            f = self.load_file(file)
            self._check_within(f, qname[:-1])
            for c in f.classes:
                if c.name == name:
                    return ClassEntry(qname, c, f, parent,
                                      sub if self._exists(sub, "dir") else None)
            raise HessError(Diagnostic(Span(str(file), 1, 1),
                                       f"file {file.name} must define class '{name}'",
                                       (did_you_mean(name, [c.name for c in f.classes]),)))
        if self._exists(sub, "dir"):
            pkg = sub / "package.hess"
            node, f = None, None
            if self._exists(pkg, "file"):
                f = self.load_file(pkg)
                self._check_within(f, qname[:-1])
                node = next((c for c in f.classes if c.name == name), None)
                if node is None:
                    raise HessError(Diagnostic(Span(str(pkg), 1, 1),
                                               f"package.hess must define package '{name}'"))
            return ClassEntry(qname, node, f, parent, sub)
        return None

    def _check_within(self, f: ast.File, package: tuple[str, ...]) -> None:
        if (f.within or ()) != package:
            expected = "within " + ".".join(package) + ";" if package else "no within clause"
            found = "within " + ".".join(f.within) + ";" if f.within else "no within clause"
            raise HessError(Diagnostic(Span(f.path, 1, 1),
                                       f"this file lies in package '{'.'.join(package)}' "
                                       f"but says {found}", (f"write {expected}",)))

    def child(self, entry: ClassEntry, name: str) -> ClassEntry | None:
        if name in entry._children:
            return entry._children[name]
        found = None
        if entry.node is not None:
            for c in entry.node.classes:
                if c.name == name:
                    d = entry.directory / name if entry.directory else None
                    found = ClassEntry(entry.qname + (name,), c, entry.file, entry,
                                       d if d and self._exists(d, "dir") else None)
                    break
        if found is None and entry.directory is not None:
            found = self._entry_in_folder(entry.directory, name, entry.qname + (name,), entry)
        entry._children[name] = found
        return found

    def child_names(self, entry: ClassEntry) -> list[str]:
        names = [c.name for c in entry.node.classes] if entry.node else []
        if entry.directory is not None:
            names += [p.stem for p in entry.directory.glob("*.hess") if p.stem != "package"]
            names += [p.name for p in entry.directory.iterdir() if p.is_dir()]
        return names

    # -- scoped lookup
    def resolve(self, scope: ClassEntry | None, name: tuple[str, ...], span: Span,
                file: ast.File | None = None) -> ClassEntry | BuiltinType:
        """Resolve a class name as written inside ``scope`` (Modelica-like lexical rules)."""
        if len(name) == 1 and name[0] in BUILTIN_TYPES:
            return BuiltinType(name[0])
        # every instance of a class resolves the same names again: a found class is kept (a
        # name not found raises, with the span of each place that wrote it)
        key = (id(scope), name, id(file))
        known = self._resolved.get(key)
        if known is None:  # scope and file are kept with the answer, so their ids stay theirs
            known = self._resolved[key] = (scope, file, self._resolve_new(scope, name, span,
                                                                          file))
        return known[2]

    def _resolve_new(self, scope: ClassEntry | None, name: tuple[str, ...], span: Span,
                     file: ast.File | None) -> ClassEntry:
        first, candidates = self._resolve_first(scope, name[0], file)
        if first is None:
            # a misspelt section keyword ('equaton') reads as a declaration of that type
            near_keyword = keyword_hint(name[0]) if len(name) == 1 and name[0].islower() else ""
            raise HessError(Diagnostic(span, f"unknown class '{name[0]}'",
                                       (did_you_mean(name[0], candidates + list(BUILTIN_TYPES)),
                                        near_keyword)))
        entry = first
        for i, part in enumerate(name[1:], start=1):
            nxt = self.child(entry, part)
            if nxt is None:
                raise HessError(Diagnostic(
                    span, f"'{'.'.join(name[:i])}' has no class '{part}'",
                    (did_you_mean(part, self.child_names(entry)),)))
            entry = nxt
        return entry

    def _resolve_first(self, scope: ClassEntry | None, name: str, file: ast.File | None):
        candidates: list[str] = []
        s = scope
        files_seen = []
        while s is not None:
            if s.node is not None:
                if s.qname[-1] == name:
                    return s, candidates
                hit = self.child(s, name) if any(c.name == name for c in s.node.classes) else None
                if hit is not None:
                    return hit, candidates
                candidates += [c.name for c in s.node.classes]
                hit = self._via_imports(s.node.imports, name, candidates)
                if hit is not None:
                    return hit, candidates
            if s.file is not None and s.file not in files_seen:
                files_seen.append(s.file)
                hit = self._via_imports(s.file.imports, name, candidates)
                if hit is not None:
                    return hit, candidates
                hit = self._in_file(s.file, name)
                if hit is not None:
                    return hit, candidates
                candidates += [c.name for c in s.file.classes]
            if s.directory is not None or s.node is None:
                hit = self.child(s, name)
                if hit is not None:
                    return hit, candidates
                candidates += self.child_names(s)
            s = s.parent
        if file is not None and file not in files_seen:
            hit = self._via_imports(file.imports, name, candidates)
            if hit is None:
                hit = self._in_file(file, name)
            if hit is not None:
                return hit, candidates
            candidates += [c.name for c in file.classes]
        hit = self._top_level(name)
        if hit is None:
            for root in self.roots:
                candidates += [p.stem for p in root.glob("*.hess")]
                candidates += [p.name for p in root.iterdir() if p.is_dir()]
        return hit, candidates

    def _via_imports(self, imports, name: str, candidates: list[str]) -> ClassEntry | None:
        for imp in imports:
            if imp.alias is not None:
                if imp.alias == name:
                    return self._import_target(imp, imp.path)
                candidates.append(imp.alias)
            elif imp.wildcard:
                pkg = self._import_target(imp, imp.path)
                hit = self.child(pkg, name)
                if hit is not None:
                    return hit
                candidates += self.child_names(pkg)
            else:
                if imp.path[-1] == name:
                    return self._import_target(imp, imp.path)
                candidates.append(imp.path[-1])
        return None

    def _import_target(self, imp: ast.Import, path) -> ClassEntry:
        entry = self.find(path)
        if entry is None:
            missing = ".".join(path)
            parent = self.find(path[:-1]) if len(path) > 1 else None
            hint = did_you_mean(path[-1], self.child_names(parent)) if parent else ""
            raise HessError(Diagnostic(imp.span, f"import: no class or package '{missing}'",
                                       (hint,)))
        return entry

    def is_subclass(self, entry: ClassEntry, base: ClassEntry) -> bool:
        """True when ``entry`` is ``base`` or extends it (directly or through its bases)."""
        seen = set()
        stack = [entry]
        while stack:
            e = stack.pop()
            if e.qname == base.qname:
                return True
            if e.qname in seen or e.node is None:
                continue
            seen.add(e.qname)
            for ext in e.node.extends:
                try:
                    b = self.resolve(e, ext.base, ext.span)
                except HessError:
                    continue
                if isinstance(b, ClassEntry):
                    stack.append(b)
        return False
