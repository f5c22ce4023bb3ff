"""Tables straight from points: `hess fit --table ocv=points.csv` (docs/fit.md).

A table parameter of the cell (``ocv`` in ``Voc = interpolate(soc, ocv, SoC, …)``) is data,
not something to fit: its values are the measured points. The file's columns are named after
the cell's variables, as for the fitted data; the variable the table defines (``Voc``) must be
a column, and the lookup argument (``SoC``) is either a column or computed from the columns
through the cell's own equations (``SoC = 1 - It/Q`` from a charge counter ``It``). The points
are resampled linearly onto an evenly spaced grid — the table code looks such a grid up in
O(1) — written as a range ``start:step:stop`` whose step is the round number (1, 2 or 5 times
a power of ten) at or below the file's mean spacing, from the last grid point at or below the
first point to the first at or above the last (the grid's end values, less than a step beyond
the points, continue the end segments; beyond the grid the table holds them). Only the
points are written; the least squares never sees them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean, error
from hessdsl.fit.data import FitData, read_fit_data
from hessdsl.fit.law import compile_law
from hessdsl.fit.writer import DIGITS, number_literal, to_display, to_si
from hessdsl.lang import ast
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatModel


@dataclass(frozen=True)
class TableCall:
    """Where a table parameter is used: ``defines = interpolate(axis, values, argument)``."""

    values: str  # the table parameter given by the points (ocv)
    axis: str  # the parameter of its breakpoints (soc)
    argument: str  # the variable it is looked up at (SoC)
    defines: str  # the variable it defines (Voc)
    span: Span


@dataclass
class PointTable:
    """A table made from a file of points, and how well the written table follows them."""

    call: TableCall
    data: FitData
    points: int  # distinct points of the file
    grid: np.ndarray  # breakpoints as written (SI)
    table: np.ndarray  # values as written (SI)
    rms: float  # the written table against the file's points (SI)
    max_error: float
    max_line: int
    unit: str  # of the values
    modifiers: tuple[ast.Modification, ast.Modification]  # axis = a:h:b, values = {…}


def find_table(lib, entry, parameter: str, label: str) -> TableCall:
    """The 1-D ``interpolate`` whose values are ``parameter``, in the class ``entry`` or the
    classes it extends; a located error when there is none or it is not a variable's
    definition."""
    found = _table_calls(lib, entry, parameter)
    if not found:
        raise error(Span(label), f"'{entry.name}' has no table whose values are '{parameter}'",
                    "--table names the values of an interpolate(points, values, argument) of "
                    "the cell, e.g. --table ocv=ocv.csv")
    eq, call = found[0]
    dims = len(call.args) // 2
    if dims != 1:
        raise error(call.span, f"'{parameter}' is a table on a grid (2-D): hess fit makes 1-D "
                               "tables from points only",
                    "give the grid's values in the class, or use a cell with a 1-D table "
                    "(e.g. Cells.TheveninCell)")
    axis, arg = call.args[0], call.args[2]
    if not (isinstance(eq.lhs, ast.Ref) and len(eq.lhs.name) == 1 and eq.rhs is call):
        raise error(eq.span, f"the table '{parameter}' must define a variable "
                             "(Voc = interpolate(…)) for hess fit to read its points")
    for what, e in (("points", axis), ("argument", arg)):
        if not (isinstance(e, ast.Ref) and len(e.name) == 1 and not e.subscripts):
            raise error(e.span, f"the table's {what} must be a name for hess fit to make the "
                                f"table '{parameter}' from points")
    return TableCall(parameter, axis.name[0], arg.name[0], eq.lhs.name[0], call.span)


def _table_calls(lib, entry, parameter: str) -> list:
    out = [(eq, c) for eq in entry.node.equations if isinstance(eq, ast.Equation)
           for c in _calls(eq.rhs) if c.func == ("interpolate",) and len(c.args) in (3, 5)
           and isinstance(c.args[len(c.args) // 2], ast.Ref)
           and c.args[len(c.args) // 2].name == (parameter,)]
    for ext in entry.node.extends:
        out += _table_calls(lib, lib.resolve(entry, ext.base, ext.span, entry.file), parameter)
    return out


def _calls(e):
    if isinstance(e, ast.Call):
        yield e
        for a in e.args:
            yield from _calls(a)
    elif isinstance(e, ast.Unary):
        yield from _calls(e.operand)
    elif isinstance(e, ast.Binary):
        yield from _calls(e.left)
        yield from _calls(e.right)


def placeholder(call: TableCall, flat: FlatModel) -> tuple[ast.Modification, ...]:
    """Two points, so that the cell elaborates before the table's points are known."""
    unit = flat.variables[call.defines].unit or None
    axis_unit = flat.variables[call.argument].unit or None
    return (ast.Modification((call.axis,), ast.SetLit((_num(0), _num(1)), axis_unit)),
            ast.Modification((call.values,), ast.SetLit((_num(0), _num(0)), unit)))


def _num(x: float) -> ast.Num:
    return ast.Num(float(x), f"{x:g}")


def points_table(call: TableCall, path, flat: FlatModel, cell: str) -> PointTable:
    """The table of ``call`` from the points in the file ``path``, read against the cell
    ``flat`` (elaborated with the user's settings)."""
    data = read_fit_data(path, cell, flat.variables)
    where = Span(data.path, data.header_line, 1)
    if call.defines not in data.columns:
        names = [v for v in flat.variables if not flat.variables[v].is_parameter]
        raise error(where, f"the points of the table '{call.values}' need a column "
                           f"'{call.defines}' (the variable it defines)",
                    f"the table is {call.defines} = interpolate({call.axis}, {call.values}, "
                    f"{call.argument}, …)",
                    *(f"'{h}' names nothing of '{cell}': {did_you_mean(h, names)}"
                      for h in data.ignored if did_you_mean(h, names)))
    x = _argument(call, data, flat, cell)
    y = data.columns[call.defines]
    order = np.argsort(x, kind="stable")
    xs, first = np.unique(x[order], return_index=True)
    ys = np.add.reduceat(y[order], first) / np.diff(np.append(first, len(x)))
    if len(xs) < 2:
        raise error(where, f"the points of the table '{call.values}' have one "
                           f"{call.argument} only", "a table needs at least 2 points")
    unit = flat.variables[call.argument].unit
    lo, hi = (to_display(float(v), unit) for v in (xs[0], xs[-1]))
    step = _round_step((hi - lo) / (len(xs) - 1))
    decimals = max(0, -math.floor(math.log10(step)) + 1)
    start = round(math.floor(lo / step + 1e-9) * step, decimals)
    stop = round(math.ceil(hi / step - 1e-9) * step, decimals)
    count = int(round((stop - start) / step)) + 1
    grid = np.array([to_si(start + i * step, unit) for i in range(count)])
    vunit = flat.variables[call.defines].unit
    literals = [number_literal(to_display(v, vunit), None, DIGITS)
                for v in _resample(grid, xs, ys)]
    table = np.array([to_si(_value(lit), vunit) for lit in literals])
    error_at = np.interp(x, grid, table) - y  # hold beyond the grid, as the table does
    worst = int(np.argmax(np.abs(error_at)))
    axis = ast.Range(number_literal(start, None), number_literal(step, None),
                     number_literal(stop, None), unit or None)
    values = ast.SetLit(tuple(literals), vunit or None)
    return PointTable(call, data, len(xs), grid, table, float(np.sqrt(np.mean(error_at**2))),
                      float(abs(error_at[worst])), int(data.lines[worst]), vunit,
                      (ast.Modification((call.axis,), axis),
                       ast.Modification((call.values,), values)))


def _resample(grid: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Linear between the points; a grid point beyond them (less than a step) on the
    extension of the end segment, so the table passes through the end points."""
    out = np.interp(grid, xs, ys)
    for at, (i, j) in ((grid < xs[0], (0, 1)), (grid > xs[-1], (-2, -1))):
        slope = (ys[j] - ys[i]) / (xs[j] - xs[i])
        out[at] = ys[i] + slope * (grid[at] - xs[i])
    return out


def _value(lit) -> float:
    return -lit.operand.value if isinstance(lit, ast.Unary) else lit.value


def _round_step(h: float) -> float:
    """The largest of 1, 2, 5 times a power of ten at or below ``h``."""
    p = 10.0 ** math.floor(math.log10(h))
    return max(f * p for f in (1, 2, 5) if f * p <= h * (1 + 1e-9))


def _argument(call: TableCall, data: FitData, flat: FlatModel, cell: str) -> np.ndarray:
    """The lookup argument at each point: a column, or computed from the columns through the
    cell's equations."""
    if call.argument in data.columns:
        return data.columns[call.argument]
    given = replace(data, columns={k: v for k, v in data.columns.items()
                                   if k != call.defines})
    try:
        law = compile_law(flat, [given], cell, targets=(call.argument,))
    except HessError as err:
        raise HessError([Diagnostic(d.span, d.message, (
            *d.hints, f"{call.argument} at the points of the table '{call.values}' is "
                      f"computed from the columns of {Path(data.path).name}"))
            for d in err.diagnostics]) from None
    env = evaluate_parameters(flat, {}, 1)
    return law.simulate(given, env)[0, 0]
