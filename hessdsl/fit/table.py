"""Tables straight from points: `hess fit --table ocv=points.csv` (docs/fit.md).

A table parameter of the cell (``ocv`` in ``Voc = interpolate(soc, ocv, SoC, …)`` or, on a
grid, ``Voc = interpolate(soc, temp, ocv, SoC, T, …)``) is data, not something to fit: its
values are the measured points. The file's columns are named after the cell's variables, as
for the fitted data; the variable the table defines (``Voc``) must be a column, and each
lookup argument (``SoC``, ``T``) is a column or computed from the columns through the cell's
own equations (``SoC = 1 - It/Q`` from a charge counter ``It``), never a state held at its
start value.

The points are resampled linearly onto an evenly spaced grid — the table code looks such a
grid up in O(1) — written as a range ``start:step:stop`` whose step is the round number (1, 2
or 5 times a power of ten) at or below the points' mean spacing, from the last grid point at
or below the first point to the first at or above the last (the grid's end values, less than
a step beyond the points, continue the end segments). On a grid (2-D) the points are curves:
the argument with fewer distinct values (the temperature of a datasheet's curves) keeps its
values as the other axis, and each curve is resampled along the first; every curve must
cover the grid. Tables on the same axes (``ocv`` and ``r`` of ``Cells.TableCell``) are
written on one grid. Only the points are written; the least squares never sees them.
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
    """Where a table parameter is used: ``defines = interpolate(axes…, values, arguments…)``."""

    values: str  # the table parameter given by the points (ocv)
    axes: tuple[str, ...]  # the parameters of its breakpoints (soc, temp)
    arguments: tuple[str, ...]  # the variables it is looked up at (SoC, T)
    defines: str  # the variable it defines (Voc)
    span: Span


@dataclass
class PointTable:
    """A table made from a file of points, and how well the written table follows them."""

    call: TableCall
    data: FitData
    points: int  # points of the file
    grid: tuple[np.ndarray, ...]  # breakpoints per axis, as written (SI)
    table: np.ndarray  # values as written (SI), shaped like the grid
    rms: float  # the written table against the file's points (SI)
    max_error: float
    max_line: int
    unit: str  # of the values
    modifiers: tuple[ast.Modification, ...]  # the axes (soc = a:h:b, temp = {…}), the values


@dataclass
class _Points:
    """The points of one table's file: arguments (n, dims) and values (n), SI."""

    call: TableCall
    data: FitData
    x: np.ndarray
    y: np.ndarray


def find_table(lib, entry, parameter: str, label: str) -> TableCall:
    """The ``interpolate`` whose values are ``parameter``, in the class ``entry`` or the
    classes it extends; a located error when there is none or it is not a variable's
    definition."""
    found = [(eq, c) for eq, c in _table_calls(lib, entry) if _values_of(c) == parameter]
    if not found:
        raise error(Span(label), f"'{entry.name}' has no table whose values are '{parameter}'",
                    "--table names the values of an interpolate(points, values, argument) of "
                    "the cell, e.g. --table ocv=ocv.csv")
    eq, call = found[0]
    dims = len(call.args) // 2
    if not (isinstance(eq.lhs, ast.Ref) and len(eq.lhs.name) == 1 and eq.rhs is call):
        raise error(eq.span, f"the table '{parameter}' must define a variable "
                             "(Voc = interpolate(…)) for hess fit to read its points")
    for what, e in (*(("points", a) for a in call.args[:dims]),
                    *(("argument", a) for a in call.args[dims + 1:])):
        if _name(e) is None:
            raise error(e.span, f"the table's {what} must be a name for hess fit to make the "
                                f"table '{parameter}' from points")
    return TableCall(parameter, tuple(_name(a) for a in call.args[:dims]),
                     tuple(_name(a) for a in call.args[dims + 1:]), eq.lhs.name[0], call.span)


def check_companions(lib, entry, given: list[TableCall]) -> None:
    """Tables on the same breakpoints are written on one grid: every table of the class on
    an axis of a given table must be given too, on the same axes."""
    by_name = {c.values: c for c in given}
    for c in given:
        for _, call in _table_calls(lib, entry):
            other = _values_of(call)
            axes = {_name(a) for a in call.args[:len(call.args) // 2]}
            shared = [a for a in c.axes if a in axes]
            if other == c.values or not shared:
                continue
            points = ", ".join(shared)
            if other not in by_name:
                raise error(call.span, f"the table '{other or 'here'}' is on the points "
                                       f"{points} of '{c.values}' too: hess fit writes them "
                                       "on one grid, so it needs the points of both",
                            f"give its points too: --table {other or 'VALUES'}=POINTS.csv")
            if by_name[other].axes != c.axes:
                raise error(call.span, f"this table shares the points {points} with "
                                       f"'{c.values}' but not its other axes: hess fit makes "
                                       "tables from points on a common grid only when they "
                                       "have the same axes")


def _table_calls(lib, entry) -> list:
    out = [(eq, c) for eq in entry.node.equations if isinstance(eq, ast.Equation)
           for c in _calls(eq.rhs) if c.func == ("interpolate",) and len(c.args) in (3, 5)]
    for ext in entry.node.extends:
        out += _table_calls(lib, lib.resolve(entry, ext.base, ext.span, entry.file))
    return out


def _name(e) -> str | None:
    if isinstance(e, ast.Ref) and len(e.name) == 1 and not e.subscripts:
        return e.name[0]
    return None


def _values_of(call: ast.Call) -> str | None:
    return _name(call.args[len(call.args) // 2])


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
    """Two points per axis, so that the cell elaborates before the table's points are
    known."""
    values: ast.Expr = ast.SetLit((_num(0), _num(0)))
    for _ in call.axes[1:]:
        values = ast.SetLit((values, values))
    return (*(ast.Modification((a,), ast.SetLit((_num(0), _num(1)),
                                                 flat.variables[arg].unit or None))
              for a, arg in zip(call.axes, call.arguments, strict=True)),
            ast.Modification((call.values,), replace(values, unit=flat.variables[
                call.defines].unit or None)))


def _num(x: float) -> ast.Num:
    return ast.Num(float(x), f"{x:g}")


def point_tables(given: list[tuple[TableCall, str]], flat: FlatModel,
                 cell: str) -> list[PointTable]:
    """The tables of ``given`` (call, file of points), read against the cell ``flat``
    (elaborated with the user's settings); tables on the same axes share one grid."""
    groups: dict[tuple[str, ...], list[_Points]] = {}
    for call, path in given:
        groups.setdefault(call.axes, []).append(_read_points(call, path, flat, cell))
    made = {t.call.values: t for group in groups.values() for t in _on_one_grid(group, flat)}
    return [made[call.values] for call, _ in given]


def _read_points(call: TableCall, path, flat: FlatModel, cell: str) -> _Points:
    data = read_fit_data(path, cell, flat.variables)
    if call.defines not in data.columns:
        names = [v for v in flat.variables if not flat.variables[v].is_parameter]
        raise error(_header(data), f"the points of the table '{call.values}' need a column "
                                   f"'{call.defines}' (the variable it defines)",
                    f"the table is {call.defines} = interpolate("
                    f"{', '.join((*call.axes, call.values, *call.arguments))}, …)",
                    *(f"'{h}' names nothing of '{cell}': {did_you_mean(h, names)}"
                      for h in data.ignored if did_you_mean(h, names)))
    x = _arguments(call, data, flat, cell)
    keys: dict[tuple[float, ...], int] = {}
    for row, line in zip(map(tuple, x), data.lines, strict=True):
        if row in keys:
            at = ", ".join(f"{a} = {_show(v, flat.variables[a].unit)}"
                           for a, v in zip(call.arguments, row, strict=True))
            raise error(Span(data.path, int(line), 1),
                        f"a second point of the table '{call.values}' at {at} (the first is "
                        f"at line {keys[row]})",
                        "a table passes through its points: give one value per point "
                        "(the mean of repeated measurements)")
        keys[row] = int(line)
    return _Points(call, data, x, data.columns[call.defines])


def _header(data: FitData) -> Span:
    return Span(data.path, data.header_line, 1)


def _show(value: float, unit: str) -> str:
    return f"{to_display(value, unit):.{DIGITS}g}" + (f" {unit}" if unit else "")


def _arguments(call: TableCall, data: FitData, flat: FlatModel, cell: str) -> np.ndarray:
    """The lookup arguments at each point (n, dims): columns, or computed from the columns
    through the cell's equations; a state the points do not give is refused (it would be
    held at its start value, the same for every point)."""
    missing = tuple(a for a in call.arguments if a not in data.columns)
    computed: dict[str, np.ndarray] = {}
    if missing:
        given = replace(data, columns={k: v for k, v in data.columns.items()
                                       if k != call.defines})
        why = (f"{', '.join(missing)} at the points of the table '{call.values}' "
               f"{'is' if len(missing) == 1 else 'are'} computed from the columns of "
               f"{Path(data.path).name}")
        try:
            law = compile_law(flat, [given], cell, targets=missing)
        except HessError as err:
            raise HessError([Diagnostic(d.span, d.message, (*d.hints, why))
                             for d in err.diagnostics]) from None
        if law.held:
            names = ", ".join(law.held)
            held = (f"{names} {'is a state' if len(law.held) == 1 else 'are states'} of "
                    f"'{cell}'" if set(law.held) == set(missing) else
                    f"{why}, but from the state {names}")
            raise error(_header(data), f"the points of the table '{call.values}' give no "
                                       f"{' or '.join(missing)}: a column is needed",
                        f"{held}, which the points do not give: it would be its start value "
                        "at every point",
                        f"add a column {missing[0]} (for points at one {missing[0]}, with "
                        "that value in every row)")
        computed = dict(zip(missing, law.simulate(given, evaluate_parameters(flat, {}, 1))[0],
                            strict=True))
    return np.stack([data.columns[a] if a in data.columns else computed[a]
                     for a in call.arguments], axis=1)


@dataclass
class _Curve:
    """Points of one table along the resampled axis, at one value of the other (if any)."""

    points: _Points
    level: int  # index into the kept axis' values (0 in 1-D)
    rows: np.ndarray  # indices of its points, in file order


def _on_one_grid(group: list[_Points], flat: FlatModel) -> list[PointTable]:
    """The tables of ``group`` (same axes) resampled on one grid: along ``along`` evenly,
    along the other axis (2-D) at the distinct values of the points."""
    call = group[0].call
    dims = len(call.axes)
    arg_units = [flat.variables[a].unit for a in call.arguments]
    pooled = [np.unique(np.concatenate([p.x[:, i] for p in group])) for i in range(dims)]
    kept = _kept_axis(pooled) if dims == 2 else None
    along = 1 - kept if kept is not None else 0
    levels = pooled[kept] if kept is not None else np.zeros(1)
    curves = [c for p in group for c in _curves(p, kept, levels, group, arg_units)]
    arg, unit = call.arguments[along], arg_units[along]
    for c in curves:
        _check_order(c, along, arg, unit, kept, levels, arg_units)
    spans = [[to_display(float(v), unit) for v in c.points.x[c.rows, along]] for c in curves]
    step = min(_round_step((max(s) - min(s)) / (len(s) - 1)) for s in spans)
    decimals = max(0, -math.floor(math.log10(step)) + 1)
    start = round(math.floor(min(map(min, spans)) / step + 1e-9) * step, decimals)
    stop = round(math.ceil(max(map(max, spans)) / step - 1e-9) * step, decimals)
    for c, s in zip(curves, spans, strict=True):
        _check_cover(c, s, start, stop, step, along, arg, unit, kept, levels, arg_units)
    count = int(round((stop - start) / step)) + 1
    grid_along = np.array([to_si(start + i * step, unit) for i in range(count)])
    axis_mods = [ast.Modification((call.axes[along],), ast.Range(
        number_literal(start, None), number_literal(step, None), number_literal(stop, None),
        unit or None))]
    grid = [grid_along]
    if kept is not None:
        literals = [number_literal(to_display(float(v), arg_units[kept]), None, DIGITS)
                    for v in levels]
        axis_mods.append(ast.Modification((call.axes[kept],), ast.SetLit(
            tuple(literals), arg_units[kept] or None)))
        grid.append(np.array([to_si(_value(lit), arg_units[kept]) for lit in literals]))
        if along == 1:
            axis_mods.reverse()
            grid.reverse()
    return [_table(p, [c for c in curves if c.points is p], grid_along, tuple(grid), along,
                   tuple(axis_mods), flat) for p in group]


def _kept_axis(pooled) -> int:
    """The axis the points are curves at (a datasheet's temperatures): the one with fewer
    distinct values, the later on a tie."""
    return 0 if len(pooled[0]) < len(pooled[1]) else 1


def _curves(p: _Points, kept, levels, group, arg_units) -> list[_Curve]:
    if kept is None:
        return [_Curve(p, 0, np.arange(len(p.y)))]
    out = []
    for i, level in enumerate(levels):
        rows = np.flatnonzero(p.x[:, kept] == level)
        if rows.size == 0:
            arg = p.call.arguments[kept]
            other = next(q for q in group if np.any(q.x[:, kept] == level))
            raise error(_header(p.data), f"the points of the table '{p.call.values}' have no "
                                         f"curve at {arg} = {_show(level, arg_units[kept])}, "
                                         f"where those of '{other.call.values}' "
                                         f"({other.data.path}) have one",
                        f"tables on the same grid need points at the same {arg}")
        out.append(_Curve(p, i, rows))
    return out


def _at(c: _Curve, kept, levels, arg_units) -> str:
    """Which curve, in messages: 'of the table 'ocv' at T = 298.15 K'."""
    where = f"of the table '{c.points.call.values}'"
    if kept is None:
        return where
    return (f"{where} at {c.points.call.arguments[kept]} = "
            f"{_show(levels[c.level], arg_units[kept])}")


def _check_order(c: _Curve, along, arg, unit, kept, levels, arg_units) -> None:
    """At least two points, in increasing or decreasing order of the argument in the file (a
    point out of order is a typing error more often than a measurement)."""
    data = c.points.data
    xs = c.points.x[c.rows, along]
    if xs.size < 2:
        raise error(Span(data.path, int(data.lines[c.rows[0]]), 1),
                    f"the points {_at(c, kept, levels, arg_units)} have one {arg} only",
                    "a table needs at least 2 points along each curve"
                    + (f" (at fixed {c.points.call.arguments[kept]})" if kept is not None
                       else ""))
    sign = np.sign(xs[1] - xs[0])
    turns = np.flatnonzero(np.sign(np.diff(xs)) != sign)
    if turns.size:
        k = int(turns[0]) + 1
        raise error(Span(data.path, int(data.lines[c.rows[k]]), 1),
                    f"{arg} = {_show(xs[k], unit)} is out of order among the points "
                    f"{_at(c, kept, levels, arg_units)}: after {_show(xs[k - 1], unit)} "
                    f"(line {int(data.lines[c.rows[k - 1]])}) they "
                    f"{'increase' if sign > 0 else 'decrease'}",
                    f"give each curve's points in order of {arg}")


def _check_cover(c: _Curve, span, start, stop, step, along, arg, unit, kept, levels,
                 arg_units) -> None:
    """Every curve reaches to within a step of both ends of the grid (beyond its points the
    end segments are continued for less than a step)."""
    data = c.points.data
    xs = c.points.x[c.rows, along]
    for end, value, short in ((start, min(span), min(span) - start >= step * (1 - 1e-9)),
                              (stop, max(span), stop - max(span) >= step * (1 - 1e-9))):
        if short:
            row = c.rows[int(np.argmin(xs) if end == start else np.argmax(xs))]
            raise error(Span(data.path, int(data.lines[row]), 1),
                        f"the points {_at(c, kept, levels, arg_units)} end at {arg} = "
                        f"{value:g}, more than a step ({step:g}) from the end of the grid "
                        f"{start:g}:{step:g}:{stop:g}{f' [{unit}]' if unit else ''} that "
                        "other points reach",
                        "a table on a grid needs every curve over the whole grid: give "
                        f"points there, or leave out those of other curves beyond {value:g}")


def _table(p: _Points, curves: list[_Curve], grid_along: np.ndarray, grid, along: int,
           axis_mods, flat: FlatModel) -> PointTable:
    vunit = flat.variables[p.call.defines].unit
    rows = []
    for c in curves:
        xs, ys = p.x[c.rows, along], p.y[c.rows]
        order = np.argsort(xs)
        rows.append([number_literal(to_display(v, vunit), None, DIGITS)
                     for v in _resample(grid_along, xs[order], ys[order])])
    written = np.array([[to_si(_value(lit), vunit) for lit in row] for row in rows])
    fitted = np.empty_like(p.y)
    for c, row in zip(curves, written, strict=True):
        fitted[c.rows] = np.interp(p.x[c.rows, along], grid_along, row)
    error_at = fitted - p.y
    worst = int(np.argmax(np.abs(error_at)))
    if len(grid) == 1:
        values, table = ast.SetLit(tuple(rows[0]), vunit or None), written[0]
    else:  # z[i, j] at (grid[0][i], grid[1][j]): curves are columns when along == 0
        matrix = list(zip(*rows, strict=True)) if along == 0 else rows
        values = ast.SetLit(tuple(ast.SetLit(tuple(r)) for r in matrix), vunit or None)
        table = written.T if along == 0 else written
    return PointTable(p.call, p.data, len(p.y), grid, table,
                      float(np.sqrt(np.mean(error_at**2))), float(abs(error_at[worst])),
                      int(p.data.lines[worst]), vunit,
                      (*axis_mods, ast.Modification((p.call.values,), values)))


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
