"""The compiled kernel alone on a study (default the paper study: 303 designs x 9000 steps):
its time in ms and in ns per step and design, on one thread and on every core, next to the
time of the vehicle's demand over the cycle (computed before the kernel runs, best of --repeat),
on every design, on the designs whose sizing holds and on those a run solves (of those, one
per distinct inputs: solve/reuse).

    python benchmarks/kernel.py [--study FILE] [--objective energy] [--repeat 5] [--general]

``--general`` also times, in this process and alternated with it, the kernel without the
interior minimiser (compile/kernel_parts.interior_minimiser: every step computes the
admissible interval and the general minimiser), on the designs a run solves.

Each figure is the best of ``--repeat`` runs in this process, after a first run that loads
(or compiles) the kernel; on a shared machine say how loaded it was.
"""

from __future__ import annotations

import argparse
import ast
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np

import hessdsl
from hessdsl.compile.kernel_source import kernel_sources
from hessdsl.solve.kernel import load_kernel, run_kernel
from hessdsl.solve.pmp import design_constraint_failures, kernel_arrays, objective_kernel
from hessdsl.solve.reuse import SolvedDesigns

ROOT = Path(__file__).resolve().parents[1]


TRANSCENDENTAL = ("exp", "log", "sqrt", "pow")


# the two ways through a step where the kernel has an interior minimiser
# (compile/kernel_parts.interior_minimiser): its own, and the admissible interval's
PATHS = ("interior", "general")


def operations(source: str, path: str | None = None) -> tuple[dict[str, Counter], Counter]:
    """What the generated source writes: per function its exp, log, sqrt, pow (a power with a
    non-integer exponent) and divisions, and how often the kernel's time loop may call each
    function per step (a call site once, in the minimiser's loop once per candidate).
    ``path``: only the calls of a sweep's step (no traces) that takes the interior minimiser
    (``interior``: its checks, then ``if inside``) or that does not (``general``: its
    checks, then the interval); None: every call site."""
    tree = ast.parse(source)
    defs = {f.name: f for f in tree.body if isinstance(f, ast.FunctionDef)}
    ops: dict[str, Counter] = {}
    for name, f in defs.items():
        c = Counter()
        for node in ast.walk(f):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                    node.func.attr in TRANSCENDENTAL:
                c[node.func.attr] += 1
            elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
                c["div"] += 1
            elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) and \
                    not _integer(node.right):
                c["pow"] += 1
        ops[name] = c
    loop = next(n for n in ast.walk(defs["kernel"]) if isinstance(n, ast.For) and
                getattr(n.target, "id", None) == "k")
    sites: Counter = Counter()

    def visit(node, times: int) -> None:
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and \
                node.func.id in defs:
            sites[node.func.id] += times
        if isinstance(node, ast.For) and node is not loop and isinstance(node.iter, ast.Tuple):
            times *= len(node.iter.elts)  # the minimiser's loop over its candidates
        children = list(ast.iter_child_nodes(node))
        if path and isinstance(node, ast.If) and isinstance(node.test, ast.Name):
            if node.test.id == "inside":
                children = node.body if path == "interior" else node.orelse
            elif node.test.id == "KEEP":
                children = node.orelse  # a sweep's step: no traces
        for child in children:
            visit(child, times)

    visit(loop, 1)
    return ops, sites


def _integer(node) -> bool:
    """A literal integer exponent (numba multiplies: no pow call), e.g. 2, -1.0."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        node = node.operand
    return isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and \
        float(node.value).is_integer()


def per_call(source: str, ops: dict[str, Counter], name: str) -> Counter:
    """The operations one call of ``name`` writes, those of the functions it calls included."""
    inner = Counter(ops[name])
    for callee, k in operations_called(source, name).items():
        for o, m in ops[callee].items():
            inner[o] += k * m
    return inner


def step_totals(source: str, path: str | None = None) -> Counter:
    """The operations a step writes per design, at most (every call site and candidate)."""
    ops, sites = operations(source, path)
    total = Counter()
    for name, n in sites.items():
        for o, m in per_call(source, ops, name).items():
            total[o] += n * m
    return total


def _row(label: str, calls, counts: Counter) -> None:
    print(f"  {label:<28} {calls:>5} " + " ".join(f"{counts[o]:>5}" for o in
                                                 (*TRANSCENDENTAL, "div")))


def print_operations(source: str) -> None:
    ops, sites = operations(source)
    print("written in the kernel's source (a function's operations per call; calls: how often "
          "the time loop may call it per step, at most):")
    print(f"  {'function':<28} {'calls':>5} " + " ".join(f"{o:>5}" for o in
                                                      (*TRANSCENDENTAL, "div")))
    for name, n in sorted(sites.items()):
        _row(name, n, per_call(source, ops, name))
    _row("per step and design, at most", "", step_totals(source))
    if "inside = False" in source:
        for path in PATHS:
            _row(f"  a sweep, {path} path", "", step_totals(source, path))


def operations_called(source: str, name: str) -> Counter:
    """The generated functions ``name`` calls, with their call sites (one level down), but
    those of the admissible interval's fallback: the forward values it computes only where
    a composed check cannot serve (a known not finite, an inverse without a control: the
    block under ``if not (known and …)``, compile/kernel_admissible)."""
    tree = ast.parse(source)
    defs = {f.name: f for f in tree.body if isinstance(f, ast.FunctionDef)}
    rare = {id(n) for f in ast.walk(defs[name]) if isinstance(f, ast.If) and
            any(isinstance(x, ast.Name) and x.id == "known" for x in ast.walk(f.test))
            for stmt in f.body for n in ast.walk(stmt)}
    return Counter(n.func.id for n in ast.walk(defs[name])
                   if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and
                   n.func.id in defs and n.func.id != name and id(n) not in rare)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "models" / "paper_study.hess"))
    ap.add_argument("--objective", default="energy")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--general", action="store_true",
                    help="also time the kernel without the interior minimiser")
    opts = ap.parse_args()
    study = hessdsl.load(opts.study)
    batches = []
    for b in study.batches(opts.objective):  # each group with that objective's functions
        group, module = objective_kernel(b.group, opts.objective)
        drive = study.drive(group, b.cycle)  # loads (or compiles) the vehicle's loop
        batches.append((group, drive, module))

    def demand() -> float:
        t = time.perf_counter()
        for b in study.batches():
            study.drive(b.group, b.cycle)
        return time.perf_counter() - t

    vehicle = min(demand() for _ in range(opts.repeat))
    cells = sum(g.n * len(d.dt) for g, d, _ in batches)

    sized = [np.array([r is None for r in design_constraint_failures(g)]) for g, _, _ in batches]
    # of those, one per distinct inputs (solve/reuse): the designs a run solves
    solved = []
    for (group, drive, module), ok in zip(batches, sized, strict=True):
        arrays = kernel_arrays(group, module, drive)
        solved.append(SolvedDesigns("", arrays, drive.demand_keys, stored=False)
                      .restore(arrays, ok))
    shares = {"every design": None,
              f"the {sum(int(ok.sum()) for ok in sized)} designs whose sizing holds": sized,
              f"the {sum(int(ok.sum()) for ok in solved)} of them with distinct inputs, "
              "which a run solves": solved}

    def run(workers: int, only=None) -> tuple[float, float]:
        """Seconds in the kernel (its arrays made beforehand) over every batch: wall clock
        and CPU time of the process (on a loaded machine the CPU time of one thread is the
        fairer figure). ``only``: a mask of designs per batch to solve (None: all)."""
        wall = cpu = 0.0
        for k, (group, drive, module) in enumerate(batches):
            arrays = kernel_arrays(group, module, drive)
            t, c = time.perf_counter(), time.process_time()
            run_kernel(module, arrays, group.n, workers, None if only is None else only[k])
            wall += time.perf_counter() - t
            cpu += time.process_time() - c
        return wall, cpu

    run(1)  # load the compiled code
    designs = sum(g.n for g, _, _ in batches)
    print(f"{designs} designs x {cells // designs} steps, objective {opts.objective}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"vehicle demand (compiled loop): {vehicle * 1e3:8.1f} ms")
    print_operations("\n".join(batches[-1][2].sources))
    for which, only in shares.items():
        print(f"kernel on {which}:")
        for workers in sorted({1, os.cpu_count() or 1}):
            t, cpu = min(run(workers, only) for _ in range(opts.repeat))
            print(f"  {workers} thread{'s' if workers > 1 else ' '}: {t * 1e3:8.1f} ms "
                  f"{t / cells * 1e9:7.1f} ns per step and design of the study (CPU "
                  f"{cpu * 1e3:.1f} ms, {cpu / cells * 1e9:.1f} ns)")
    if opts.general:
        interior = [m for _, _, m in batches]
        general = [load_kernel(*general_sources(g, opts.objective)) for g, _, _ in batches]
        print("interior minimiser against the general one, on the designs a run solves "
              "(alternated, best of each):")
        for workers in sorted({1, os.cpu_count() or 1}):
            times = {"interior": [], "general": []}
            for _ in range(opts.repeat):
                for name, modules in (("general", general), ("interior", interior)):
                    batches[:] = [(g, d, m) for (g, d, _), m in zip(batches, modules,
                                                                     strict=True)]
                    times[name].append(run(workers, solved)[0])
            t_int, t_gen = min(times["interior"]), min(times["general"])
            print(f"  {workers} thread{'s' if workers > 1 else ' '}: interior "
                  f"{t_int * 1e3:7.1f} ms, general {t_gen * 1e3:7.1f} ms: "
                  f"{t_gen / t_int:.2f}x")


def general_sources(group, objective: str) -> tuple[str, ...]:
    """The kernel of ``objective`` without the interior minimiser."""
    return kernel_sources(group.split, group.contract, group.objectives[objective],
                          interior=False)


if __name__ == "__main__":
    main()
