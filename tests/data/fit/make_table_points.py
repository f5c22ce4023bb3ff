"""Datasheet points at several temperatures for `hess fit --table` (docs/fit.md), from PyBaMM.

An HPPC test of the LG M50 21700 (PyBaMM's DFN with ``Chen2020``, 5 Ah, isothermal at the
ambient temperature) at 0, 25 and 45 degC: from full charge, ten times a 1 h rest, a 1C
discharge pulse of 10 s, a 10 min rest and a C/2 discharge of 10 % of the capacity. The
points are what a datasheet's OCV and DCIR tables give:

* ``Voc``: the voltage at the end of each 1 h rest;
* ``R``: the 10 s DC internal resistance, (V at the end of the rest - V at the end of the
  pulse) / pulse current;
* ``SoC``: 1 - discharged charge / 5 A*h at the pulse.

Also constant 1C discharges at 0, 10 and 45 degC from full charge (``time, I, It, V, T``),
which tests/test_fit_table_cell.py compares the written cell with (10 degC lies between the
tables' temperatures). PyBaMM is the ``fitdata`` extra only; the CSVs are shipped. Run from
the repository root: ``python tests/data/fit/make_table_points.py`` (about 20 s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybamm

OUT = Path(__file__).resolve().parent
CAPACITY_AH = 5.0
PULSES = 10
HPPC_DEGC = (0, 25, 45)
DISCHARGE_DEGC = (0, 10, 45)


def _solve(celsius: float, steps: list[str], period_s: float):
    values = pybamm.ParameterValues("Chen2020")
    values.update({"Ambient temperature [K]": 273.15 + celsius,
                   "Initial temperature [K]": 273.15 + celsius})
    experiment = pybamm.Experiment(steps, period=f"{period_s:g} seconds",
                                   termination="2.5 V")
    sim = pybamm.Simulation(pybamm.lithium_ion.DFN(), parameter_values=values,
                            experiment=experiment)
    return sim.solve()


def hppc_points(celsius: float) -> list[tuple[float, float, float]]:
    """(SoC, Voc [V], R [Ohm]) at each pulse."""
    steps = ["Rest for 1 hour", "Discharge at 1C for 10 seconds", "Rest for 10 minutes",
             "Discharge at C/2 for 12 minutes"] * PULSES
    sol = _solve(celsius, steps, 10.0)
    out = []
    for k in range(PULSES):
        rest, pulse = sol.cycles[4 * k], sol.cycles[4 * k + 1]
        if pulse is None:  # the cut-off voltage ended the test
            break
        v_rest = rest["Voltage [V]"].entries[-1]
        v_pulse = pulse["Voltage [V]"].entries[-1]
        current = pulse["Current [A]"].entries[-1]
        charge = rest["Discharge capacity [A.h]"].entries[-1]
        out.append((1 - charge / CAPACITY_AH, v_rest, (v_rest - v_pulse) / current))
    return out


def write_points() -> None:
    path = OUT / "lgm50_hppc_points.csv"
    with path.open("w") as fh:
        fh.write(f"# PyBaMM {pybamm.__version__} DFN: Chen2020 (LG M50), HPPC at 0, 25, 45 degC "
                 "(tests/data/fit/make_table_points.py): rest voltage after 1 h and 10 s "
                 "DCIR of a 1C pulse\n")
        fh.write("SoC,T [degC],Voc [V],R [mOhm]\n")
        for celsius in HPPC_DEGC:
            for soc, voc, r in hppc_points(celsius):
                fh.write(f"{soc:.6f},{celsius},{voc:.6f},{1e3 * r:.5f}\n")
    print(f"{path.name}: {path.stat().st_size / 1e3:.1f} kB")


def write_discharge(celsius: float) -> None:
    sol = _solve(celsius, ["Discharge at 1C until 2.5 V"], 30.0)
    t = sol["Time [s]"].entries
    path = OUT / f"lgm50_1C_{celsius}degC.csv"
    with path.open("w") as fh:
        fh.write(f"# PyBaMM {pybamm.__version__} DFN: Chen2020 (LG M50), 1C discharge at "
                 f"{celsius} degC, isothermal (tests/data/fit/make_table_points.py)\n")
        fh.write("time [s],I [A],It [A*h],V [V],T [K]\n")
        for k in np.r_[0, 1 + np.flatnonzero(np.diff(t) > 1e-9)]:
            fh.write(f"{t[k]:.6g},{sol['Current [A]'].entries[k]:.5g},"
                     f"{sol['Discharge capacity [A.h]'].entries[k]:.6g},"
                     f"{sol['Voltage [V]'].entries[k]:.5f},"
                     f"{sol['Volume-averaged cell temperature [K]'].entries[k]:.5g}\n")
    print(f"{path.name}: {path.stat().st_size / 1e3:.1f} kB, {t[-1] / 60:.0f} min")


if __name__ == "__main__":
    write_points()
    for c in DISCHARGE_DEGC:
        write_discharge(c)
