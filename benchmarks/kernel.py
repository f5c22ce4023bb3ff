"""The compiled kernel alone on a study (default the paper study: 303 designs x 9000 steps):
its time in ms and in ns per step and design, on one thread and on every core, next to the
time of the vehicle's demand over the cycle (computed before the kernel runs, best of --repeat).

    python benchmarks/kernel.py [--study FILE] [--objective energy] [--repeat 5]

Each figure is the best of ``--repeat`` runs in this process, after a first run that loads
(or compiles) the kernel; on a shared machine say how loaded it was.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import hessdsl
from hessdsl.compile.kernel_source import kernel_source
from hessdsl.solve.kernel import load_kernel, run_kernel
from hessdsl.solve.pmp import kernel_arrays

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "models" / "paper_study.hess"))
    ap.add_argument("--objective", default="energy")
    ap.add_argument("--repeat", type=int, default=5)
    opts = ap.parse_args()
    study = hessdsl.load(opts.study)
    batches = []
    for b in study.batches():
        drive = study.drive(b.group, b.cycle)  # loads (or compiles) the vehicle's loop
        module = load_kernel(kernel_source(b.group.split, b.group.contract,
                                           b.group.objectives[opts.objective]))
        batches.append((b.group, drive, module))

    def demand() -> float:
        t = time.perf_counter()
        for b in study.batches():
            study.drive(b.group, b.cycle)
        return time.perf_counter() - t

    vehicle = min(demand() for _ in range(opts.repeat))
    cells = sum(g.n * len(d.dt) for g, d, _ in batches)

    def run(workers: int) -> tuple[float, float]:
        """Seconds in the kernel (its arrays made beforehand) over every batch: wall clock
        and CPU time of the process (on a loaded machine the CPU time of one thread is the
        fairer figure)."""
        wall = cpu = 0.0
        for group, drive, module in batches:
            arrays = kernel_arrays(group, module, drive)
            t, c = time.perf_counter(), time.process_time()
            run_kernel(module, arrays, group.n, workers)
            wall += time.perf_counter() - t
            cpu += time.process_time() - c
        return wall, cpu

    run(1)  # load the compiled code
    designs = sum(g.n for g, _, _ in batches)
    print(f"{designs} designs x {cells // designs} steps, objective {opts.objective}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"vehicle demand (compiled loop): {vehicle * 1e3:8.1f} ms")
    for workers in sorted({1, os.cpu_count() or 1}):
        t, cpu = min(run(workers) for _ in range(opts.repeat))
        print(f"kernel, {workers} thread{'s' if workers > 1 else ' '}: {t * 1e3:8.1f} ms "
              f"{t / cells * 1e9:7.1f} ns per step and design (CPU {cpu * 1e3:.1f} ms, "
              f"{cpu / cells * 1e9:.1f} ns)")


if __name__ == "__main__":
    main()
