"""The standard library's topologies checked against independent computations, on the
studies of examples/topologies.hess (one WLTC 3b, the paper's three cell pairs, γ 0:0.05:1):

- the energy balance of every feasible point (electrochemical energy = demand at the bus +
  losses in the stores and converters; J_E = the stores' electrochemical energy): the worst
  residual per topology, which must stay below 1e-6;
- for every topology with one control, the minimiser against a per-step brute force (a grid
  of 4001 points over the admissible interval on the first 200 steps of 3 designs per pair):
  the worst excess of the kernel's rate over the grid's least rate.

    python benchmarks/topology_checks.py            # every topology study
    python benchmarks/topology_checks.py Passive

The first run compiles each topology (cached on disk afterwards)."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import hessdsl
from hessdsl.solve.verify import balance_residual, brute_force_excess

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "topologies.hess"
STUDIES = ("Semi", "Mirror", "Active", "Passive", "Single")
BALANCE_TOLERANCE = 1e-6


def main(names: list[str]) -> int:
    failed = 0
    print(f"{'topology':<16} {'designs':>7} {'feasible':>8} {'worst balance':>13} "
          f"{'brute-force excess':>18} {'steps':>6} {'load s':>7} {'solve s':>7}")
    for name in names:
        t0 = time.perf_counter()
        study = hessdsl.load(EXAMPLE, study_name=name)
        load = time.perf_counter() - t0
        results = study.run()
        feasible = [p for p in results.points if p.feasible]
        worst = max((balance_residual(p) for p in feasible), default=float("nan"))
        failed += not worst <= BALANCE_TOLERANCE
        excess, steps = ("-", "-")
        if study.batches()[0].group.contract.controls:
            value, steps = brute_force_excess(study, steps=200)
            excess = f"{value:.2e}"
            failed += value > BALANCE_TOLERANCE
        topology = results.points[0].topology.rsplit(".", 1)[-1]
        print(f"{topology:<16} {len(results.points):>7} {len(feasible):>8} {worst:>13.2e} "
              f"{excess:>18} {steps:>6} {load:>7.2f} {results.timings['solve']:>7.2f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or list(STUDIES)))
