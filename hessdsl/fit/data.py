"""Fit data: a CSV file whose columns are named after the cell's variables.

The header names ``time`` (Modelica's independent variable, optional) and variables of the
cell class being fitted, each with an optional unit in brackets (``V [mV]``,
``T [degC]``, ``It [mA*h]``; a plain name is in the variable's declared unit). An input
or a state of the cell is taken from the data; any other variable is measured, so the fit
compares the model's value with it. Lines whose first cell starts with ``#`` are comments.
The reading itself is the one strict CSV reader of hessdsl/csvtable.py.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hessdsl.csvtable import missing_column, not_increasing, read_table
from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean, error
from hessdsl.model import units
from hessdsl.model.flat import FlatVar

TIME = "time"
MAX_ROWS = 200_000
_HEADER = re.compile(r"^([^\[\]]*?)\s*(?:\[\s*([^\]]*?)\s*\])?$")


@dataclass(frozen=True, eq=False)
class FitData:
    """One data set in SI: ``time`` (s, or None for points without time) and a column per
    variable of the cell; ``lines`` are the 1-based file lines of the samples."""

    path: str
    header_line: int
    lines: np.ndarray
    time: np.ndarray | None
    columns: dict[str, np.ndarray]
    headers: dict[str, str]  # variable -> its header cell as written
    ignored: tuple[str, ...]  # header cells that name nothing of the cell

    def __len__(self) -> int:
        return int(self.lines.size)

    @property
    def name(self) -> str:
        return Path(self.path).stem


def read_fit_data(path: str | os.PathLike[str], cell: str,
                  variables: dict[str, FlatVar]) -> FitData:
    """Read a data set for the cell class ``cell`` with the given flat ``variables``."""
    spath = os.fspath(path)
    chosen: dict[int, tuple[str, units.UnitInfo]] = {}
    ignored: list[str] = []

    def choose(header: list[str], header_line: int) -> list[tuple[int, str]]:
        problems: list[Diagnostic] = []
        seen: dict[str, int] = {}
        for i, cell_text in enumerate(header):
            m = _HEADER.match(cell_text)
            name, unit_text = (m.group(1), m.group(2)) if m else (cell_text, None)
            span = Span(spath, header_line, i + 1)
            var = variables.get(name)
            if name != TIME and var is None:
                ignored.append(cell_text)
                continue
            if var is not None and var.is_parameter:
                problems.append(Diagnostic(span, f"'{name}' is a parameter of '{cell}', not a "
                                                 "variable a data column can give",
                                           (f"fit it with --fit {name}, or set it with --set",)))
                continue
            if var is not None and var.dims is None:
                problems.append(Diagnostic(span, f"'{name}' of '{cell}' is a {var.base_type}; "
                                                 "data columns are numbers"))
                continue
            if name in seen:
                problems.append(Diagnostic(span, f"column '{name}' appears twice in the header"))
                continue
            seen[name] = i
            declared = "s" if name == TIME else var.unit
            dims = units.unit("s", span).dims if name == TIME else var.dims
            try:
                info = units.unit(unit_text if unit_text is not None else declared, span)
            except HessError as err:
                problems.extend(err.diagnostics)
                continue
            if info.dims != dims:
                problems.append(Diagnostic(span, f"column '{name}' is in {unit_text}, but "
                                                 f"'{name}' needs a unit of "
                                                 f"{units.describe(dims)}",
                                           (f"write e.g. {name} [{declared}]",)))
                continue
            chosen[i] = (name, info)
        if problems:
            raise HessError(problems)
        if not any(name != TIME for name, _ in chosen.values()):
            names = [v.name for v in variables.values() if not v.is_parameter]
            hints = [did_you_mean(h, names) for h in ignored]
            raise HessError(missing_column(
                spath, header_line, header, "",
                f"no column of the header names a variable of '{cell}'",
                f"name the columns after the cell's variables ({', '.join(names)}), with "
                "units in brackets, e.g. 'time [s],I [A],V [V]'",
                *(h for h in hints if h)))
        return [(i, name) for i, (name, _) in chosen.items()]

    table = read_table(
        spath, "fit data", choose, max_rows=MAX_ROWS, comments=True,
        empty_hint="expected a header row such as 'time [s],I [A],V [V]' followed by one row "
                   "per sample",
        header_hint="add a first line naming the columns after the cell's variables, e.g. "
                    "'time [s],I [A],V [V]'",
        too_many_hint="downsample the data: a few thousand samples identify a cell")
    if len(table) < 2:
        raise error(Span(spath, table.header_line, 1), "fewer than 2 samples after the header")
    time_index = next((i for i, (name, _) in chosen.items() if name == TIME), None)
    if time_index is not None:
        steps = not_increasing(table, time_index)
        if steps:
            raise HessError(steps)
    si = {name: table.values[i] * info.factor + info.offset for i, (name, info) in
          chosen.items()}
    time = si.pop(TIME, None)
    headers = {name: table.header[i] for i, (name, _) in chosen.items() if name != TIME}
    return FitData(spath, table.header_line, table.lines, time,
                   {k: np.asarray(v) for k, v in si.items()}, headers, tuple(ignored))
