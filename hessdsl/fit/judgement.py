"""Whether a fit is a model: refused when the data do not determine the parameters or a
value ran to its bound; noted when a fixed parameter limits it."""

from __future__ import annotations

import math

import numpy as np

from hessdsl.diagnostics import Diagnostic
from hessdsl.fit import lsq
from hessdsl.fit.law import CellLaw
from hessdsl.fit.residuals import residual_unit
from hessdsl.fit.writer import to_display, value_text
from hessdsl.model.evaluate import references

CONDITION_LIMIT = 1e7
"""Above this condition number of the column-scaled Jacobian the parameters are not
determined by the data (a relative error of 1e-7 in the data moves them by 100 %)."""
RELATIVE_ERROR_LIMIT = 0.2
"""A standard error above a fifth of the value: the data do not say what the parameter is
(V0 = 2.5 V ± 0.57 V is a trade-off with another parameter, not a measurement)."""
LIMITING = 0.8
"""A fixed parameter whose freeing would bring the RMS below this fraction is named."""
MAX_NOTES = 3


def refusals(fitted, sol: lsq.Solution, variables, lower, upper) -> list[Diagnostic]:
    """Why the result is not a model: the data do not determine it, or a value ran off."""
    out = []
    if not np.isfinite(sol.condition) or sol.condition > CONDITION_LIMIT:
        weak = [p for p, w in zip(fitted, sol.weak, strict=True) if w > 0.3] or list(fitted)
        why = (f"the scaled Jacobian has condition number {sol.condition:.3g} (above "
               f"{CONDITION_LIMIT:.0e})")
        if len(weak) == 1:
            out.append(Diagnostic(variables[weak[0]].span,
                                  f"the data do not determine {weak[0]}: {why}",
                                  ("the data barely change with it; fix it with --set, or add "
                                   "data it changes",)))
        else:
            out.append(Diagnostic(
                variables[weak[0]].span,
                f"the data do not determine {', '.join(weak)} together: {why}",
                ("their effects on the data are (nearly) the same; fix one with --set, or add "
                 "data that tells them apart (other rates, pulses and rests)",)))
    else:
        for j, p in enumerate(fitted):
            se, v = sol.stderr[j], sol.values[j]
            if not math.isfinite(se) or se > RELATIVE_ERROR_LIMIT * abs(v):
                unit = variables[p].unit
                out.append(Diagnostic(
                    variables[p].span,
                    f"the data do not determine {p}: {value_text(v, unit)} ± "
                    + (f"{to_display(se, unit) if unit else se:.2g} {unit}".strip()
                       if math.isfinite(se) else "?"),
                    ("fix it with --set, or add data it changes",)))
    for j in sol.at_bound:
        p = fitted[j]
        which, limit = ("min", lower[j]) if sol.values[j] - lower[j] <= upper[j] - \
            sol.values[j] else ("max", upper[j])
        out.append(Diagnostic(
            variables[p].span,
            f"{p} ran to its {which} {value_text(limit, variables[p].unit)}: the law cannot follow "
            "the data with a plausible value of it",
            ("check the data and the fixed parameters (see the notes)",)))
    return out


def limiting(flat, law: CellLaw, fitted, sol: lsq.Solution, residuals, env1) -> list[str]:
    """Fixed parameters with a literal value whose freeing would lower the RMS markedly
    (first order, the fitted ones re-optimised): the fit is limited by them."""
    fixed = [p for p in law.parameters if p not in fitted
             and flat.variables[p].value is not None
             and not references(flat.variables[p].value)
             and float(env1[p][0]) != 0.0]
    if not fixed:
        return []
    base = sol.values[None, :].repeat(len(fixed), axis=0)
    h = np.array([lsq.STEP * abs(float(env1[p][0])) for p in fixed])
    extra = {p: np.where(np.arange(len(fixed)) == i, float(env1[p][0]) + h[i],
                         float(env1[p][0])) for i, p in enumerate(fixed)}
    columns = ((residuals(base, extra) - sol.residuals[None, :]) / h[:, None]).T
    gain = lsq.freeing_gain(sol.jacobian, sol.residuals, columns)
    sse = float(sol.residuals @ sol.residuals)
    n = sol.residuals.size
    factor, unit = residual_unit(flat.variables[law.targets[0]].unit)
    rms = math.sqrt(sse / n)
    groups: list[tuple[float, list[str]]] = []  # parameters that act alike: one note
    for p, g in sorted(zip(fixed, gain, strict=True), key=lambda x: -x[1]):
        freed = math.sqrt(max(sse - g, 0.0) / n)
        if freed >= LIMITING * rms:
            break
        if groups and math.isclose(freed, groups[-1][0], rel_tol=0.01):
            groups[-1][1].append(p)
        else:
            groups.append((freed, [p]))
    out = []
    for freed, names in groups[:MAX_NOTES]:
        shown = ", ".join(f"{p} = {value_text(float(env1[p][0]), flat.variables[p].unit)}"
                          for p in names)
        which = "it" if len(names) == 1 else "one of them"
        out.append(f"the fixed {shown} limit{'s' if len(names) == 1 else ''} the fit: fitting "
                   f"{which} too would lower the RMS residual (data sets weighed alike) from "
                   f"{rms / factor:.3g} to about {freed / factor:.3g} {unit} (first order); "
                   "add it to --fit or give a better value")
    return out
