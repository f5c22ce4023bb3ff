"""The standard library's topologies side by side (examples/topologies.hess): the optimum of
every topology and cell pair on one WLTC 3b, and the time each one takes.

    python benchmarks/topologies.py            # every study of examples/topologies.hess
    python benchmarks/topologies.py Semi Active

The first run compiles each topology (SymPy and numba, cached on disk): its load time is
printed apart from the solve time."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import hessdsl
from hessdsl.diagnostics import HessError

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "topologies.hess"
STUDIES = ("Semi", "Mirror", "Active", "Passive", "Single", "Three", "Compare")


def main(names: list[str]) -> None:
    rows = []
    for name in names:
        t0 = time.perf_counter()
        try:
            study = hessdsl.load(EXAMPLE, study_name=name)
        except HessError as err:
            print(f"{name}: refused: {err.diagnostics[0].message}")
            continue
        load = time.perf_counter() - t0
        results = study.run()
        solve = results.timings["solve"]
        for pair in results.pairs():
            best = results.optimum(pair)
            cells = " + ".join(pair[:results.cells_in(pair)]) + "".join(
                f" {label}" for label in pair[results.cells_in(pair):])  # e.g. beta=0.01
            topology = results.points_of(pair)[0].topology.rsplit(".", 1)[-1]
            if best is None:
                rows.append((topology, cells, "-", "-", "no feasible design"))
                continue
            gamma = "-" if best.gamma is None else f"{best.gamma:.2f}"
            rows.append((topology, cells, gamma, f"{best.metrics['J_E_kWh']:.4f}",
                         f"{best.metrics['E_loss_dc_kWh']:.4f}"))
        print(f"{name}: {study.total_points} designs, load {load:.2f} s, solve {solve:.2f} s "
              f"({solve / max(study.total_points, 1) * 1e3:.2f} ms/design)")
    print()
    head = ("topology", "cells", "γ*", "J_E kWh", "E_loss_dc kWh")
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main(sys.argv[1:] or list(STUDIES))
