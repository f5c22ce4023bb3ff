"""Time the paper study (3 pairs × 101 γ × 9000 steps) against a naive baseline, same process.

    python benchmarks/paper_study.py [--designs 3] [--steps 300] [--no-processes]

The product solves all designs at once in the compiled kernel. The naive baseline is what one
would write first: for each design and each step, scipy's bounded scalar minimiser on the
objective's rate over the admissible interval, calling the same compiled-from-.hess functions
as plain Python. It runs on a few designs and steps and is extrapolated per design; the
admissible interval for the baseline comes from the product's own trace (so only the
minimisation differs), and the baseline's controls are compared with the product's.

Then `hess run` as a user meets it, each in a fresh process on a copy of the study and the
library in a temporary folder (the copy is found before the installed library): the first
run on an empty cache folder (with the generated code the package ships, and once without
it: HESS_NO_SEED), a warm run with its parse/elaborate/compile/vehicle/solve split (nothing
read back, and once with the designs solved before read back: solve/reuse), a run after a
value edit (one cell's R25: that cell's pair solved, the others read back; and a second edit
with nothing read back) and two after structural edits (an equation added to that cell,
then the equation changed: the second finds the admissible interval's and the rate's compiled
code in numba's cache), each also as a ratio to the naive baseline's time for the whole
study, and how long the vectorised kernel's build that a run started apart went on after it
(hessdsl.solve.lanes; waited for before the next run). In this process no design is read
back.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

import hessdsl
from hessdsl.compile.codegen import load_functions
from hessdsl.compile.objective_cache import with_objective
from hessdsl.model.evaluate import evaluate
from hessdsl.resources import stdlib_root
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import drive_for

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, repeat=1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def naive_baseline(study, objective: str, designs: int, steps: int):
    """Seconds per design of the naive method (extrapolated to the full cycle) and the largest
    |ΔP_dc| against the product on the steps it ran."""
    batch = study.batches()[0].group
    feasible_gamma = np.asarray(batch.params[f"{batch.roles['topology']}.gamma"])
    pick = np.flatnonzero((feasible_gamma > 0.3) & (feasible_gamma < 0.9))[:: 17][:designs]
    part = with_objective(subset(batch, pick), objective)  # its functions, not the loaded one's
    drive = drive_for(part, study.cycle.intervals, study.cycle.samples.distance_m)
    sim = hessdsl.solve.pmp.simulate(part, drive, objective, keep_traces=True)
    fns = load_functions(part.split["source"])  # the same generated code, plain Python
    args, outs = part.split["args"], part.split["outputs"]
    topo = part.roles["topology"]
    control, demand = f"{topo}.P_dc", f"{topo}.P_em"
    rate_name = "rate_energy" if objective != "tco" else "rate_tco"
    worst = 0.0
    t0 = time.perf_counter()
    for j in range(len(pick)):
        env = {k: (float(np.asarray(v)[j]) if isinstance(v, np.ndarray) else v)
               for k, v in part.params.items()}
        env["lam"] = 0.0
        for s in part.split["states"]:
            env[s] = float(evaluate(part.flat.variables[s].start, env))
        for k in range(steps):
            env[demand] = float(drive.P_em[k, j])
            env["dt"] = float(drive.dt[k])
            env.update(zip(outs["pre"], fns["pre"](*[env[a] for a in args["pre"]]), strict=True))
            lo, hi = float(sim.traces["P_dc_min"][k, j]), float(sim.traces["P_dc_max"][k, j])

            def rate(u, env=env):
                env[control] = u
                return fns[rate_name](*[env[a] for a in args[rate_name]])[0]

            if hi > lo:
                u = minimize_scalar(rate, bounds=(lo, hi), method="bounded",
                                    options={"xatol": 1e-3}).x
            else:
                u = lo
            worst = max(worst, abs(u - sim.traces["P_dc"][k, j]))
            env[control] = u
            env.update(zip(outs["forward"], fns["forward"](*[env[a] for a in args["forward"]]),
                           strict=True))
            for s in part.split["states"]:
                env[s] = env[s] + env["dt"] * env[f"der({s})"]
    per_step = (time.perf_counter() - t0) / (len(pick) * steps)
    return per_step * study.cycle.intervals.n, worst


# One `hess run` in this process, with the time of each stage (the stages' own functions
# wrapped): imports, parse (files not read from the cache), elaborate, compile (the rest of
# loading: generated code, design parameters), vehicle (the demand over the cycle), solve (the
# rest: the kernel, loading it, the results).
SPLIT = """
import json, sys, time
t0 = time.perf_counter()
import numpy  # numba only where a run needs it (no native library yet): it counts as solve
import hessdsl.cli, hessdsl.compile.study as cs, hessdsl.model.library as library
import hessdsl.solve.study as ss
spent = {"imports": time.perf_counter() - t0, "parse": 0.0, "elaborate": 0.0, "load": 0.0,
         "vehicle": 0.0}

def timing(module, name, stage):
    inner = getattr(module, name)
    def wrapped(*args, **kwargs):
        t = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[stage] += time.perf_counter() - t
    setattr(module, name, wrapped)

timing(library, "parsed", "parse")
timing(cs, "elaborate_study", "elaborate")
timing(ss, "compile_study", "load")
timing(ss, "drive_for", "vehicle")
try:  # the installed command's way out (cli.program), so that the wall time is a user's
    hessdsl.cli.program(["run", sys.argv[1], "--quiet"])
except SystemExit as done:
    code = done.code
spent["total"] = time.perf_counter() - t0
spent["compile"] = spent["load"] - spent["elaborate"]
spent["elaborate"] -= spent["parse"]
spent["solve"] = spent["total"] - spent["imports"] - spent["load"] - spent["vehicle"]
print(json.dumps({"code": code, "sympy": "sympy" in sys.modules, "numba": "numba" in sys.modules,
                  **spent}))
"""


def hess_run(folder: Path, cache: Path, **environment: str) -> dict:
    """`hess run` of the copied study in a fresh process: wall seconds and the stage split."""
    env = dict(os.environ, HESS_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    env.pop("HESS_NO_CACHE", None)
    env.pop("HESS_NO_RESULT_CACHE", None)
    env.update(environment)
    # a user's installed package has its bytecode cached; without it every run compiles
    # hessdsl's modules again (0.14 s)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", SPLIT, "paper_study.hess"], cwd=folder,
                          env=env, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    return {"wall": wall, "apart": built_apart(cache),
            **json.loads(proc.stdout.strip().splitlines()[-1])}


def built_apart(cache: Path) -> float:
    """Seconds waited after a run for the vectorised kernel's build it started in a process
    of its own (hessdsl.solve.lanes: a lock file while it runs), so that it does not share
    the cores with the next run."""
    t = time.perf_counter()
    while list((cache / "lanes-build").glob("*.lock")) and time.perf_counter() - t < 600:
        time.sleep(0.2)
    return time.perf_counter() - t


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new), encoding="utf-8")


def process_runs(study: Path, naive_total: float) -> None:
    """The runs a user starts, in fresh processes (see the module's docstring)."""
    with tempfile.TemporaryDirectory(prefix="hess-bench-") as tmp:
        folder, cache = Path(tmp) / "study", Path(tmp) / "cache"
        folder.mkdir()
        shutil.copy(study, folder / "paper_study.hess")
        shutil.copytree(stdlib_root() / "HESS", folder / "HESS")
        cell = folder / "HESS" / "Cells" / "NMC_VTC4.hess"
        runs = [("cold, no shipped code", hess_run(folder, Path(tmp) / "bare", HESS_NO_SEED="1")),
                ("cold (empty cache folder)", hess_run(folder, cache))]
        solve_all = {"HESS_NO_RESULT_CACHE": "1"}  # none read back from the store
        runs.append(("warm, none read back", min(
            (hess_run(folder, cache, **solve_all) for _ in range(2)), key=lambda r: r["wall"])))
        runs.append(("warm, designs read back", hess_run(folder, cache)))
        edit(cell, "R25 = 0.020 [Ohm],", "R25 = 0.9*0.020 [Ohm],")
        runs.append(("value edit (NMC_VTC4 R25)", hess_run(folder, cache)))
        edit(cell, "R25 = 0.9*0.020 [Ohm],", "R25 = 0.8*0.020 [Ohm],")
        runs.append(("value edit, none read back", hess_run(folder, cache, **solve_all)))
        edit(cell, "end NMC_VTC4;", "  Power heat;\nequation\n  heat = 2*P_loss;\nend NMC_VTC4;")
        runs.append(("structural edit (NMC_VTC4)", hess_run(folder, cache)))
        # the same equation edited again: the interval's and the rate's modules read as before
        edit(cell, "heat = 2*P_loss;", "heat = 3*P_loss;")
        runs.append(("structural edit again", hess_run(folder, cache)))
    print(f"\nhess run in a fresh process (naive baseline for the whole study: "
          f"{naive_total:,.0f} s)")
    stages = ("imports", "parse", "elaborate", "compile", "vehicle", "solve")
    print(f"{'run':<28} {'wall s':>7} {'vs naive':>9} {'sympy':>6} {'numba':>6}  "
          + " ".join(f"{s:>9}" for s in stages) + f" {'then apart':>10}")
    for name, r in runs:
        print(f"{name:<28} {r['wall']:>7.2f} {naive_total / r['wall']:>8,.0f}x "
              f"{'yes' if r['sympy'] else 'no':>6} {'yes' if r['numba'] else 'no':>6}  "
              + " ".join(f"{r.get(s, 0.0):>9.3f}" for s in stages) + f" {r['apart']:>10.1f}")
    print("then apart: seconds the vectorised kernel's build, started by the run in a process "
          "of its own, went on after it (waited for before the next run)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--study", default=str(ROOT / "models" / "paper_study.hess"))
    ap.add_argument("--no-processes", dest="processes", action="store_false",
                    help="skip the runs in fresh processes (cold, warm, value and "
                         "structural edit)")
    opts = ap.parse_args()

    # in this process the solver is timed: no design is read back as solved before
    os.environ["HESS_NO_RESULT_CACHE"] = "1"
    t_load, study = timed(lambda: hessdsl.load(opts.study))
    print(f"load (parse + check + compile, cached code if present): {t_load:.2f} s")
    n = study.total_points
    t_first, _ = timed(lambda: study.run("energy"))
    print(f"first energy run (includes loading/compiling the kernel): {t_first:.2f} s")
    rows = []
    times = {}
    for objective in ("energy", "tco", "energy_cs"):
        t, res = timed(lambda objective=objective: study.run(objective), repeat=2)
        times[objective] = t
        feasible = sum(p.feasible for p in res.points)
        rows.append((objective, t, t / n, feasible))
    print(f"\nfull study: {n} design points x {study.cycle.intervals.n} steps")
    print(f"{'objective':<10} {'solve s':>8} {'s/design':>10} {'feasible':>9} {'vs energy':>10}")
    for objective, t, per, feasible in rows:
        print(f"{objective:<10} {t:>8.3f} {per:>10.2e} {feasible:>9} "
              f"{t / times['energy']:>9.1f}x")
    print(f"\nnaive baseline: scipy minimize_scalar(bounded) per step per design, "
          f"{opts.designs} designs x {opts.steps} steps, extrapolated to {study.cycle.intervals.n} "
          "steps")
    naive = {}
    for objective in ("energy", "tco"):
        per_design, worst = naive_baseline(study, objective, opts.designs, opts.steps)
        ours = times[objective] / n
        print(f"{objective:<10} naive {per_design:8.3f} s/design, product {ours:.2e} s/design:"
              f" ratio {per_design / ours:,.0f}x (max |dP_dc| vs product {worst:.3g} W)")
        naive[objective] = per_design * n
    if opts.processes:
        process_runs(Path(opts.study), naive["energy"])


if __name__ == "__main__":
    main()
