"""`hess fit --plot DIR`: data and fitted model per data set, and the residual."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402 - after choosing the backend

from hessdsl.fit.law import CellLaw  # noqa: E402
from hessdsl.fit.residuals import DataFit, residual_unit  # noqa: E402
from hessdsl.fit.writer import to_display  # noqa: E402


def plot_data_fit(r: DataFit, law: CellLaw, path: Path) -> Path:
    """One PNG: each measured variable, data and model, over time (or sample), and below it
    the residual in thousandths of its unit."""
    d = r.data
    x = d.time if d.time is not None else range(len(d))
    fig, axes = plt.subplots(2 * len(r.targets), 1, figsize=(9, 3.2 * 2 * len(r.targets)),
                             sharex=True, squeeze=False)
    for j, t in enumerate(r.targets):
        unit = law.flat.variables[t].unit
        top, bottom = axes[2 * j, 0], axes[2 * j + 1, 0]
        top.plot(x, to_display(d.columns[t], unit), ".", ms=2, label=f"data ({d.name})")
        top.plot(x, to_display(r.model[j], unit), "-", lw=1, label=f"model {law.flat.name}")
        top.set_ylabel(f"{t} [{unit}]")
        top.legend(loc="best")
        factor, runit = residual_unit(unit)
        bottom.plot(x, (r.model[j] - d.columns[t]) / factor, "-", lw=0.8)
        bottom.axhline(0, color="grey", lw=0.5)
        bottom.set_ylabel(f"model - data [{runit}]")
        bottom.set_title(f"RMS {r.rms[j] / factor:.3g} {runit}, max {r.max_error[j] / factor:.3g}"
                         f" {runit}", fontsize=9)
    axes[-1, 0].set_xlabel("time [s]" if d.time is not None else "sample")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
