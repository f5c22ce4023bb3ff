"""Hover and go-to-definition: what a name under the cursor is (its declaration, class,
unit and value in the checked model) and where it was declared."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from hessdsl.compile.check import Checked
from hessdsl.diagnostics import HessError, Span
from hessdsl.lang import ast
from hessdsl.lang.builtins import FUNCTIONS
from hessdsl.lang.printer import modifiers
from hessdsl.lsp.analysis import (
    Analysis,
    Hover,
    Location,
    Model,
    Pos,
    Resolver,
    Target,
    quietly,
    target_at,
)
from hessdsl.model import units
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatVar
from hessdsl.model.library import ClassEntry


def _located(analysis: Analysis, pos: Pos):
    """(model, target, resolver, top-level class, innermost class) of the name at ``pos``."""
    model = analysis.model
    target = target_at(model, analysis.text, pos) if model is not None else None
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
                    target: Target) -> str | None:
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
        entry = quietly(model.lib.find, tuple(classes[0].split(".")))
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
