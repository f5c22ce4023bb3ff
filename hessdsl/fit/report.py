"""What `hess fit` prints: the data sets, the fitted values with their standard errors and
the conditioning, the residuals per data set (RMS, max and where), notes, the file."""

from __future__ import annotations

import math

from hessdsl.fit.cell import CellFit
from hessdsl.fit.residuals import residual_unit, table_text
from hessdsl.fit.writer import DIGITS, to_display


def _value(value: float, unit: str) -> str:
    return f"{value:.{DIGITS}g}" + (f" {unit}" if unit else "")


def report(fit: CellFit) -> str:
    law = fit.law
    lines = []
    if fit.like:
        lines.append(f"copied from {fit.like}: " + (", ".join(fit.copied) or "nothing"))
    for r in fit.sets + fit.checks:
        d = r.data
        cols = ", ".join(d.headers.values())
        span = (f", {d.time[-1] - d.time[0]:g} s" if d.time is not None else ", no time")
        lines.append(f"{d.path}: {len(d)} samples ({cols}){span}"
                     + (f"; not used: {', '.join(d.ignored)}" if d.ignored else "")
                     + (" (check only, not fitted)" if r in fit.checks else ""))
    lines += [f"{t.data.path}: {table_text(t)}; not fitted" for t in fit.tables]
    how = []
    if law is not None and law.integrated:
        how.append(f"{', '.join(law.integrated)} integrated by explicit Euler on the data's "
                   "time steps")
    if law is not None and law.held:
        how.append(f"{', '.join(law.held)} held at the start value (no time column)")
    if fit.fitted:
        lines.append(f"fit of {', '.join(fit.fitted)} to {', '.join(law.targets)} of "
                     f"{fit.base} (least squares, {fit.evaluations} evaluations"
                     + (f"; {'; '.join(how)}" if how else "") + "):")
        width = max(len(p) for p in fit.fitted)
        for p in fit.fitted:
            unit = fit.units[p]
            se = fit.stderr[p]
            se_text = (f"  ± {to_display(se, unit) if unit else se:.2g}"
                       + (f" {unit}" if unit else "") if math.isfinite(se) else "")
            lines.append(f"  {p:<{width}} = {_value(fit.display(p), unit)}{se_text}")
        lines.append(f"condition number of the scaled Jacobian: {fit.condition:.3g}")
    elif fit.checks:
        lines.append(f"the tables and settings of {fit.base}, nothing fitted; compared with "
                     "the --check data" + (f" ({'; '.join(how)})" if how else "") + ":")
    for r in fit.sets + fit.checks:
        for j, t in enumerate(r.targets):
            factor, unit = residual_unit(law.flat.variables[t].unit)
            lead = f"{'check ' if r in fit.checks else ''}{r.data.name}"
            lines.append(f"{lead}: {t} RMS {r.rms[j] / factor:.4g} {unit}, max "
                         f"{r.max_error[j] / factor:.4g} {unit} ({r.data.path}:{r.max_line[j]})"
                         + (f", energy {100 * r.energy_error:+.2f} %"
                            if r.energy_error is not None and j == 0 else ""))
    lines += [f"note: {n}" for n in fit.notes]
    if fit.unset:
        lines.append("note: still to set before the cell is used in a study: "
                     + ", ".join(fit.unset) + " (--set NAME=VALUE or --like CELL)")
    lines += [f"plot: {p}" for p in fit.plots]
    if fit.written:
        lines.append(f"wrote {fit.path}: model {fit.name} extends {fit.base}")
    return "\n".join(lines)
