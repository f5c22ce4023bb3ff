"""Data tables: points known when the model is built, linear interpolation between them.

`interpolate(x, y, u, extrapolation = "hold")` (1-D) and `interpolate(x, y, z, u, v,
extrapolation = …)` on a grid (2-D, z[size(x), size(y)]), as Modelica's CombiTable1Ds /
CombiTable2Ds with linear smoothness. Outside the points the end values hold ("hold") or the
value is NaN ("refuse": the design fails where it is reached). Points come inline or from a
CSV column (`readColumn("ocv.csv", "soc")`), read as strictly as the drive cycles.

`lookup` is the numpy reference; compile/codegen.py writes the same arithmetic into the
generated code (O(1) on evenly spaced points, a binary search otherwise).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean
from hessdsl.lang import ast

EXTRAPOLATION = ("hold", "refuse")
MAX_CSV_BYTES = 50 * 2**20
UNIFORM = 1e-9  # relative spread of the steps below which a grid is evenly spaced


def check_breakpoints(points: list[float], span: Span, what: str) -> None:
    if not points:
        raise HessError(Diagnostic(span, f"a table needs at least 1 point along {what}, "
                                         "found none"))
    for i, (a, b) in enumerate(zip(points, points[1:], strict=False)):
        if not (math.isfinite(a) and math.isfinite(b)):
            raise HessError(Diagnostic(span, f"the points along {what} must be finite numbers"))
        if b <= a:
            raise HessError(Diagnostic(span, f"the points along {what} must increase: point "
                                             f"{i + 2} ({b:g}) is not above point {i + 1} "
                                             f"({a:g})"))


def table(args, grid, values, extrapolation: str, span: Span, axis_spans, axis_names):
    """The Table of the points, or fewer dimensions: along an axis of one point the table is
    constant (as Modelica's tables of one row or column), so that axis and its argument are
    dropped; a table of one point is that value. "refuse" needs two points along each axis
    (with one, every other value would be outside)."""
    single = [i for i, g in enumerate(grid) if len(g) == 1]
    if single and extrapolation == "refuse":
        what = axis_names[single[0]]
        raise HessError(Diagnostic(axis_spans[single[0]], f"one point along {what} with "
                                   "extrapolation = \"refuse\": every other value is "
                                   "outside the table",
                                   (f"give 2 points or more along {what}, or extrapolation = "
                                    f"\"hold\" (the table is then constant along {what})",)))
    z = np.asarray(values, dtype=float).reshape([len(g) for g in grid])
    z = z[tuple(0 if len(g) == 1 else slice(None) for g in grid)]
    kept = [i for i, g in enumerate(grid) if len(g) > 1]
    if not kept:
        return ast.Num(float(z), repr(float(z)), span=span)
    return ast.Table(("interpolate",), tuple(args[i] for i in kept),
                     grid=tuple(grid[i] for i in kept), values=tuple(z.ravel().tolist()),
                     extrapolation=extrapolation, span=span)


def uniform_step(points: tuple[float, ...]) -> float | None:
    """The step of evenly spaced points (to rounding), else None."""
    steps = np.diff(points)
    h = (points[-1] - points[0]) / (len(points) - 1)
    return h if np.all(np.abs(steps - h) <= UNIFORM * abs(h)) else None


def segment(grid: tuple[float, ...], u: np.ndarray):
    """(segment index, position in it 0..1, outside) for each u."""
    g = np.asarray(grid)
    uc = np.clip(u, g[0], g[-1])
    k = np.clip(np.searchsorted(g, uc, side="right") - 1, 0, len(g) - 2)
    t = (uc - g[k]) / (g[k + 1] - g[k])
    return k, t, (u < g[0]) | (u > g[-1])


def lookup(table: ast.Table, *points, by: str = ""):
    """The table's value at the points (numpy arrays broadcast), or its derivative by the
    arguments in ``by`` ("0", "1", "01"): piecewise constant, 0 where a held table is flat."""
    hold = table.extrapolation == "hold"
    segs = [segment(g, np.asarray(p, dtype=float))
            for g, p in zip(table.grid, points, strict=True)]
    widths = [np.diff(np.asarray(g))[k] for g, (k, _, _) in zip(table.grid, segs, strict=True)]
    if len(table.grid) == 1:
        (k, t, _), y = segs[0], np.asarray(table.values)
        value = (y[k + 1] - y[k]) / widths[0] if by else y[k] + t * (y[k + 1] - y[k])
    else:
        (ki, ti, oi), (kj, tj, oj) = segs
        z = np.asarray(table.values).reshape(len(table.grid[0]), len(table.grid[1]))
        z00, z10, z01, z11 = z[ki, kj], z[ki + 1, kj], z[ki, kj + 1], z[ki + 1, kj + 1]
        if by == "01":
            value = (z11 - z10 - z01 + z00) / (widths[0] * widths[1])
        elif by == "0":
            value = ((1 - tj) * (z10 - z00) + tj * (z11 - z01)) / widths[0]
        elif by == "1":
            value = ((1 - ti) * (z01 - z00) + ti * (z11 - z10)) / widths[1]
        else:
            value = (1 - ti) * (1 - tj) * z00 + ti * (1 - tj) * z10 + (1 - ti) * tj * z01 \
                + ti * tj * z11
    outside = np.zeros(np.shape(value), dtype=bool)
    for axis, (_, _, o) in enumerate(segs):
        if not hold or str(axis) in by:
            outside = outside | o
    return np.where(outside, np.nan if not hold else 0.0, value)


def read_column(path: Path, column: str, span: Span) -> list[float]:
    """A column of a CSV file with a header row: every cell a number, no ragged rows; errors
    at the file's line and column (or at the .hess string naming it)."""
    try:
        size = path.stat().st_size
        if size > MAX_CSV_BYTES:
            raise HessError(Diagnostic(span, f"'{path}' is {size / 2**20:.1f} MiB; tables are "
                                             f"limited to {MAX_CSV_BYTES // 2**20} MiB"))
        raw = path.read_bytes()
    except OSError as err:
        raise HessError(Diagnostic(span, f"cannot read table file '{path}': "
                                         f"{err.strerror}")) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise HessError(Diagnostic(Span(str(path), line, 1), f"not valid UTF-8: byte "
                                                             f"0x{raw[err.start]:02x}")) from None
    rows = [(i, r) for i, r in enumerate(csv.reader(io.StringIO(text)), 1)
            if any(c.strip() for c in r)]
    if not rows:
        raise HessError(Diagnostic(span, f"table file '{path}' is empty"))
    header_line, header = rows[0]
    names = [h.strip() for h in header]
    if column not in names:
        raise HessError(Diagnostic(span, f"'{path.name}' has no column '{column}'",
                                   (did_you_mean(column, names) or
                                    "its columns: " + ", ".join(names),)))
    col = names.index(column)
    values, problems = [], []
    for line, row in rows[1:]:
        if len(row) != len(names):
            problems.append(Diagnostic(Span(str(path), line, 1), f"ragged row: {len(row)} "
                                                                 f"cells, the header has "
                                                                 f"{len(names)}"))
            continue
        cell = row[col].strip()
        try:
            value = float(cell)
            if not math.isfinite(value):
                raise ValueError
            values.append(value)
        except ValueError:
            what = "empty cell" if not cell else f"not a finite number: '{cell}'"
            problems.append(Diagnostic(Span(str(path), line, col + 1),
                                       f"{what} in column '{column}'"))
        if len(problems) >= 20:
            break
    if problems:
        raise HessError(problems)
    if not values:
        raise HessError(Diagnostic(Span(str(path), header_line, 1), f"'{path.name}' has a "
                                                                    "header but no rows"))
    return values
