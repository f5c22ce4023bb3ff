"""`hess check`: parse, elaborate, unit-check and sort every class of a file, without SymPy.

Library models are checked structurally (each must balance with its own inputs); parameters
without a value are allowed there, since the user of the model sets them. A partial class
need not balance (as in Modelica: an interface declares variables that the classes extending
it give equations); its counts are reported, and each complete subclass is checked in full.
Studies must be complete: every parameter valued, every component's system balanced, every
sweep valid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hessdsl.compile.cycle import cycle_settings, load_cycle, setting_spans
from hessdsl.compile.objectives import run_objective
from hessdsl.compile.study import (
    check_sustained,
    compile_study,
    design_parameters,
    elaborate_study,
    find_roles,
    study_contract,
)
from hessdsl.compile.system import build_system, summary
from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import parameter_order
from hessdsl.model.flat import FlatModel, Sweep
from hessdsl.model.library import Library, library_roots


@dataclass
class Checked:
    name: str
    kind: str
    text: str
    flat: FlatModel | None = None  # the elaborated model (a study: of this class choice)
    sweeps: list[Sweep] = field(default_factory=list)  # of a study


def check_file(path: str, lib_paths=(), lib: Library | None = None, compile: bool = False,
               ) -> tuple[list[Checked], list[Diagnostic], Library]:
    """Summaries of the clean classes and the diagnostics of the broken ones. ``lib``: a
    library to read through (the language server's, with the editor's unsaved texts).
    ``compile`` (`hess check --compile`) also runs each study's compile stage, as `hess run`
    does (SymPy, or the code cache): what it refuses (a loop that no closed form and no
    Newton iteration solves, an unknown inside a table lookup) is refused here too."""
    lib = lib or Library(library_roots(path, list(lib_paths)))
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
                out.extend(_check_study(path, lib_paths, entry.qname[-1], lib))
                if compile:
                    compile_study(path, lib_paths, study_name=entry.qname[-1])
            elif entry.kind in ("model", "record", "connector"):
                out.append(_check_model(lib, entry))
            elif entry.kind == "function":
                n_in, n_out = Elaborator(lib).check_function(entry)
                out.append(Checked(entry.name, "function", f"{n_in} inputs, {n_out} outputs"))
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
    unset = sum(1 for v in flat.parameters() if v.value is None)
    note = f", {unset} parameters to be set by users" if unset else ""
    if entry.kind == "connector":
        potential = len(system.unknowns) - len(flat.boundary_flows)
        return Checked(entry.name, "connector", f"{potential} potential and "
                                                f"{len(flat.boundary_flows)} flow variables")
    if flat.boundary_flows and not flat.partial:
        # Modelica's local balance: each flow of its own connectors gets its equation where
        # the model is connected (or is 0 there), so it cannot be sorted alone
        flows, eqs, unknowns = (len(flat.boundary_flows), len(system.equations),
                                len(system.unknowns))
        if eqs + flows != unknowns:
            raise HessError(Diagnostic(flat.span, f"'{entry.name}' is not locally balanced: "
                                                  f"{eqs} equations and {flows} connector "
                                                  f"flows for {unknowns} unknowns",
                                       ("a model with connectors needs one equation per "
                                        "unknown, less one per flow variable of its "
                                        "connectors",)))
        note += f", locally balanced with {flows} connector flows"
    elif not flat.partial:
        system.sort()
    kind = ("partial " if flat.partial else "") + entry.kind
    return Checked(entry.name, kind, f"{summary(system)}, {len(flat.parameters())} parameters"
                                     f"{note}", flat)


def _check_study(path: str, lib_paths, name: str, lib: Library) -> list[Checked]:
    _, study, flats = elaborate_study(path, lib_paths, name, lib)
    out = []
    for labels, flat in flats:
        parameter_order(flat)
        points, params = design_parameters(study, flat, {})
        roles = find_roles(flat, study.entry.node.span)
        _read_cycles(study, flat, params, roles, len(points))
        contract = study_contract(study, flat, roles)
        check_sustained(study, contract, params)
        objective = run_objective(flat, contract, study, params, None)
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
                                              f"{objective}",
                           flat, study.sweeps))
    return out


def _read_cycles(study, flat: FlatModel, params: dict, roles: dict, n: int) -> None:
    """Read every distinct cycle of the designs as `hess run` will (from the cache folder
    where it read them before): a missing or malformed CSV file, a repeat count or time
    scale it refuses is an error here, at the user's line, not after the run started."""
    spans = setting_spans(flat, roles, study.sweeps)
    for settings in dict.fromkeys(cycle_settings(flat, params, roles, n)):
        load_cycle(settings, spans)
