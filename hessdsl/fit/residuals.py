"""The fitted model against each data set: residuals per target (RMS, the worst sample
and its line) and the energy error, and the texts that report them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hessdsl.diagnostics import Span
from hessdsl.fit.data import FitData
from hessdsl.fit.law import CellLaw
from hessdsl.fit.table import PointTable
from hessdsl.lang.printer import expr as print_expr
from hessdsl.model import units


@dataclass
class DataFit:
    """The fitted model on one data set: per target the model, residual RMS, max and where,
    and the energy error when the data has a time, a voltage and a current."""

    data: FitData
    targets: tuple[str, ...]
    model: np.ndarray  # (targets, n), SI
    rms: list[float]
    max_error: list[float]
    max_line: list[int]
    energy_error: float | None  # relative, model vs data


def energy_error(data: FitData, law: CellLaw, model: np.ndarray) -> float | None:
    """(model - data)/data of the energy ∫ v·i dt, for a measured voltage and a current
    column (found by their dimensions, not names); None without a time."""
    if data.time is None:
        return None
    volt = units.unit("V", Span("V")).dims
    amp = units.unit("A", Span("A")).dims
    v_at = [j for j, t in enumerate(law.targets) if law.flat.variables[t].dims == volt]
    currents = [c for c in data.columns if law.flat.variables[c].dims == amp]
    if not v_at or len(currents) != 1:
        return None
    dt = np.diff(data.time)
    i = data.columns[currents[0]][:-1]
    measured = float(np.sum(data.columns[law.targets[v_at[0]]][:-1] * i * dt))
    simulated = float(np.sum(model[v_at[0], :-1] * i * dt))
    return (simulated - measured) / abs(measured) if measured else None


def data_fit(d: FitData, law: CellLaw, model: np.ndarray) -> DataFit:
    r = model - np.stack([d.columns[t] for t in law.targets])
    rms = [float(np.sqrt(np.mean(x**2))) for x in r]
    worst = [int(np.argmax(np.abs(x))) for x in r]
    return DataFit(d, law.targets, model, rms, [float(abs(x[i])) for x, i in zip(r, worst,
                                                                                 strict=True)],
                   [int(d.lines[i]) for i in worst], energy_error(d, law, model))


def residual_unit(unit: str) -> tuple[float, str]:
    """(factor, text) residuals are shown in: a thousandth of a plain unit (mV for V)."""
    if unit and unit.isalpha():
        return 1e-3 * units.unit(unit, Span(unit)).factor, f"m{unit}"
    return (units.unit(unit, Span(unit)).factor if unit else 1.0), unit


def residual_text(r: DataFit, law: CellLaw) -> str:
    parts = []
    for j, t in enumerate(r.targets):
        factor, unit = residual_unit(law.flat.variables[t].unit)
        parts.append(f"{t} RMS {r.rms[j] / factor:.3g} {unit}, max {r.max_error[j] / factor:.3g}"
                     f" {unit}")
    if r.energy_error is not None:
        parts.append(f"energy {100 * r.energy_error:+.2f} %")
    return ", ".join(parts)


def table_text(t: PointTable) -> str:
    """How a table was made from points, and how closely it follows them."""
    factor, unit = residual_unit(t.unit)
    axes = " × ".join(f"{a} = {print_expr(m.value)}" for a, m in zip(t.call.axes, t.modifiers,
                                                                      strict=False))
    single = [a for a, g in zip(t.call.arguments, t.grid, strict=True) if len(g) == 1]
    return (f"{t.call.values} from {t.points} points of {t.data.name} on {axes}, "
            f"{' × '.join(str(len(g)) for g in t.grid)} values (RMS {t.rms / factor:.3g} "
            f"{unit}, max {t.max_error / factor:.3g} {unit} off the points)"
            + "".join(f"; one {a} only: the table is the same at every {a}" for a in single))
