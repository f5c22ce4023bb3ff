"""A sweep over several drive cycles in one study against one study per cycle, run one after
the other in the same process (the naive way to compare cycles).

    python benchmarks/cycles.py [--gamma-step 0.02] [--repeat 3] [--cold]

The study is examples/several_cycles.hess: the paper's three chemistry pairs on UDDS x8,
HWFET x6, US06 x8 and WLTC 3b x4. The naive baseline writes the same study once per cycle
(the cycle fixed instead of swept) and loads and runs each. Both read compiled code from the
disk cache after a warm-up, so the comparison is of the sweep itself; the results must agree
exactly.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import time
from pathlib import Path

import numpy as np

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "examples" / "several_cycles.hess"


def single_cycle_studies(text: str, folder: Path) -> dict[str, Path]:
    """The study once per item of its cycle sweep, that cycle declared instead of swept."""
    items = re.search(r"sweep cycle in \{(.*?)\};", text, re.S).group(1)
    out = {}
    for item in re.findall(r"Cycles\.\w+(?:\([^)]*\))?", items):
        name, _, mods = item.partition("(")
        label = "cycle=" + name.split(".")[1] + (f"({mods[:-1].replace(' ', '')})" if mods
                                                  else "")
        one = re.sub(r"  sweep cycle in \{.*?\};\n", "", text, flags=re.S)
        one = one.replace("replaceable Cycles.Cycle cycle",
                          f"{name} cycle{'(' + mods if mods else ''}")
        path = folder / f"{len(out)}.hess"
        path.write_text(one, encoding="utf-8")
        out[label] = path
    return out


def cold_loads(singles_text: str) -> tuple[float, float]:
    """Load times of the swept study and of all per-cycle studies, each on an empty cache."""
    import os

    import hessdsl

    out, before = [], os.environ.get("HESS_CACHE_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        singles = single_cycle_studies(singles_text, Path(tmp))
        for paths in ([STUDY], list(singles.values())):
            with tempfile.TemporaryDirectory() as cache:
                os.environ["HESS_CACHE_DIR"] = cache
                t = time.perf_counter()
                for path in paths:
                    hessdsl.load(path, gamma=[0.5])
                out.append(time.perf_counter() - t)
    if before is None:
        os.environ.pop("HESS_CACHE_DIR")
    else:
        os.environ["HESS_CACHE_DIR"] = before
    return out[0], out[1]


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gamma-step", type=float, default=0.02)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each way (best is kept)")
    ap.add_argument("--cold", action="store_true",
                    help="also time both ways' loading on an empty code cache (about a minute)")
    opts = ap.parse_args()

    import hessdsl

    gamma = [round(x, 10) for x in np.arange(0, 1 + 1e-9, opts.gamma_step)]
    with tempfile.TemporaryDirectory() as tmp:
        singles = single_cycle_studies(STUDY.read_text(encoding="utf-8"), Path(tmp))
        # warm-up: compiled code and kernels in the disk cache for both ways
        hessdsl.load(STUDY, gamma=[0.5]).run()
        for path in singles.values():
            hessdsl.load(path, gamma=[0.5]).run()

        best = {k: np.inf for k in ("load", "run", "naive_load", "naive_run")}
        for _ in range(opts.repeat):  # alternating, the best of each (other jobs share cores)
            t, study = timed(lambda: hessdsl.load(STUDY, gamma=gamma))
            best["load"] = min(best["load"], t)
            t, swept = timed(study.run)
            best["run"] = min(best["run"], t)
            naive_load = naive_run = 0.0
            alone = {}
            for label, path in singles.items():
                t, one = timed(lambda p=path: hessdsl.load(p, gamma=gamma))
                naive_load += t
                t, alone[label] = timed(one.run)
                naive_run += t
            best["naive_load"] = min(best["naive_load"], naive_load)
            best["naive_run"] = min(best["naive_run"], naive_run)
        t_load, t_run = best["load"], best["run"]
        naive_load, naive_run = best["naive_load"], best["naive_run"]

    if opts.cold:
        cold_sweep, cold_naive = cold_loads(singles_text=STUDY.read_text(encoding="utf-8"))
    same = all(
        next(q for q in swept.points if q.pair == (*p.pair, label) and q.gamma == p.gamma)
        .metrics == p.metrics for label, res in alone.items() for p in res.points)
    cycles = ", ".join(f"{c.name} x{c.repeat} ({c.intervals.n} steps)" for c in study.cycles)
    print(f"{study.name}: {study.total_points} designs over {len(study.cycles)} cycles: "
          f"{cycles}")
    print(f"{'':28} {'load s':>8} {'solve s':>8} {'total s':>8}")
    print(f"{'one study, cycles swept':28} {t_load:8.2f} {t_run:8.2f} {t_load + t_run:8.2f}")
    print(f"{'a study per cycle (naive)':28} {naive_load:8.2f} {naive_run:8.2f} "
          f"{naive_load + naive_run:8.2f}")
    print(f"ratio naive / swept: load {naive_load / t_load:.2f}x, solve "
          f"{naive_run / t_run:.2f}x, total {(naive_load + naive_run) / (t_load + t_run):.2f}x")
    print(f"results identical to the per-cycle studies: {same}")
    if opts.cold:
        print(f"cold cache (SymPy compilation, a fresh HESS_CACHE_DIR): one study "
              f"{cold_sweep:.1f} s, a study per cycle {cold_naive:.1f} s "
              f"({cold_naive / cold_sweep:.1f}x)")


if __name__ == "__main__":
    main()
