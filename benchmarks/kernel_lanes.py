"""The generated kernel with the design loop innermost (hessdsl.compile.kernel_lanes: what a
sweep runs, hessdsl.solve.lanes) against the scalar kernel, in one process.

    python benchmarks/kernel_lanes.py [--study FILE] [--general] [--repeat 5] [--remarks]

The product's path: the interior minimiser's steps vectorised, the general minimiser called
lane by lane for the steps whose interior minimum is not inside every limit. ``--general``
rewrites the kernel without the interior
minimiser instead (every step's admissible interval and general minimiser as selects: a probe
of that shape, not what a run does). Each figure is the best of ``--repeat`` runs on one
thread and on every core, on the designs whose sizing holds (those a run solves, before
designs with the inputs of another are left out); it says whether the totals, states and
failures are identical to the bit. ``--remarks`` prints LLVM's loop vectoriser's remarks
while the kernel compiles (on an empty cache folder: a kernel numba's cache has is not
compiled again).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "models" / "paper_study.hess"))
    ap.add_argument("--general", action="store_true")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--remarks", action="store_true", help="print LLVM's vectoriser remarks")
    opts = ap.parse_args()
    if opts.remarks:
        import llvmlite.binding as llvm
        for kind in ("", "-missed", "-analysis"):
            llvm.set_option("", f"--pass-remarks{kind}=loop-vectorize")
    sys.path.insert(0, str(Path(__file__).parent))
    from kernel import general_sources  # benchmarks/kernel.py

    import hessdsl
    from hessdsl.solve import lanes
    from hessdsl.solve.kernel import Generated, run_kernel
    from hessdsl.solve.pmp import design_constraint_failures, kernel_arrays, objective_kernel

    os.environ.pop("HESS_NO_LANES", None)
    if not lanes.usable():
        sys.exit("the vectorised kernel needs an x86-64-v3 processor")
    study = hessdsl.load(opts.study)
    batch = next(iter(study.batches()))
    group, module = objective_kernel(batch.group, "energy")
    if opts.general:
        module = Generated(general_sources(group, "energy"))
    base = kernel_arrays(group, module, study.drive(group, batch.cycle))
    sized = np.flatnonzero([r is None for r in design_constraint_failures(group)])

    def fresh() -> dict:
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in base.items()}

    t = time.perf_counter()
    vectorised = lanes.lanes_kernel(module, fresh(), build=True)
    if vectorised is None:
        sys.exit("the rewrite does not take this kernel (a loop in its step)")
    print(f"vectorised kernel rewritten and built in {time.perf_counter() - t:.1f} s "
          f"(tiles of {lanes.WIDTH}; its library cached: a second run finds it)")

    def scalar(workers: int) -> tuple[float, dict]:
        a = fresh()
        t = time.perf_counter()
        run_kernel(module, a, a["PAR"].shape[0], workers, np.isin(np.arange(group.n), sized))
        return time.perf_counter() - t, a

    def product(workers: int) -> tuple[float, dict]:
        a = fresh()
        t = time.perf_counter()
        run_kernel(module, a, a["PAR"].shape[0], workers, np.isin(np.arange(group.n), sized))
        return time.perf_counter() - t, a

    def off(fn, *args):
        os.environ["HESS_NO_LANES"] = "1"
        try:
            return fn(*args)
        finally:
            del os.environ["HESS_NO_LANES"]

    off(scalar, 1), product(1)
    cells = len(sized) * base["DT"].shape[0]
    print(f"{len(sized)} designs whose sizing holds x {base['DT'].shape[0]} steps"
          f"{' (general minimiser)' if opts.general else ''}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for workers in sorted({1, os.cpu_count() or 1}):
        ts, a0 = min((off(scalar, workers) for _ in range(opts.repeat)), key=lambda r: r[0])
        tl, a1 = min((product(workers) for _ in range(opts.repeat)), key=lambda r: r[0])
        same = all(np.array_equal(a0[k].view(np.uint64), a1[k].view(np.uint64))
                   for k in ("TOT", "S", "FAIL"))
        print(f"{workers} thread{'s' if workers > 1 else ' '}: scalar {ts * 1e3:7.1f} ms "
              f"({ts / cells * 1e9:5.1f} ns per step and design), vectorised {tl * 1e3:7.1f} ms "
              f"({tl / cells * 1e9:5.1f} ns), {ts / tl:.2f}x; totals, states and failures "
              f"{'identical to the bit' if same else 'DIFFER'}")


if __name__ == "__main__":
    main()
