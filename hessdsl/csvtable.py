"""The one strict CSV reader: drive cycles (compile/cycle.py) and fit data (fit/data.py).

A file is UTF-8 (a byte-order mark is fine), with CRLF or LF line ends, a header row, then
one row per sample; quoted cells are read, blank lines skipped, extra columns ignored. Every
problem is a :class:`~hessdsl.diagnostics.HessError` whose span names the file and the 1-based
line; ``Span.column`` is the 1-based index of the offending cell (CSV field), or 1 when the
whole line is at fault. File-level problems (missing file, empty file) have line 0.

The caller says which columns it needs (``choose``, given the header) and words its own
hints; the reading, the ragged rows, the cells that are not numbers and the checks shared by
both readers (finite values, strictly increasing times) are here, so both give the same errors.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from hessdsl.diagnostics import Collector, Diagnostic, HessError, Span, did_you_mean, error


@dataclass(frozen=True, eq=False)
class Table:
    """The chosen columns of a CSV file as float64 arrays, keyed by 0-based column index;
    ``lines`` are the 1-based file lines of the rows."""

    path: str
    header_line: int
    header: list[str]
    lines: np.ndarray
    values: dict[int, np.ndarray]

    def __len__(self) -> int:
        return int(self.lines.size)

    def span(self, row: int, column: int) -> Span:
        """Where row ``row`` (0-based) has its cell of column ``column`` (0-based)."""
        return Span(self.path, int(self.lines[row]), column + 1)


class _BadBytes(Exception):
    """Raised inside the line generator for a line that is not UTF-8."""

    def __init__(self, line: int, column: int, message: str):
        super().__init__(message)
        self.line = line
        self.column = column
        self.message = message


def _decoded_lines(fh, noun: str) -> Iterator[str]:
    """The lines of a binary file as text, strict UTF-8; a BOM on line 1 is dropped."""
    for lineno, raw in enumerate(fh, start=1):
        if lineno == 1 and raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
            raise _BadBytes(1, 1, f"the file is UTF-16 encoded; {noun} files must be UTF-8")
        try:
            yield raw.decode("utf-8-sig" if lineno == 1 else "utf-8")
        except UnicodeDecodeError as exc:
            bad = raw[exc.start]
            cell = raw[: exc.start].count(b",") + 1
            raise _BadBytes(lineno, cell, f"not valid UTF-8: byte 0x{bad:02x} in cell {cell}"
                            ) from None


def is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


Chooser = Callable[[list[str], int], list[tuple[int, str]]]
"""(header cells, header line) -> the (column index, name for messages) to read; it raises
the caller's own diagnostics for missing columns."""


def read_table(path: str | os.PathLike[str], noun: str, choose: Chooser, *, max_rows: int,
               empty_hint: str, header_hint: str, too_many_hint: str,
               comments: bool = False) -> Table:
    """Read the columns ``choose`` picks from the CSV file at ``path``.

    ``noun`` names the kind of file in messages ("drive cycle"); the hints are the caller's.
    With ``comments``, lines whose first cell starts with ``#`` are skipped like blank ones."""
    spath = os.fspath(path)
    file_span = Span(spath)
    try:
        fh = open(spath, "rb")  # noqa: SIM115 - opened apart from `with` to word its errors
    except FileNotFoundError:
        raise error(file_span, f"{noun} file not found") from None
    except IsADirectoryError:
        raise error(file_span, f"{noun} path is a directory, not a CSV file") from None
    except OSError as exc:
        raise error(file_span, f"cannot read {noun} file: {exc.strerror or exc}") from None
    try:
        return _read_open(fh, spath, noun, choose, max_rows, empty_hint, header_hint,
                          too_many_hint, comments)
    except _BadBytes as exc:
        raise error(Span(spath, exc.line, exc.column), exc.message,
                    'save the file as UTF-8 ("CSV UTF-8" in spreadsheet programs)') from None
    except OSError as exc:
        raise error(file_span, f"cannot read {noun} file: {exc.strerror or exc}") from None
    finally:
        fh.close()


def _read_open(fh, path: str, noun: str, choose: Chooser, max_rows: int, empty_hint: str,
               header_hint: str, too_many_hint: str, comments: bool) -> Table:
    reader = csv.reader(_decoded_lines(fh, noun), strict=True)

    def rows() -> Iterator[tuple[int, list[str]]]:
        while True:
            try:
                row = next(reader)
            except StopIteration:
                return
            except csv.Error as exc:
                raise error(Span(path, max(reader.line_num, 1), 1),
                            f"malformed CSV: {exc}") from None
            if all(not cell.strip() for cell in row):
                continue  # blank line, or a row of empty cells left by a spreadsheet
            if comments and row[0].lstrip().startswith("#"):
                continue
            yield reader.line_num, row

    row_iter = rows()
    first = next(row_iter, None)
    if first is None:
        raise error(Span(path), f"{noun} file is empty", empty_hint)
    header_line, header_cells = first
    header = [cell.strip() for cell in header_cells]
    if all(is_number(cell) for cell in header):
        raise error(Span(path, header_line, 1),
                    "no header row: the first line holds numbers, not column names", header_hint)
    columns = choose(header, header_line)

    width = len(header)
    values: list[list[float]] = [[] for _ in columns]
    lines: list[int] = []
    ragged = Collector("ragged rows")
    bad_cells = Collector("bad cells")
    for line, row in row_iter:
        if len(lines) >= max_rows:
            raise error(Span(path, line, 1), f"too many samples: more than {max_rows} rows; "
                                             "refusing to read the file", too_many_hint)
        lines.append(line)
        if len(row) != width:
            ragged.add(Span(path, line, min(len(row), width) + 1),
                       f"ragged row: {len(row)} cells, but the header has {width} columns")
            continue
        for (col, col_name), out in zip(columns, values, strict=True):
            cell = row[col].strip()
            try:
                out.append(float(cell))
            except ValueError:
                out.append(np.nan)
                what = "empty cell" if not cell else f"not a number: '{cell}'"
                bad_cells.add(Span(path, line, col + 1), f"{what} in column '{col_name}'")
    if ragged.count or bad_cells.count:
        raise HessError(ragged.diagnostics() + bad_cells.diagnostics())

    line_no = np.asarray(lines, dtype=np.int64)
    arrays = {col: np.asarray(v, dtype=np.float64) for (col, _), v in zip(columns, values,
                                                                            strict=True)}
    non_finite = Collector("non-finite values")
    for col, col_name in columns:
        arr = arrays[col]
        for k in np.flatnonzero(~np.isfinite(arr)):
            non_finite.add(Span(path, int(line_no[k]), col + 1),
                           f"non-finite value {arr[k]} in column '{col_name}'")
    if non_finite.count:
        raise HessError(non_finite.diagnostics())
    return Table(path, header_line, header, line_no, arrays)


def missing_column(path: str, header_line: int, header: list[str], column: str,
                   message: str, *more_hints: str) -> Diagnostic:
    """A column the reader needs is not in the header: the columns found, and the likely
    cause (another separator than ',', or a misspelling)."""
    hints = ["columns found: " + ", ".join(f"'{h}'" for h in header), *more_hints]
    separators = [name for sep, name in ((";", "';'"), ("\t", "tabs")) if sep in header[0]]
    if len(header) == 1 and separators:
        hints.append(f"the file seems to separate cells with {separators[0]}; only ',' is "
                     "supported")
    else:
        hints.append(did_you_mean(column, header))
    return Diagnostic(Span(path, header_line, 1), message, tuple(h for h in hints if h))


def not_increasing(table: Table, column: int) -> list[Diagnostic]:
    """A diagnostic per sample whose time in ``column`` does not follow the one before."""
    t = table.values[column]
    found = Collector("time steps <= 0")
    for k in np.flatnonzero(np.diff(t) <= 0):
        kind = "duplicated" if t[k + 1] == t[k] else "decreasing"
        found.add(table.span(k + 1, column),
                  f"time not strictly increasing ({kind} time): {t[k + 1]:g} s follows "
                  f"{t[k]:g} s on line {int(table.lines[k])}")
    return found.diagnostics()
