"""PMP charge-sustaining against the DP reference on every one-control topology of the
standard library (examples/topologies.hess: one WLTC 3b, the paper's three cell pairs): the
gap of J_E, which must stay within 0.5 %, and both ΔSoC of the sustained store.

    python benchmarks/topology_dp.py                  # γ = 0.5
    python benchmarks/topology_dp.py --gamma 0.3 0.7  # other designs
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import hessdsl
from hessdsl.solve.dp import solve_dp

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "topologies.hess"
STUDIES = ("Semi", "Mirror", "Active")  # the topologies with one control
GAP = 0.5  # %


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gamma", type=float, nargs="+", default=[0.5])
    ap.add_argument("studies", nargs="*", default=list(STUDIES))
    args = ap.parse_args()
    worst = 0.0
    print(f"{'topology':<16} {'hp cell':<16} {'γ':>5} {'PMP CS kWh':>11} {'DP CS kWh':>11} "
          f"{'gap %':>8} {'ΔSoC PMP':>9} {'ΔSoC DP':>9} {'PMP s':>6} {'DP s':>6}")
    for name in args.studies:
        study = hessdsl.load(EXAMPLE, study_name=name, gamma=args.gamma)
        t0 = time.perf_counter()
        pmp = study.run("energy_cs")
        t_pmp = time.perf_counter() - t0
        t0 = time.perf_counter()
        dp = solve_dp(study, None, "energy_cs")
        t_dp = time.perf_counter() - t0
        group = study.compiled.groups[0]
        held = group.contract.sustained(group.params)[0].name  # the store energy_cs holds
        for p, q in zip(pmp.points, dp.points, strict=True):
            topology = p.topology.rsplit(".", 1)[-1]
            if not (p.feasible and q.feasible):
                print(f"{topology:<16} {p.cells[1]:<16} {p.gamma:>5.2f} infeasible: "
                      f"{p.reason or q.reason}")
                continue
            a, b = p.metrics["J_E_kWh"], q.metrics["J_E_kWh"]
            gap = (a - b) / b * 100.0
            worst = max(worst, abs(gap))
            print(f"{topology:<16} {p.cells[1]:<16} {p.gamma:>5.2f} {a:>11.5f} {b:>11.5f} "
                  f"{gap:>+8.4f} {p.metrics[f'dSoC_{held}']:>9.1e} "
                  f"{q.metrics[f'dSoC_{held}']:>9.1e} {t_pmp:>6.2f} {t_dp:>6.1f}")
    print(f"worst |gap| {worst:.4f} % (limit {GAP} %)")
    return 0 if worst <= GAP else 1


if __name__ == "__main__":
    sys.exit(main())
