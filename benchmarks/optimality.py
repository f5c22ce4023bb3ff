"""How close is PMP to optimal? PMP against dynamic programming on one WLTC 3b.

    python benchmarks/optimality.py [--no-write] [--grid 201] [--fine-grid 401]

On benchmarks/optimality_wltc3b.hess (1 x WLTC 3b, the paper's three pairs, γ = 0:0.01:1):
a PMP λ = 0 run picks γ* of each pair; then at γ ∈ {γ* of the pair, 0.3, 0.7} it compares
J_E of PMP λ = 0, PMP charge-sustaining, DP free end and DP charge-sustaining, with the gap
PMP - DP in % of DP, and the run times (the 9 designs solved together by each method). The
charge-sustaining DP at γ* is repeated on a finer grid to show the interpolation error. Prints
a markdown table and writes it into docs/optimality.md (between the table markers).
"""

from __future__ import annotations

import argparse
import os
import re
import time
from pathlib import Path

import numpy as np

import hessdsl
from hessdsl.solve.designs import subset
from hessdsl.solve.dp import solve_dp
from hessdsl.solve.pmp import drive_for, simulate
from hessdsl.solve.sustaining import charge_sustaining

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "benchmarks" / "optimality_wltc3b.hess"
DOC = ROOT / "docs" / "optimality.md"
START, END = "<!-- optimality-table:start -->", "<!-- optimality-table:end -->"


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def pmp_times(study, chosen) -> dict[str, float]:
    """Seconds of the PMP inner problem on exactly the chosen designs (same batch as DP)."""
    first = study.batches()[0]
    batch, members = first.group, [(int(gi), int(d)) for gi, d in first.members]
    idx = np.array([members.index((p.group, p.index)) for p in chosen])
    part = subset(batch, idx)
    drive = drive_for(part, study.cycle.intervals, study.cycle.samples.distance_m)
    simulate(part, drive, "energy")  # the kernel is compiled (and cached) once
    t0, _ = timed(lambda: simulate(part, drive, "energy"))
    t1, _ = timed(lambda: charge_sustaining(part, drive, False))
    return {"energy": t0, "energy_cs": t1}


def gap(pmp: float, ref: float) -> float:
    return (pmp - ref) / ref * 100.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=201, help="DP grid points of the hp SoC")
    ap.add_argument("--fine-grid", type=int, default=401, help="grid of the convergence check")
    ap.add_argument("--no-write", action="store_true", help=f"do not update {DOC.name}")
    opts = ap.parse_args()

    t_load, study = timed(lambda: hessdsl.load(STUDY))
    t_sweep, sweep = timed(lambda: study.run("energy"))
    _, sweep_cs = timed(lambda: study.run("energy_cs"))
    by_key = {(p.pair, p.gamma): p for p in sweep.points}
    cs_key = {(p.pair, p.gamma): p for p in sweep_cs.points}
    chosen, star = [], {}
    for pair in sweep.pairs():
        best = sweep.optimum(pair)
        star[pair] = best.gamma
        for g in (best.gamma, 0.3, 0.7):
            p = by_key[(pair, g)]
            if p not in chosen:
                chosen.append(p)
    designs = [(p.group, p.index) for p in chosen]
    t_pmp = pmp_times(study, chosen)
    t_dp0, dp0 = timed(lambda: solve_dp(study, objective="energy", grid=opts.grid,
                                        designs=designs))
    t_dpc, dpc = timed(lambda: solve_dp(study, objective="energy_cs", grid=opts.grid,
                                        designs=designs))
    fine_designs = [(p.group, p.index) for p in chosen if p.gamma == star[p.pair]]
    t_fine, fine = timed(lambda: solve_dp(study, objective="energy_cs", grid=opts.fine_grid,
                                          designs=fine_designs))
    dp0_key = {(p.pair, p.gamma): p for p in dp0.points}
    dpc_key = {(p.pair, p.gamma): p for p in dpc.points}
    fine_key = {(p.pair, p.gamma): p for p in fine.points}

    c = study.cycle.info()
    lines = [
        f"One {c['name']} ({c['distance_km']:.1f} km, {c['steps']} steps of 1 s), he pack "
        f"{chosen[0].pair[0]}; J_E in kWh; gap = (J_PMP - J_DP) / J_DP (> 0: DP is better); "
        f"DP grid {opts.grid} points of the hp SoC. ΔSoC_hp at the end of the "
        "charge-sustaining runs (tolerance 1e-4).",
        "",
        "| hp cell | γ | PMP λ=0 | DP free end | gap % | PMP CS | DP CS | gap % "
        "| ΔSoC_hp PMP CS | ΔSoC_hp DP CS |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    worst_cs = worst_free = -np.inf
    for p in chosen:
        k = (p.pair, p.gamma)
        a, b, cc, d = by_key[k], dp0_key[k], cs_key[k], dpc_key[k]
        if not all(x.feasible for x in (a, b, cc, d)):
            lines.append(f"| {p.pair[1]} | {p.gamma:g} | infeasible: "
                         f"{next(x.reason for x in (a, b, cc, d) if not x.feasible)} |")
            continue
        j0, j1 = a.metrics["J_E_kWh"], b.metrics["J_E_kWh"]
        j2, j3 = cc.metrics["J_E_kWh"], d.metrics["J_E_kWh"]
        worst_free, worst_cs = max(worst_free, abs(gap(j0, j1))), max(worst_cs, abs(gap(j2, j3)))
        mark = " (γ*)" if p.gamma == star[p.pair] else ""
        lines.append(f"| {p.pair[1]} | {p.gamma:g}{mark} | {j0:.5f} | {j1:.5f} | "
                     f"{gap(j0, j1):+.4f} | {j2:.5f} | {j3:.5f} | {gap(j2, j3):+.4f} | "
                     f"{cc.metrics['dSoC_hp']:+.1e} | {d.metrics['dSoC_hp']:+.1e} |")
    lines += [
        "",
        f"Grid convergence, charge-sustaining DP at γ*: {opts.grid} against {opts.fine_grid} "
        "points (interpolation error = DP cost-to-go at the start - realised J_E).",
        "",
        f"| hp cell | γ* | DP CS {opts.grid} | DP CS {opts.fine_grid} | change % "
        f"| interp. error {opts.grid} (Wh) | interp. error {opts.fine_grid} (Wh) |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in chosen:
        k = (p.pair, p.gamma)
        if k not in fine_key or not fine_key[k].feasible:
            continue
        cp, fp = dpc_key[k], fine_key[k]
        jc, jf = cp.metrics["J_E_kWh"], fp.metrics["J_E_kWh"]
        ec = (cp.extra["dp_value_kWh"] - jc) * 1e3
        ef = (fp.extra["dp_value_kWh"] - jf) * 1e3
        lines.append(f"| {p.pair[1]} | {p.gamma:g} | {jc:.5f} | {jf:.5f} | "
                     f"{gap(jf, jc):+.4f} | {ec:+.2f} | {ef:+.2f} |")
    n = len(chosen)
    lines += [
        "",
        f"Run times for the {n} designs solved together (one batch, same process, "
        f"{c['steps']} steps):",
        "",
        "| method | objective | s | s per design |",
        "|---|---|---|---|",
        f"| PMP (compiled kernel) | energy, λ = 0 | {t_pmp['energy']:.3f} | "
        f"{t_pmp['energy'] / n:.4f} |",
        f"| PMP (compiled kernel) | energy_cs, shooting on λ | {t_pmp['energy_cs']:.3f} | "
        f"{t_pmp['energy_cs'] / n:.4f} |",
        f"| DP, grid {opts.grid} | energy, free end | {t_dp0:.1f} | {t_dp0 / n:.2f} |",
        f"| DP, grid {opts.grid} | energy_cs | {t_dpc:.1f} | {t_dpc / n:.2f} |",
        f"| DP, grid {opts.fine_grid} | energy_cs ({len(fine_designs)} designs) | {t_fine:.1f} | "
        f"{t_fine / max(len(fine_designs), 1):.2f} |",
        "",
        f"Largest |gap|: free end {worst_free:.4f} %, charge-sustaining {worst_cs:.4f} % "
        "(expected: charge-sustaining PMP within 0.5 % of charge-sustaining DP).",
    ]
    table = "\n".join(lines)
    print(f"load {t_load:.2f} s, PMP sweep of {study.total_points} designs {t_sweep:.2f} s\n")
    print(table)
    if not opts.no_write:
        text = DOC.read_text(encoding="utf-8")
        if START not in text or END not in text:
            raise SystemExit(f"{DOC} has no table markers {START} ... {END}")
        text = re.sub(re.escape(START) + r".*?" + re.escape(END),
                      lambda _: f"{START}\n{table}\n{END}", text, flags=re.S)
        DOC.write_text(text, encoding="utf-8")
        print(f"\nwrote the table into {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
