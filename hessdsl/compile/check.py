"""`hess check`: parse, elaborate, unit-check and sort every class of a file, without SymPy.

Library models are checked structurally (each must balance with its own inputs); parameters
without a value are allowed there, since the user of the model sets them. Studies must be
complete: every parameter valued, every component's system balanced, every sweep valid.
"""

from __future__ import annotations

from dataclasses import dataclass

from hessdsl.compile.study import (
    check_objective,
    check_sustained,
    elaborate_study,
    find_roles,
    study_contract,
)
from hessdsl.compile.system import build_system, summary
from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters, parameter_order
from hessdsl.model.library import Library, library_roots


@dataclass
class Checked:
    name: str
    kind: str
    text: str


def check_file(path: str, lib_paths=()) -> tuple[list[Checked], list[Diagnostic], Library]:
    """Summaries of the clean classes and the diagnostics of the broken ones."""
    lib = Library(library_roots(path, list(lib_paths)))
    out: list[Checked] = []
    problems: list[Diagnostic] = []
    try:
        f = lib.load_file(path)
        entries = lib.entries_of_file(f)
    except HessError as err:
        return out, err.diagnostics, lib
    problems.extend(lib.check_imports(f))
    for entry in entries:
        try:
            if entry.kind == "study":
                out.extend(_check_study(path, lib_paths, entry.qname[-1]))
            elif entry.kind in ("model", "record", "connector"):
                out.append(_check_model(lib, entry))
            elif entry.kind == "package":
                out.append(Checked(entry.name, "package",
                                   f"{len(set(lib.child_names(entry)))} classes"))
            else:
                out.append(Checked(entry.name, entry.kind, "ok"))
        except HessError as err:
            problems.extend(d for d in err.diagnostics if d not in problems)
    return out, problems, lib


def _check_model(lib: Library, entry) -> Checked:
    elab = Elaborator(lib)
    flat = elab.flatten(entry, check_values=False)
    parameter_order(flat)  # parameters must not depend on each other in a cycle or on variables
    system = build_system(flat)
    if not flat.partial:  # a partial class (an interface) is balanced by the classes extending it
        system.sort()
    unset = sum(1 for v in flat.parameters() if v.value is None)
    note = f", {unset} parameters to be set by users" if unset else ""
    kind = ("partial " if flat.partial else "") + entry.kind
    return Checked(entry.name, kind, f"{summary(system)}, {len(flat.parameters())} parameters"
                                     f"{note}")


def _check_study(path: str, lib_paths, name: str) -> list[Checked]:
    _, study, flats = elaborate_study(path, lib_paths, name)
    out = []
    for labels, flat in flats:
        parameter_order(flat)
        roles = find_roles(flat, study.entry.node.span)
        contract = study_contract(study, flat, roles)
        check_objective(study, flat, contract, study.objective or "energy")
        check_sustained(study, contract, evaluate_parameters(flat, {}, 1))
        parts = []
        for role in ("vehicle", "topology"):
            system = build_system(flat, (roles[role],))
            system.sort()
            parts.append(f"{roles[role]}: {summary(system)}")
        choice = ", ".join(f"{k} = {v}" for k, v in labels.items())
        n_points = 1
        for s in study.sweeps:
            if s.kind == "value":
                n_points *= len(s.values)
        out.append(Checked(f"{study.entry.name}" + (f" [{choice}]" if choice else ""), "study",
                           "; ".join(parts) + f"; {n_points} design points, objective "
                                              f"{study.objective or 'energy'}"))
    return out
