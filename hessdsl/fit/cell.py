"""`hess fit`: the chosen parameters of a cell class identified from data (docs/fit.md).

The steps: the cell class (``--base``) with the user's settings and the ``--like`` cell's
modifiers is elaborated; the data sets are read against its variables (data.py); its
equations are compiled and simulated on each data set (law.py); the chosen parameters are
fitted by bounded least squares (lsq.py), each data set weighing the same; the result is
compared with each data set (residuals.py) and judged (judgement.py: conditioning, standard
errors, bounds, fixed parameters that limit the fit) and refused when the data do not
determine it; else a `.hess` class extending the base with the
fitted values is written (writer.py).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy as sp

from hessdsl.compile.symbolic import symbol
from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean, error
from hessdsl.fit import lsq
from hessdsl.fit.data import FitData, read_fit_data
from hessdsl.fit.judgement import limiting, refusals
from hessdsl.fit.law import CellLaw, compile_law
from hessdsl.fit.residuals import DataFit, data_fit, residual_text, table_text
from hessdsl.fit.table import PointTable, check_companions, find_table, placeholder, point_tables
from hessdsl.fit.writer import (
    DIGITS,
    class_entry,
    elaborate_generated,
    inherited_modifiers,
    number_literal,
    package_and_root,
    setting_value,
    to_display,
    to_si,
    value_text,
)
from hessdsl.lang import ast
from hessdsl.lang.builtins import KEYWORDS
from hessdsl.lang.printer import expr as print_expr
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import constant_bounds, evaluate_parameters
from hessdsl.model.library import Library, library_roots
from hessdsl.results.export import write_atomic

ABSURD = 100.0
"""A residual above this multiple of the largest measured value is no answer: the trial
parameters are rejected like a non-finite result (e.g. a law evaluated past its pole)."""


@dataclass
class CellFit:
    """What `hess fit` found and did."""

    name: str
    base: str
    like: str | None
    copied: list[str]  # 'name = value' copied from the like cell
    fitted: tuple[str, ...]
    values: dict[str, float]  # SI, as written (rounded)
    stderr: dict[str, float]
    units: dict[str, str]
    condition: float
    evaluations: int
    sets: list[DataFit]
    law: CellLaw
    text: str
    path: Path
    notes: list[str] = field(default_factory=list)
    unset: list[str] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)
    checks: list[DataFit] = field(default_factory=list)  # data compared with, not fitted
    tables: list[PointTable] = field(default_factory=list)  # tables written from points
    written: bool = False

    def display(self, name: str) -> float:
        return to_display(self.values[name], self.units[name])


def _linear(law: CellLaw, fitted: tuple[str, ...]) -> list[int]:
    """Indices of fitted parameters the targets are linear in (their derivative free of every
    fitted parameter) and no integrated state depends on: solved exactly for a start."""
    names = {symbol(p) for p in fitted}
    out = []
    for j, p in enumerate(fitted):
        s = symbol(p)
        if any(s in e.free_symbols for e in law.derivatives.values()):
            continue
        if all(not (sp.diff(e, s).free_symbols & names) for e in law.expressions.values()):
            out.append(j)
    return out


def _check_name_and_out(name: str, out, lib_paths):
    if not name.isidentifier() or name in KEYWORDS:
        raise error(Span("--name"), f"'{name}' is not a valid class name",
                    "a name is letters, digits and '_', not starting with a digit, and not a "
                    "keyword")
    path = Path(out) if out is not None else Path(f"{name}.hess")
    if path.suffix != ".hess":
        raise error(Span("--out"), f"'{path}' does not end in .hess")
    if path.parent != Path("") and not path.parent.is_dir():
        raise error(Span("--out"), f"folder '{path.parent}' does not exist")
    within, root = package_and_root(path, lib_paths)
    notes = []
    if within and root not in library_roots(None, list(lib_paths)):
        lib_paths = [*lib_paths, root]  # the package's root folder: needed to find it
        notes.append(f"'{'.'.join(within)}' is a package under {root}: check the cell with "
                     f"hess check --lib {root} {path}")
    if within and path.stem != name:
        raise error(Span("--out"), f"'{path}' lies in package '{'.'.join(within)}', where the "
                                   f"file of class '{name}' must be named {name}.hess")
    return path, within, list(lib_paths), notes


def fit_cell(data: list[str | os.PathLike[str]], name: str, *, base: str,
             fit: list[str] = (), like: str | None = None,
             settings: list[tuple[str, str, str]] = (), out: str | os.PathLike | None = None,
             lib_paths=(), description: str | None = None, plot: str | None = None,
             check: list[str | os.PathLike[str]] = (), tables: list[tuple[str, str, str]] = (),
             write: bool = True) -> CellFit:
    """Fit the parameters ``fit`` of the cell class ``base`` to the data sets ``data``.

    ``settings`` are (parameter, value text, label for messages) from the command line, e.g.
    ``("Q", "5 [A*h]", "--set Q")``; they win over the modifiers of the ``like`` cell, which
    win over the base class's values. A setting of a fitted parameter is its start value.
    The data sets ``check`` are not fitted: the fitted model is only compared with them.
    ``tables`` are (table parameter, file of points, label for messages), e.g. ``("ocv",
    "ocv.csv", "--table ocv")``: those tables are written from the points (fit/table.py).
    With tables and nothing to fit (``fit`` and ``data`` empty) the cell is the tables and
    the settings. Raises a located :class:`HessError` (and writes nothing) when the data do
    not determine the parameters."""
    path, within, lib_paths, notes = _check_name_and_out(name, out, lib_paths)
    abspath = path.resolve()
    lib = Library(library_roots(abspath, lib_paths))
    base_entry = class_entry(lib, base, "--base")
    base_flat = Elaborator(lib).flatten(base_entry, check_values=False)
    params = [v.name for v in base_flat.parameters()]
    fitted = tuple(dict.fromkeys(fit))
    _check_the_task(fitted, data, tables)
    for p in fitted:
        v = base_flat.variables.get(p)
        if v is None or not v.is_parameter:
            raise error(Span("--fit"), f"'{base_entry.name}' has no parameter '{p}'",
                        did_you_mean(p, params))
        if v.base_type != "Real":
            raise error(Span("--fit"), f"'{p}' is a {v.base_type} parameter; only Real "
                                       "parameters are fitted")
    mods: dict = {}
    like_entry = None
    if like is not None:
        like_entry = class_entry(lib, like, "--like")
        if not lib.is_subclass(like_entry, base_entry):
            raise error(Span("--like"), f"'{like_entry.name}' does not extend "
                                        f"'{base_entry.name}'", "choose a cell of the base class")
        Elaborator(lib).flatten(like_entry, check_values=False)  # its own errors, located
        mods = inherited_modifiers(lib, like_entry, base_entry)
    like_mods = dict(mods)
    for pname, text, label in settings:
        v = base_flat.variables.get(pname)
        if v is None or not v.is_parameter:
            raise error(Span(label), f"'{base_entry.name}' has no parameter '{pname}'",
                        did_you_mean(pname, params))
        mods[pname] = ast.Modification((pname,), setting_value(v, text, label))
    twice = [label for i, (pname, _, label) in enumerate(tables)
             if pname in (t[0] for t in tables[:i])]
    if twice:
        raise error(Span(twice[0]), "this table is given twice", "give one file of points")
    calls = [(find_table(lib, base_entry, pname, label), src) for pname, src, label in tables]
    check_companions(lib, base_entry, [c for c, _ in calls])
    for call, _ in calls:
        mods.update({m.path[0]: m for m in placeholder(call, base_flat)})
    order = {v: i for i, v in enumerate(base_flat.variables)}

    def ordered(m: dict) -> list:
        return sorted(m.values(), key=lambda x: order.get(".".join(x.path), len(order)))

    _, flat = elaborate_generated(abspath, name, "preliminary", within, base_entry,
                                  ordered(mods), lib_paths)
    made = point_tables(calls, flat, base_entry.name)
    if made:
        mods.update({m.path[0]: m for t in made for m in t.modifiers})
        _, flat = elaborate_generated(abspath, name, "preliminary", within, base_entry,
                                      ordered(mods), lib_paths)
    copied = [f"{k} = {print_expr(m.value)}" for k, m in like_mods.items()
              if isinstance(m, ast.Modification) and m.value is not None and mods[k] is m]
    sets = [read_fit_data(d, base_entry.name, flat.variables) for d in data]
    checks = [read_fit_data(d, base_entry.name, flat.variables) for d in check]
    law = compile_law(flat, sets + checks, base_entry.name) if sets or checks else None
    if law is not None:
        _check_parameters(law, flat, fitted, like, base_entry.name)
    ls = _least_squares(flat, law, fitted, sets, base_entry.name) if fitted else None
    sol = ls.sol if ls is not None else None

    # the values as written (rounded), and everything reported from them
    variables = flat.variables
    written: dict[str, float] = {}
    for j, p in enumerate(fitted):
        unit = variables[p].unit
        literal = number_literal(to_display(sol.values[j], unit), unit, DIGITS)
        mods[p] = ast.Modification((p,), literal)
        num = literal.operand if isinstance(literal, ast.Unary) else literal
        written[p] = to_si(-num.value if isinstance(literal, ast.Unary) else num.value, unit)
    results = []
    if law is not None:
        env = evaluate_parameters(flat, {p: np.array([v]) for p, v in written.items()}, 1)
        results = [data_fit(d, law, law.simulate(d, env)[0]) for d in sets + checks]
    if ls is not None:
        with np.errstate(all="ignore"):
            env1 = evaluate_parameters(flat, {}, 1)
        notes += limiting(flat, law, fitted, sol, ls.residuals, env1)
    plots = _plots(plot, name, results, law) if plot is not None and results else []
    problems = refusals(fitted, sol, variables, ls.lower, ls.upper) if ls is not None else []
    if problems:
        last = problems[-1]
        problems[-1] = Diagnostic(last.span, last.message,
                                  (*last.hints, *(f"note: {n}" for n in notes),
                                   "no model was written"))
        raise HessError(problems)

    lead = description or (f"cell {name}" if like_entry is None else
                           f"{like_entry.node.description or like_entry.name}, refitted"
                           if fitted else f"tables from points, the rest as {like_entry.name}")
    summary = "; ".join(f"{r.data.name}{' (check)' if r.data in checks else ''}: "
                        f"{residual_text(r, law)}" for r in results)
    desc = "; ".join([f"{lead}", *(table_text(t) for t in made),
                      *([f"hess fit of {', '.join(fitted)}: {summary}"] if fitted else []),
                      *([f"compared with {summary}"] if summary and not fitted else [])])
    text, final = elaborate_generated(abspath, name, desc, within, base_entry, ordered(mods),
                                      lib_paths)
    unset = [v.name for v in final.parameters() if v.value is None]
    fitres = CellFit(name, base_entry.name, like_entry.name if like_entry else None, copied,
                     fitted, written, dict(zip(fitted, map(float, sol.stderr), strict=True))
                     if sol is not None else {}, {p: variables[p].unit for p in fitted},
                     sol.condition if sol is not None else math.nan,
                     sol.evaluations if sol is not None else 0, results[:len(sets)], law,
                     text, path, notes, unset, plots, results[len(sets):], made)
    if write:
        write_atomic(path, text)
        fitres.written = True
    return fitres


def _check_the_task(fitted, data, tables) -> None:
    """Parameters to fit need data to fit to, and data need parameters; tables alone are a
    task of their own."""
    if not fitted and not tables:
        raise error(Span("--fit"), "nothing to do: no parameter to fit and no table to write",
                    "name the parameters to fit: --fit R0,R1,C1, or give a table's points: "
                    "--table ocv=POINTS.csv")
    if fitted and not data:
        raise error(Span("--fit"), f"no data to fit {', '.join(fitted)} to",
                    "give the data files first: hess fit DATA.csv … --fit …")
    if data and not fitted:
        raise error(Span(os.fspath(data[0])), "a data file to fit to, but no parameter to fit",
                    "name the parameters with --fit, or give the file with --check to "
                    "compare the cell with it")


def _check_parameters(law: CellLaw, flat, fitted, like, cell: str) -> None:
    """Every fitted parameter changes the measured variables, every other one they depend
    on has a value."""
    unused = [p for p in fitted if p not in law.parameters]
    if unused:
        raise error(Span("--fit"), f"the measured {', '.join(law.targets)} of "
                                   f"'{cell}' do not depend on "
                                   f"{', '.join(unused)}, so the data cannot determine "
                                   f"{'it' if len(unused) == 1 else 'them'}",
                    f"it depends on {', '.join(p for p in law.parameters)}")
    with np.errstate(all="ignore"):
        env1 = evaluate_parameters(flat, {}, 1)
    missing = [p for p in law.parameters if p not in fitted
               and not np.all(np.isfinite(env1[p]))]
    if missing:
        hint = "copy the values of a cell of the same class with --like CELL" \
            if like is None else f"'{like}' does not set it either"
        raise HessError([Diagnostic(Span("hess fit"), f"parameter '{p}' has no value, but the "
                                    f"measured {', '.join(law.targets)} depend on it",
                                    (f"give it with --set {p}=VALUE, or fit it too", hint))
                         for p in missing])


@dataclass
class _LeastSquares:
    """The solution, its residual function (for the notes on fixed parameters) and the
    bounds (for the refusals)."""

    sol: lsq.Solution
    residuals: object
    lower: np.ndarray
    upper: np.ndarray


def _least_squares(flat, law: CellLaw, fitted, sets, cell: str) -> _LeastSquares:
    """The fitted parameters by bounded least squares, each data set weighing the same."""
    variables = flat.variables
    with np.errstate(all="ignore"):
        env1 = evaluate_parameters(flat, {}, 1)
    lower = np.full(len(fitted), -np.inf)
    upper = np.full(len(fitted), np.inf)
    for j, p in enumerate(fitted):
        for which, limit in constant_bounds(variables[p]):
            (lower if which == "min" else upper)[j] = limit
    x0 = _start_values(fitted, variables, env1, lower, upper)
    weights = [math.sqrt(sum(len(d) for d in sets) / (len(sets) * len(d))) for d in sets]
    measured = [np.stack([d.columns[t] for t in law.targets]) for d in sets]
    limit = ABSURD * max(float(np.max(np.abs(m))) * w for m, w in zip(measured, weights,
                                                                       strict=True))

    def residuals(X: np.ndarray, extra: dict | None = None) -> np.ndarray:
        overrides = {p: X[:, j] for j, p in enumerate(fitted)} | (extra or {})
        env = evaluate_parameters(flat, overrides, X.shape[0])
        out = [(law.simulate(d, env) - m[None]) * w
               for d, m, w in zip(sets, measured, weights, strict=True)]
        r = np.concatenate([o.reshape(X.shape[0], -1) for o in out], axis=1)
        return np.where(np.abs(r) <= limit, r, np.nan)

    _refuse_a_broken_start(residuals(x0[None, :])[0], sets, law, fitted, x0, cell)
    return _LeastSquares(lsq.solve(residuals, x0, lower, upper, _linear(law, fitted)),
                         residuals, lower, upper)


def _start_values(fitted, variables, env1, lower, upper) -> np.ndarray:
    """The fitted parameters' values, or mid-range between their min and max."""
    x0 = np.array([float(env1[p][0]) for p in fitted])
    for j, p in enumerate(fitted):
        if not math.isfinite(x0[j]):
            lo, hi = lower[j], upper[j]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise error(variables[p].span, f"fitted parameter '{p}' has no start value",
                            f"give one with --set {p}=VALUE, or declare its min and max in "
                            "the class")
            x0[j] = math.sqrt(lo * hi) if lo > 0 else 0.5 * (lo + hi)
    return x0


def _refuse_a_broken_start(start: np.ndarray, sets, law: CellLaw, fitted, x0, cell: str):
    """A model that is not finite at the start values: at the first such sample, with the
    likely cause when states are integrated (an unstable Euler step)."""
    if np.all(np.isfinite(start)):
        return
    d, at = _sample_of(sets, law, int(np.flatnonzero(~np.isfinite(start))[0]))
    variables = law.flat.variables
    hints = ["give better start values with --set NAME=VALUE"]
    if law.integrated:
        step = max(float(np.max(np.diff(x.time))) for x in sets)
        verb = "is" if len(law.integrated) == 1 else "are"
        hints.append(f"{', '.join(law.integrated)} {verb} integrated by explicit Euler on the "
                     f"data's time steps (here up to {step:g} s), which is unstable for a time "
                     "constant shorter than half a step: start with a slower one, or give "
                     "finer data")
    raise error(Span(d.path, int(d.lines[at]), 1),
                f"the model of '{cell}' is not finite (or absurd) at this sample with the "
                "start values " + ", ".join(f"{p} = {value_text(x0[j], variables[p].unit)}"
                                            for j, p in enumerate(fitted)), *hints)


def _sample_of(sets: list[FitData], law: CellLaw, k: int) -> tuple[FitData, int]:
    """The data set and sample of entry ``k`` of the stacked residual vector."""
    for d in sets:
        size = len(law.targets) * len(d)
        if k < size:
            return d, k % len(d)
        k -= size
    return sets[-1], len(sets[-1]) - 1


def _plots(folder: str, name: str, results: list[DataFit], law: CellLaw) -> list[Path]:
    from hessdsl.fit.plot import plot_data_fit  # matplotlib: only with --plot

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    return [plot_data_fit(r, law, out / f"{name}_{r.data.name}.png") for r in results]
