"""The fitted cell as a `.hess` file: a class extending the fitted one, built as a syntax
tree and printed by the project's printer (hessdsl/lang/printer.py), then read back and
elaborated before it is written, so what is written is what `hess check` reads."""

from __future__ import annotations

import os
import re
from pathlib import Path

from hessdsl.diagnostics import Diagnostic, HessError, Span, error, source_lines
from hessdsl.lang import ast
from hessdsl.lang.format import format_text
from hessdsl.lang.printer import unparse
from hessdsl.model import units
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import ClassEntry, Library, library_roots

DIGITS = 8
"""Significant digits of the fitted values written to the .hess file."""

_NUMBER = re.compile(r"^\s*([+-]?)\s*((?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*"
                     r"(?:\[\s*([^\]]*?)\s*\])?\s*$")
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z_0-9]*$")


def number_literal(value: float, unit: str | None, digits: int = DIGITS):
    """An AST literal for ``value`` (in ``unit``), negative as unary minus."""
    text = f"{abs(value):.{digits}g}"
    num = ast.Num(float(text), text, unit or None)
    return ast.Unary("-", num) if value < 0 else num


def to_display(value: float, unit: str) -> float:
    if not unit:
        return value
    info = units.unit(unit, Span(unit))
    return (value - info.offset) / info.factor


def value_text(value: float, unit: str) -> str:
    """A value as written in the cell, in its unit."""
    return f"{to_display(value, unit):.{DIGITS}g}" + (f" {unit}" if unit else "")


def to_si(value: float, unit: str) -> float:
    if not unit:
        return value
    info = units.unit(unit, Span(unit))
    return value * info.factor + info.offset


def setting_value(var, text: str, label: str):
    """A command-line value (``5``, ``5 [A*h]``, ``NMC``) as an AST literal for
    parameter ``var``; a plain number gets the parameter's declared unit."""
    span = Span(label)
    if var.base_type == "String":
        t = text.strip()
        if len(t) >= 2 and t[0] == t[-1] == '"':
            t = t[1:-1]
        return ast.Str(t)
    if var.base_type == "Boolean":
        if text.strip() not in ("true", "false"):
            raise error(span, f"'{var.name}' is a Boolean: write true or false")
        return ast.Bool(text.strip() == "true")
    m = _NUMBER.match(text)
    if m is None:
        example = f"{text.strip().split(' ')[0] or '1.5'} [{var.unit}]" if var.unit else "1.5"
        raise error(span, f"cannot read '{text}' as a value of '{var.name}'",
                    f"write a number with an optional unit, e.g. {example}")
    sign, digits, unit_text = m.groups()
    if unit_text is not None:
        info = units.unit(unit_text, span)
        if info.dims != (var.dims or units.DIMENSIONLESS):
            raise error(span, f"'{text}' has unit {units.describe(info.dims)}, but "
                              f"'{var.name}' is in {var.unit or '1'} "
                              f"({units.describe(var.dims or units.DIMENSIONLESS)})",
                        f"write {digits} [{var.unit}]" if var.unit else f"write {digits}")
    else:
        unit_text = var.unit or None
    num = ast.Num(float(digits), digits, unit_text)
    return ast.Unary("-", num) if sign == "-" else num



def package_of(path: str | os.PathLike[str], lib_paths=()) -> tuple[str, ...]:
    """The package a .hess file at ``path`` belongs to: its folder relative to a library root
    (``--lib``, ``HESS_PATH``, the standard library), else the chain of enclosing folders
    holding a ``package.hess``; () when it is in no package."""
    return package_and_root(path, lib_paths)[0]


def package_and_root(path, lib_paths=()) -> tuple[tuple[str, ...], Path | None]:
    """(package, the library root it is found from, or None when that root is not one of
    the known roots)."""
    folder = Path(path).resolve().parent
    for root in library_roots(None, list(lib_paths)):
        try:
            rel = folder.relative_to(root)
        except ValueError:
            continue
        if all(_IDENT.match(p) for p in rel.parts):
            return tuple(rel.parts), root
    parts: list[str] = []
    while (folder / "package.hess").is_file() and _IDENT.match(folder.name):
        parts.insert(0, folder.name)
        folder = folder.parent
    return tuple(parts), (folder if parts else None)


def inherited_modifiers(lib, entry, base) -> dict:
    """Modifiers that ``entry`` (a subclass of ``base``) applies to ``base``'s elements, through
    its chain of extends clauses; the outer one wins. Keyed by dotted path."""
    out: dict = {}
    for ext in entry.node.extends:
        b = lib.resolve(entry, ext.base, ext.span, entry.file)
        if not isinstance(b, ClassEntry) or not lib.is_subclass(b, base):
            continue
        inner = {} if b.qname == base.qname else inherited_modifiers(lib, b, base)
        inner.update({".".join(m.path): m for m in ext.mods
                      if isinstance(m, (ast.Modification, ast.Redeclaration))})
        out.update(inner)
    return out


def class_entry(lib, qname: str, label: str):
    parts = tuple(qname.split("."))
    if not all(_IDENT.match(p) for p in parts):
        raise error(Span(label), f"'{qname}' is not a class name",
                    "write a dotted class name, e.g. MyCells.MyCell")
    entry = lib.resolve(None, parts, Span(label))
    if not isinstance(entry, ClassEntry) or entry.kind not in ("model", "record"):
        raise error(Span(label), f"'{qname}' is not a model class")
    return entry


def _generated_file(path: Path, name: str, description: str, within, base_qname, mods):
    base = tuple(base_qname)
    imports: tuple = ()
    if within == base[:-1]:
        ref = base[-1:]
    elif len(base) > 1:
        imports = (ast.Import(base[:-1]),)
        ref = base[-2:]
    else:
        ref = base
    cls = ast.ClassDef("model", name, description,
                       extends=(ast.Extends(ref, tuple(mods)),))
    return ast.File(str(path), tuple(within) or None, imports, (cls,)), cls


def elaborate_generated(path: Path, name: str, description: str, within, base: ClassEntry,
                        mods, lib_paths) -> tuple[str, FlatModel]:
    """The text of the generated class and its flat model; an error in it is reported at the
    generated line, saying the model was not written."""
    tree, _ = _generated_file(path, name, description, within, base.qname, mods)
    text = format_text(unparse(tree), str(path))  # the layout of hess fmt
    lib = Library(library_roots(path, list(lib_paths)))
    try:
        entry = lib.entries_of_file(lib.add_text(text, str(path)))[0]
        flat = Elaborator(lib).flatten(entry, check_values=False)
    except HessError as err:
        lines = source_lines(text)
        raise HessError([Diagnostic(
            d.span, d.message, (*d.hints, "in the generated model, which was not written"),
            source_line=lines[d.span.line - 1] if d.span.path == str(path)
            and 0 < d.span.line <= len(lines) else None) for d in err.diagnostics]) from None
    return text, flat
