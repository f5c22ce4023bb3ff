"""In-process vs a local Dask cluster on a 10 000-design sweep: wall time and peak memory.

    python benchmarks/executors.py [--designs 10000] [--workers 2] [--repeat 5] [--chunk N]

The paper study's three chemistry pairs with a γ grid of ceil(designs / 3) points on its full
cycle (5 x WLTC 3b, 9000 steps; --repeat shortens it). Each mode runs in a fresh child process
so that each peak (getrusage's ru_maxrss) is its own: the client's, and for Dask every worker's
as reported by the worker itself (client.run). Both runs' JSON (without timings) are compared.
Needs the optional extra: pip install -e '.[dask]'.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "models" / "paper_study.hess"
MB = 2**20


def child(mode: str, designs: int, workers: int, repeat: int | None, chunk: int | None,
          out: str) -> None:
    import hessdsl
    from hessdsl.solve.executors import DaskExecutor, peak_rss_bytes
    from hessdsl.solve.study import load

    gamma = list(np.linspace(0.0, 1.0, -(-designs // 3)))
    overrides = {"cycle.repeat": [float(repeat)]} if repeat else None
    t = time.perf_counter()
    study = load(STUDY, gamma=gamma, overrides=overrides)
    row = {"mode": mode, "designs": study.total_points, "steps": study.cycle.intervals.n,
           "load_s": time.perf_counter() - t, "client_before_MB": peak_rss_bytes() / MB}
    if mode == "local":
        t = time.perf_counter()
        results = study.run()
        row["run_s"] = time.perf_counter() - t
    else:
        t = time.perf_counter()
        with DaskExecutor(n_workers=workers, chunk=chunk) as ex:
            row["start_s"] = time.perf_counter() - t
            before = ex.worker_peak_memory()
            t = time.perf_counter()
            results = study.run(executor=ex)
            row["run_s"] = time.perf_counter() - t
            row["tasks"] = ex.tasks
            after = ex.worker_peak_memory()
        row["workers_before_MB"] = [before[w] / MB for w in sorted(before)]
        row["workers_MB"] = [after[w] / MB for w in sorted(after)]
    row["client_MB"] = peak_rss_bytes() / MB
    row["feasible"] = sum(p.feasible for p in results.points)
    doc = results.to_json(hessdsl.__version__)
    doc.pop("timing_s")
    Path(out).write_text(json.dumps({"row": row, "results": doc}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--designs", type=int, default=10_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, help="cycle repeats (the study's 5 by default)")
    ap.add_argument("--chunk", type=int, help="designs per Dask task (default: the "
                                              "executor's, see docs/executors.md)")
    ap.add_argument("--child", choices=("local", "dask"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.designs, args.workers, args.repeat, args.chunk, args.out)
        return
    rows, docs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("local", "dask"):
            out = Path(tmp) / f"{mode}.json"
            cmd = [sys.executable, __file__, "--child", mode, "--designs", str(args.designs),
                   "--workers", str(args.workers), "--out", str(out)]
            if args.repeat:
                cmd += ["--repeat", str(args.repeat)]
            if args.chunk:
                cmd += ["--chunk", str(args.chunk)]
            subprocess.run(cmd, check=True)
            data = json.loads(out.read_text())
            rows[mode], docs[mode] = data["row"], data["results"]
    local, dask = rows["local"], rows["dask"]
    cycle = docs["local"]["cycle"]
    print(f"{local['designs']} designs (3 pairs x {local['designs'] // 3} gamma) x "
          f"{local['steps']} steps: {cycle['name']} x{cycle['repeat']}"
          + ("" if not args.repeat else f" (shortened with --repeat {args.repeat})"))
    print(f"{'executor':<30}{'wall s':>9}{'client peak MB':>16}{'worker peak MB':>22}")
    print(f"{'in process':<30}{local['run_s']:>9.1f}{local['client_MB']:>16.0f}{'-':>22}")
    label = f"dask, {args.workers} workers, {dask['tasks']} tasks"
    workers = " / ".join(f"{m:.0f}" for m in dask["workers_MB"])
    print(f"{label:<30}{dask['run_s']:>9.1f}{dask['client_MB']:>16.0f}{workers:>22}")
    print(f"cluster start {dask['start_s']:.1f} s (not in the wall time); load and compile "
          f"{local['load_s']:.1f} s; peaks before the run: client {local['client_before_MB']:.0f}"
          f" / {dask['client_before_MB']:.0f} MB, workers "
          + " / ".join(f"{m:.0f}" for m in dask["workers_before_MB"]) + " MB")
    same = docs["local"] == docs["dask"]
    print(f"feasible designs {local['feasible']} / {dask['feasible']}; results identical "
          f"(JSON without timings): {'yes' if same else 'NO'}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
