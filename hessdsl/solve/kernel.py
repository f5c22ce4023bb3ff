"""The inner layer as one compiled kernel: the power split of every design over the cycle.

The generated scalar functions of a topology (pre, bounds, values, stationary_*, rate_*,
forward) are wrapped with numba and called from a loop over designs (in parallel) and time
steps. Per step, with the states frozen at the step's start (explicit Euler):

1. the admissible control interval: every limited variable's bounds are inverted; an inverse
   that the forward model does not reproduce is a bound the solution branch never reaches
   (that side is open, or closed when the whole branch violates it); the side each bound
   closes follows from the variable's slope between the two probes;
2. the control minimising the objective's rate on that interval: the closed-form stationary
   points on each side of the converter's kink (energy objectives), or a bisection-guarded
   Newton iteration on each side (TCO), plus the interval ends and 0, compared by rate;
   with two controls, steps 1 and 2 are nested: the inner control's interval and minimiser
   for a value of the outer one, and a scan plus Brent's method over the outer control's
   own interval (``_nested_step``);
3. the forward model at that control, bookkeeping, and the state update.

The module source is written to the cache folder and imported from there, so numba's own
cache makes a second run start without recompiling.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hessdsl.compile import cache
from hessdsl.compile.names import DT, lam_name

STORE_TOTALS = ("E_ec", "E_t", "E_loss", "E_abs", "SoC0", "SoC", "delta", "T_peak")
CONVERTER_TOTALS = ("E_loss", "E_abs")
STORE_TRACES = {"P": "P", "I": "I", "V": "V", "SoC": "SoC", "T": "T", "delta": "ageing"}
# the first step with an empty admissible set: its interval, the limits that set it and the
# control it is of (with two controls: 0 the outer, 1 the inner); a state gone non-finite
FAIL = ("step", "lo", "hi", "lo_by", "hi_by", "nan_step", "nan_state", "control")
INTERVAL_TOLERANCE = 1e-9
NEWTON_ITERATIONS = 40
# relative step at which Newton stops: the rate is flat there, so its error is ~1e-14
NEWTON_TOLERANCE = 1e-7
# two controls: the outer one is scanned at OUTER_SCAN points on each side of its kink at 0,
# then Brent's method (parabolic steps, golden-section where a parabola does not fit) refines
# around the best scanned point (docs/solver.md)
OUTER_SCAN = 5
OUTER_ITERATIONS = 60
GOLDEN = 0.3819660112501051  # 2 - the golden ratio: the probe's share of the larger segment


def leaf(name: str) -> str:
    return name.rsplit(".", 1)[-1]


def total_names(split: dict, contract) -> list[str]:
    """The kernel's totals: the integral of every objective rate (``J_<objective>``), then
    per store (``E_ec_<store>`` …) and per converter (``E_loss_<converter>`` …)."""
    return [f"J_{o}" for o in split["objectives"]] + \
        [f"{t}_{s.name}" for s in contract.stores for t in STORE_TOTALS] + \
        [f"{t}_{leaf(c)}" for c in contract.converters for t in CONVERTER_TOTALS]


def trace_names(contract) -> list[str]:
    """The kernel's time traces: each control and its admissible interval (with two, the
    inner one's at the chosen outer value), then per store."""
    own = [leaf(c) for c in contract.controls]
    return [x for c in own for x in (c, f"{c}_min", f"{c}_max")] + \
        [f"{t}_{s.name}" for s in contract.stores for t in STORE_TRACES]


class _Names(dict):
    def __missing__(self, name):
        ident = f"x{len(self)}"
        self[name] = ident
        return ident


def absent_value(trace: str) -> float:
    """What a trace of a store that does not exist shows: no power and no current; its
    voltage, SoC, temperature and ageing are undefined (NaN: a gap in plots, not 0 K)."""
    return 0.0 if trace.startswith(("P_", "I_")) else float("nan")


def costates(split: dict) -> list[str]:
    """The co-states the generated functions take (one per sustained store; at least one:
    the kernel's LAM array has a column per co-state)."""
    names = {a for fargs in split["args"].values() for a in fargs}
    found = [lam_name(j) for j in range(len(names)) if lam_name(j) in names]
    return found or [lam_name(0)]


def parameter_names(split: dict, states: list[str]) -> list[str]:
    """Every argument of the generated functions that is neither computed nor a state."""
    computed = {o for outs in split["outputs"].values() for o in outs}
    special = {DT, *costates(split)} | {c["bound"] for c in split["constraints"]} | \
        {c["control"] for c in split["constraints"]}
    names = set()
    for fargs in split["args"].values():
        names |= set(fargs)
    return sorted(names - computed - set(states) - special)


def kernel_source(split: dict, contract, objective, numeric: bool = False) -> str:
    """Python source of the kernel module (numba-compiled on import) minimising the rate of
    ``objective`` (hessdsl.compile.objectives.Objective): each objective compiles only the
    code it runs. ``numeric`` uses the
    numeric minimiser even where a closed form exists, started from the middle of each side
    (a check of the closed forms)."""
    controls, demand = contract.controls, contract.demand
    states = split["states"]
    params = parameter_names(split, states)
    params = [p for p in params if p not in (*controls, demand)]
    L = _Names()
    stores = contract.stores
    index = {s.name: j for j, s in enumerate(stores)}
    totals = total_names(split, contract)
    traces = trace_names(contract)
    constraints = split["constraints"]

    def call(fname, subs=None, out=None):
        subs = subs or {}
        args = ", ".join(subs.get(a, L[a]) for a in split["args"][fname])
        outs = out if out is not None else [L[o] for o in split["outputs"][fname]]
        return f"({', '.join(outs)},) = {fname}({args})"

    def tot(name):
        return f"TOT[d, {totals.index(name)}]"

    inputs = {outer: interval_inputs(split, outer) for outer in (False, True)}
    interval_args = {outer: [L[a] for a in inputs[outer]] +
                     [f"{x}_{i}" for i, c in enumerate(constraints) if bool(c.get("outer")) == outer
                      for x in ("b0", "b1", "c_on")] for outer in (False, True)}
    body: list[str] = []
    add = body.append
    add("    D = PAR.shape[0]")
    add("    N = PEM.shape[0]")
    add("    for d in range(D):")
    for j, p in enumerate(params):
        add(f"        {L[p]} = PAR[d, {j}]")
    for j, s in enumerate(states):
        add(f"        {L[s]} = S0[d, {j}]")
    for j in range(len(stores)):
        add(f"        on_{j} = EX[d, {j}]")
    for j, lam in enumerate(costates(split)):
        add(f"        {L[lam]} = LAM[d, {j}]")
    if len(controls) == 2:
        add(f"        SU = numpy.empty({2 * OUTER_SCAN})")
    for i, c in enumerate(constraints):
        add(f"        b0_{i} = LIM[{i}, 0, d]")
        add(f"        b1_{i} = LIM[{i}, 1, d]")
        gate = f"on_{index[c['store']]}" if c["store"] else "True"
        add(f"        c_on_{i} = {gate}")
    add(f"        {L[demand]} = PEM[0, d]")
    add(f"        {L[DT]} = DT[0]")
    add("        " + call("pre"))
    for j, st in enumerate(stores):
        add(f"        {tot('SoC0_' + st.name)} = {L[st.var('SoC')]} if on_{j} else 0.0")
        add(f"        peak_{j} = {L[st.var('T')]} if on_{j} else 0.0")
    add("        failed = False")
    add("        for k in range(N):")
    add(f"            {L[demand]} = PEM[k, d]")
    add(f"            {L[DT]} = DT[k]")
    add("            dt = DT[k]")
    add("            " + call("pre"))
    if not controls:
        _circuit_step(add, call, L, split, contract)
    else:
        if len(controls) == 1:
            _split_step(add, call, L, split, contract, objective.key, interval_args[False],
                        numeric)
        else:
            _nested_step(add, call, L, split, contract, objective.key, interval_args, numeric)
        add("            " + call("forward"))
    # 3. bookkeeping, update
    for o in split["objectives"]:
        add(f"            {tot('J_' + o)} += {L[split['rates'][o]]} * dt")
    for j, st in enumerate(stores):
        Ib, Vb, Vocb = L[st.var("I")], L[st.var("V")], L[st.var("Voc")]
        add(f"            if on_{j}:")
        add(f"                {tot('E_ec_' + st.name)} += {Vocb} * {Ib} * dt")
        add(f"                {tot('E_t_' + st.name)} += {Vb} * {Ib} * dt")
        add(f"                {tot('E_loss_' + st.name)} += ({Vocb} - {Vb}) * {Ib} * dt")
        add(f"                {tot('E_abs_' + st.name)} += abs({Vocb} * {Ib}) * dt")
    for cv in contract.converters:
        add(f"            {tot('E_loss_' + leaf(cv))} += {L[cv + '.P_loss']} * dt")
        add(f"            {tot('E_abs_' + leaf(cv))} += abs({L[cv + '.P_bat']}) * dt")
    add("            if KEEP:")
    trace_src = {}
    ends = (("lo1", "hi1"), ("lo", "hi"))[-len(controls):] if controls else ()
    for c, (lo, hi) in zip(controls, ends, strict=True):
        trace_src.update({leaf(c): L[c], f"{leaf(c)}_min": lo, f"{leaf(c)}_max": hi})
    for j, st in enumerate(stores):
        for t, member in STORE_TRACES.items():
            absent = "0.0" if absent_value(f"{t}_") == 0.0 else "numpy.nan"
            trace_src[f"{t}_{st.name}"] = f"{L[st.var(member)]} if on_{j} else {absent}"
    for t, name in enumerate(traces):
        add(f"                TR[{t}, k, d] = {trace_src[name]}")
    for j, s in enumerate(states):
        owner = contract.store_of(s)
        gate = f"on_{index[owner.name]}" if owner else "True"
        add(f"            if {gate}:")
        add(f"                {L[s]} = {L[s]} + dt * {L['der(' + s + ')']}")
        add(f"                if FAIL[d, 5] < 0 and not numpy.isfinite({L[s]}):")
        add("                    FAIL[d, 5] = k")
        add(f"                    FAIL[d, 6] = {j}")
    add("            " + call("pre"))
    for j, st in enumerate(stores):
        add(f"            if on_{j} and {L[st.var('T')]} > peak_{j}:")
        add(f"                peak_{j} = {L[st.var('T')]}")
    for j, s in enumerate(states):
        add(f"        S0[d, {j}] = {L[s]}")
    for j, st in enumerate(stores):
        add(f"        if on_{j}:")
        add(f"            {tot('SoC_' + st.name)} = {L[st.var('SoC')]}")
        add(f"            {tot('delta_' + st.name)} = {L[st.var('ageing')]}")
        add(f"        {tot('T_peak_' + st.name)} = peak_{j}")
    header = [
        '"""Generated by hessdsl: the power-split kernel of one topology. Do not edit."""',
        "import numba",
        "import numpy",
        "",
        split["source"],
    ]
    jit = "numba.njit(cache=True, error_model='numpy', nogil=True)"
    for fname in split["args"]:
        header.append(f"{fname} = {jit}({fname})")
    header.append("")
    header.append(f"PARAMETERS = {params!r}")
    header.append(f"STATES = {states!r}")
    header.append(f"INTERVAL_INPUTS = {inputs[False]!r}")
    header.append(f"TOTALS = {totals!r}")
    header.append(f"TRACES = {traces!r}")
    header.append("")
    if controls:
        header += _admissible_source(split, L, call, inputs[False], interval_args[False], jit)
    if len(controls) == 2:
        header += _admissible_source(split, L, call, inputs[True], interval_args[True], jit,
                                     outer=True)
    # no parfor: threads over design chunks (nogil) parallelise at a third of the compile time
    header.append(f"@{jit}")
    header.append("def kernel(PAR, S0, EX, LIM, PEM, DT, LAM, KEEP, TOT, TR, FAIL):")
    return "\n".join(header + body) + "\n"


def _split_step(add, call, L, split: dict, contract, objective: str,
                interval_args: list[str], numeric: bool) -> None:
    """Steps 1 and 2 of one time step with one control: the admissible interval and the
    minimiser; an empty interval makes the design infeasible at this step."""
    _interval(add, call, L, contract, "admissible", interval_args,
              _rest_calls(split, "rest", [[j] for j in _rests(split)["rest"]]), "")
    _record_failure(add, "lo", "hi", "lo_by", "hi_by", 0)
    add("            if hi < lo:")
    add("                hi = lo")
    add("            if single:")
    add("                lo = fixed")
    add("                hi = fixed")
    _minimise(add, call, L, split, contract.controls[0], objective, numeric)


def _rests(split: dict) -> dict[str, list]:
    """Which stores each rest function covers (code cached before two controls: all, rest)."""
    return split.get("rests") or {"rest": list(range(len(split["outputs"]["rest"])))}


def _rest_calls(split: dict, fname: str, sets: list[list[int]]) -> list:
    """(function, [(output name, condition)]) of the rest function ``fname``: the control at
    which every store of a set carries no power, and when it applies (none of them exists)."""
    tags = ["_".join(str(j) for j in g) for g in sets]
    return [(fname, [(f"rest_{t}", " and ".join(f"not on_{j}" for j in g))
                     for t, g in zip(tags, sets, strict=True)])] if sets else []


def _interval(add, call, L, contract, fname: str, interval_args: list[str], rests: list,
              x: str) -> None:
    """lo{x}, hi{x} (and the limits that set them, lo{x}_by, hi{x}_by) from ``fname``; where a
    store of ``rests`` does not exist it carries no power: it fixes the control (fixed{x},
    single{x}), and the control must meet the other stores' limits there."""
    lo, hi, lo_by, hi_by = f"lo{x}", f"hi{x}", f"lo{x}_by", f"hi{x}_by"
    fixed, single = f"fixed{x}", f"single{x}"
    add(f"            {lo}, {hi}, {lo_by}, {hi_by} = {fname}({', '.join(interval_args)})")
    add(f"            tol = {INTERVAL_TOLERANCE} * (1.0 + abs({L[contract.demand]}))")
    conditions = [cond for _, outs in rests for _, cond in outs]
    add(f"            {single} = " + (" or ".join(f"({c})" for c in conditions) or "False"))
    add(f"            {fixed} = 0.0")
    add(f"            if {single}:")
    for rest_fn, outs in rests:
        add("                " + call(rest_fn, None, [name for name, _ in outs]))
    for _, outs in rests:
        for name, cond in outs:
            add(f"                if {cond}:")
            add(f"                    {fixed} = {name}")
    add(f"            if {single} and ({fixed} < {lo} - tol or {fixed} > {hi} + tol) and "
        f"{lo} <= {hi} + tol:")
    add(f"                if {fixed} < {lo}:")
    add(f"                    {hi} = {fixed}")
    add(f"                    {hi_by} = -1")
    add("                else:")
    add(f"                    {lo} = {fixed}")
    add(f"                    {lo_by} = -1")


def _record_failure(add, lo: str, hi: str, lo_by: str, hi_by: str, control: int,
                    condition: str | None = None) -> None:
    """The first step whose admissible set is empty makes the design infeasible there."""
    add(f"            if {condition or f'{lo} > {hi} + tol'} and not failed:")
    add("                failed = True")
    add("                FAIL[d, 0] = k")
    add(f"                FAIL[d, 1] = {lo}")
    add(f"                FAIL[d, 2] = {hi}")
    add(f"                FAIL[d, 3] = {lo_by}")
    add(f"                FAIL[d, 4] = {hi_by}")
    add(f"                FAIL[d, 7] = {control}")


def _minimise(add, call, L, split: dict, control: str, objective: str, numeric: bool) -> None:
    """``best`` (and ``best_rate``): the control minimising the objective's rate on
    [lo, hi], closed form where the compiler found one, else numerically."""
    add("            pos_lo = max(lo, 0.0)")
    add("            pos_hi = max(pos_lo, hi)")
    add("            neg_hi = min(hi, 0.0)")
    add("            neg_lo = min(lo, neg_hi)")
    add("            best = lo")
    add("            best_rate = numpy.inf")
    closed = [] if numeric else split["closed_form"]
    # where the objective has no closed-form minimiser, Newton starts from another one's
    guide = objective if objective in closed else next(iter(closed), None)
    n_pos = n_neg = 0
    if guide is not None:
        n_pos = len(split["outputs"][f"stationary_{guide}_pos"])
        n_neg = len(split["outputs"][f"stationary_{guide}_neg"])
        add("            " + call(f"stationary_{guide}_pos", None,
                                  [f"sp{i}" for i in range(n_pos)]))
        add("            " + call(f"stationary_{guide}_neg", None,
                                  [f"sn{i}" for i in range(n_neg)]))
    if objective in closed:
        cands = [f"min(max(sp{i}, pos_lo), pos_hi)" for i in range(n_pos)] + \
                [f"min(max(sn{i}, neg_lo), neg_hi)" for i in range(n_neg)] + \
                ["lo", "hi", "min(max(0.0, lo), hi)"]
        for c in cands:
            add(f"            cand = {c}")
            _rate_check(add, call, f"rate_{objective}", L, control, "            ")
    else:
        _newton_minimiser(add, call, L, control, objective, n_pos, n_neg)
    add(f"            {L[control]} = best")


def _nested_step(add, call, L, split: dict, contract, objective: str,
                 interval_args: dict, numeric: bool) -> None:
    """Steps 1 and 2 with two controls, nested: for a value u1 of the outer control, the
    inner control's interval and minimiser are the one-control step's (the inner rate's
    closed form where SymPy finds one); the outer control minimises that inner minimum
    phi(u1) over its own interval: OUTER_SCAN points on each side of its kink at 0 (the
    ends and 0 included), then Brent's method on the bracket around the best scanned point:
    parabolic steps through the three best points, golden-section steps where the parabola
    does not fit, always keeping the best point found (an inner interval that is empty at u1
    counts as +inf, so the search closes in on the edge of the outer values that admit an
    inner one)."""
    outer, inner = contract.controls
    rests = _rests(split)
    _interval(add, call, L, contract, "admissible_outer", interval_args[True],
              _rest_calls(split, "rest_outer", [[j] for j in rests["rest_outer"]]) +
              _rest_calls(split, "rest_pairs", rests["rest_pairs"]), "1")
    _record_failure(add, "lo1", "hi1", "lo1_by", "hi1_by", 0)
    add("            if hi1 < lo1:")
    add("                hi1 = lo1")
    add("            if single1:")
    add("                lo1 = fixed1")
    add("                hi1 = fixed1")
    add("            sides = ((min(lo1, min(hi1, 0.0)), min(hi1, 0.0)), "
        "(max(lo1, 0.0), max(max(lo1, 0.0), hi1)))")
    add("            f_best = numpy.inf")
    add("            i_best = -1")
    add("            u1_best = lo1")
    add("            u2_best = 0.0")
    add("            lo2_best = 0.0")
    add("            hi2_best = 0.0")
    add("            gap = numpy.inf")
    add("            g_u1 = lo1")
    add("            g_lo = 0.0")
    add("            g_hi = 0.0")
    add("            g_lo_by = -1")
    add("            g_hi_by = -1")
    for name in ("xa", "xb", "bw", "bv", "fw", "fv", "bd", "be"):
        add(f"            {name} = 0.0")
    add(f"            for it in range({2 * OUTER_SCAN + OUTER_ITERATIONS}):")
    add(f"                if it < {2 * OUTER_SCAN}:")
    add(f"                    a1, b1 = sides[it // {OUTER_SCAN}]")
    add(f"                    j1 = it % {OUTER_SCAN}")
    add(f"                    u1 = min(max(a1 + (b1 - a1) * (j1 / {OUTER_SCAN - 1}), lo1), hi1)")
    add("                    SU[it] = u1")
    add("                    if j1 > 0 and b1 - a1 <= tol:")
    add("                        continue")
    add("                else:")
    add(f"                    if it == {2 * OUTER_SCAN}:")
    add("                        if i_best < 0:")
    add("                            break")
    add("                        xa = u1_best")  # the scanned neighbours of the best point
    add("                        xb = u1_best")
    add(f"                        for q in range({2 * OUTER_SCAN}):")
    add("                            if SU[q] < u1_best and (xa == u1_best or SU[q] > xa):")
    add("                                xa = SU[q]")
    add("                            if SU[q] > u1_best and (xb == u1_best or SU[q] < xb):")
    add("                                xb = SU[q]")
    add("                        bw = u1_best")  # Brent: the second and third best
    add("                        bv = u1_best")
    add("                        fw = f_best")
    add("                        fv = f_best")
    add("                        bd = 0.0")  # the last step and the one before
    add("                        be = 0.0")
    add("                    xm = 0.5 * (xa + xb)")
    add(f"                    tol1 = {NEWTON_TOLERANCE} * (1.0 + abs(u1_best))")
    add("                    if abs(u1_best - xm) <= 2.0 * tol1 - 0.5 * (xb - xa):")
    add("                        break")
    add("                    parabola = False")
    add("                    if abs(be) > tol1:")  # a parabola through the three best points
    add("                        r = (u1_best - bw) * (f_best - fv)")
    add("                        q = (u1_best - bv) * (f_best - fw)")
    add("                        p = (u1_best - bv) * q - (u1_best - bw) * r")
    add("                        q = 2.0 * (q - r)")
    add("                        if q > 0.0:")
    add("                            p = -p")
    add("                        q = abs(q)")
    add("                        last = be")
    add("                        be = bd")
    add("                        if numpy.isfinite(p) and numpy.isfinite(q) and "
        "abs(p) < abs(0.5 * q * last) and p > q * (xa - u1_best) and p < q * (xb - u1_best):")
    add("                            parabola = True")
    add("                            bd = p / q")
    add("                            if u1_best + bd - xa < 2.0 * tol1 or "
        "xb - (u1_best + bd) < 2.0 * tol1:")
    add("                                bd = tol1 if xm >= u1_best else -tol1")
    add("                    if not parabola:")  # else a golden-section step
    add("                        be = (xa - u1_best) if u1_best >= xm else (xb - u1_best)")
    add(f"                        bd = {GOLDEN} * be")
    add("                    if abs(bd) >= tol1:")
    add("                        u1 = u1_best + bd")
    add("                    else:")
    add("                        u1 = u1_best + (tol1 if bd >= 0.0 else -tol1)")
    add(f"                {L[outer]} = u1")

    def shifted(line: str) -> None:  # the one-control step, inside the outer loop
        add("    " + line)

    _interval(shifted, call, L, contract, "admissible", interval_args[False],
              _rest_calls(split, "rest", [[j] for j in rests["rest"]]), "")
    shifted("            empty = lo > hi + tol")
    shifted("            if empty and lo - hi < gap:")
    for name, value in (("gap", "lo - hi"), ("g_u1", "u1"), ("g_lo", "lo"), ("g_hi", "hi"),
                        ("g_lo_by", "lo_by"), ("g_hi_by", "hi_by")):
        shifted(f"                {name} = {value}")
    shifted("            if hi < lo:")
    shifted("                hi = lo")
    shifted("            if single:")
    shifted("                lo = fixed")
    shifted("                hi = fixed")
    _minimise(shifted, call, L, split, inner, objective, numeric)
    add("                f = numpy.inf if empty else best_rate")
    add(f"                if it >= {2 * OUTER_SCAN}:  # Brent: shrink the bracket")
    add("                    if f <= f_best:")
    add("                        if u1 >= u1_best:")
    add("                            xa = u1_best")
    add("                        else:")
    add("                            xb = u1_best")
    add("                        bv = bw")
    add("                        fv = fw")
    add("                        bw = u1_best")
    add("                        fw = f_best")
    add("                    else:")
    add("                        if u1 < u1_best:")
    add("                            xa = u1")
    add("                        else:")
    add("                            xb = u1")
    add("                        if f <= fw or bw == u1_best:")
    add("                            bv = bw")
    add("                            fv = fw")
    add("                            bw = u1")
    add("                            fw = f")
    add("                        elif f <= fv or bv == u1_best or bv == bw:")
    add("                            bv = u1")
    add("                            fv = f")
    add(f"                if f < f_best or (it >= {2 * OUTER_SCAN} and f <= f_best):")
    add("                    f_best = f")
    add("                    u1_best = u1")
    add("                    u2_best = best")
    add("                    lo2_best = lo")
    add("                    hi2_best = hi")
    add(f"                    if it < {2 * OUTER_SCAN}:")
    add("                        i_best = it")
    # no outer value admits an inner control: infeasible, with the inner limits that clash
    # closest (the least empty inner interval)
    _record_failure(add, "g_lo", "g_hi", "g_lo_by", "g_hi_by", 1, "i_best < 0")
    add("            if i_best < 0:")
    add("                u1_best = g_u1")
    add("                u2_best = g_lo")
    add("                lo2_best = g_lo")
    add("                hi2_best = max(g_hi, g_lo)")
    add(f"            {L[outer]} = u1_best")
    add(f"            {L[inner]} = u2_best")
    add("            lo = lo2_best")
    add("            hi = hi2_best")


def _circuit_step(add, call, L, split: dict, contract) -> None:
    """A topology without a control: the circuit is solved (``forward``; with a store that
    does not exist, the circuit without it: ``open_<j>``) and every limited variable is
    checked at the step; the first step that breaks one records all values there
    (FAIL[d, len(FAIL) + i]; NaN: held), and FAIL[d, 1] counts the steps that break limits. A design
    the circuit cannot run without a store (several missing, or ``split["open"]`` says why)
    runs as if it were there and is reported infeasible (solve/pmp.py)."""
    constraints = split["constraints"]
    n = len(constraints)
    values = [f"y{i}" for i in range(n)]
    whole = ["            " + call("values", None, values)] if n else []
    whole.append("            " + call("forward"))
    opened = [j for j, s in enumerate(contract.stores) if split["open"].get(s.name, "") is None]
    for branch, j in enumerate(opened):
        outs = [f"y{o.split('#', 1)[1]}" if o.startswith("value#") else L[o]
                for o in split["outputs"][f"open_{j}"]]
        add(f"            {'elif' if branch else 'if'} not on_{j}:")
        add("                " + call(f"open_{j}", None, outs))
    if opened:
        add("            else:")
    for line in whole:
        add(("    " if opened else "") + line)
    if n == 0:
        return
    add("            broken = False")
    for i in range(n):
        add(f"            t0 = {INTERVAL_TOLERANCE} * (1.0 + abs(b0_{i}))")
        add(f"            t1 = {INTERVAL_TOLERANCE} * (1.0 + abs(b1_{i}))")
        add(f"            ok_{i} = (not c_on_{i}) or (y{i} >= b0_{i} - t0 and y{i} <= b1_{i} + t1)")
        add(f"            if not ok_{i}:")
        add("                broken = True")
    add("            if broken:")
    add("                FAIL[d, 1] += 1")
    add("                if FAIL[d, 0] < 0:")
    add("                    FAIL[d, 0] = k")
    for i in range(n):
        add(f"                    FAIL[d, {len(FAIL) + i}] = numpy.nan if ok_{i} else "
            f"(y{i} if numpy.isfinite(y{i}) else numpy.inf)")


def _newton_minimiser(add, call, L, control, objective: str, n_pos: int, n_neg: int) -> None:
    """The minimiser of a rate without closed form over [lo, hi] (e.g. TCO): convex on each
    side of the kink, so the minimiser is an end unless the slope changes sign inside; Newton
    starts from another objective's closed-form minimiser (``sp*``, ``sn*``; for TCO the
    energy objective's, which the ageing term only nudges), else from the middle.

    The slopes are taken just inside the side's ends: at the kink P_dc = 0 itself the compiled
    rate follows the other side's branch (a wrong sign there sent Newton into ~40 bisection
    steps per step); a minimiser within that margin is taken as the end."""
    for (a, b), prefix, count in ((("pos_lo", "pos_hi"), "sp", n_pos),
                                  (("neg_lo", "neg_hi"), "sn", n_neg)):
        add(f"            na = {a}")
        add(f"            nb = {b}")
        add(f"            ea = {NEWTON_TOLERANCE} * (1.0 + abs(na))")
        add(f"            eb = {NEWTON_TOLERANCE} * (1.0 + abs(nb))")
        add("            ga = 0.0")
        add("            gb = 0.0")
        add("            if nb - na > ea + eb:")
        add("                " + call(f"drate_{objective}", {control: "na + ea"}, ["ga"]))
        add("                " + call(f"drate_{objective}", {control: "nb - eb"}, ["gb"]))
        add("            if ga < 0.0 and gb > 0.0:")
        add("                x = 0.5 * (na + nb)")
        for i in range(count):
            add(f"                if {prefix}{i} > na and {prefix}{i} < nb:")
            add(f"                    x = {prefix}{i}")
        add(f"                for _ in range({NEWTON_ITERATIONS}):")
        add("                    " + call(f"newton_{objective}", {control: "x"}, ["g", "h"]))
        add("                    if g > 0:")
        add("                        nb = x")
        add("                    else:")
        add("                        na = x")
        add("                    step = x - g / h if h > 0 else numpy.nan")
        add("                    new = step if (step > na and step < nb) else 0.5 * (na + nb)")
        add(f"                    if abs(new - x) <= {NEWTON_TOLERANCE} * (1.0 + abs(x)) or "
            f"nb - na <= {NEWTON_TOLERANCE} * (1.0 + abs(x)):")
        add("                        x = new")
        add("                        break")
        add("                    x = new")
        add("                cand = x")
        _rate_check(add, call, f"rate_{objective}", L, control, "                ")
    for c in ("lo", "hi", "min(max(0.0, lo), hi)"):
        add("            cand = " + c)
        _rate_check(add, call, f"rate_{objective}", L, control, "            ")


def interval_inputs(split: dict, outer: bool = False) -> list[str]:
    """The knowns the admissible interval depends on (parameters, states, demand, step; with
    two controls the inner interval also on the outer control): the arguments of the
    compiled ``bounds`` and ``values`` (``_outer``: of the outer control) but the limits and
    the controls."""
    own = {c["bound"] for c in split["constraints"]} | \
        {c["control"] for c in split["constraints"]}
    suffix = "_outer" if outer else ""
    names = split["args"].get("bounds" + suffix, []) + split["args"].get("values" + suffix, [])
    return [a for a in dict.fromkeys(names) if a not in own]


def _admissible_source(split: dict, L, call, inputs: list[str], interval_args: list[str],
                       jit: str, outer: bool = False) -> list[str]:
    """``admissible``: [lo, hi] of the control at one point and the limits that set them,
    from every limit of the topology. Each limit's two bounds are inverted (``bounds``) and
    checked against the variable itself (``values``); a bound the branch never reaches
    leaves that side open, or closes it when the whole branch violates it. ``admissible_array``
    runs it over flat arrays (the DP's grid of states). ``outer``: ``admissible_outer``, the
    outer control's interval from the limits that do not depend on the inner one."""
    suffix = "_outer" if outer else ""
    constraints = {i: c for i, c in enumerate(split["constraints"])
                   if bool(c.get("outer")) == outer}
    out = [f"@{jit}", f"def admissible{suffix}({', '.join(interval_args)}):"]
    add = out.append
    for i in constraints:
        for j in (0, 1):
            add(f"    f{j}_{i} = numpy.isfinite(b{j}_{i})")
            add(f"    a{j}_{i} = b{j}_{i} if f{j}_{i} else 0.0")
            add(f"    t{j}_{i} = 1e-6 * (1.0 + abs(a{j}_{i}))")
    for j in (0, 1):
        add("    " + call("bounds" + suffix,
                          {c["bound"]: f"a{j}_{i}" for i, c in constraints.items()},
                          [f"e{j}_{i}" for i in constraints]))
    for i in constraints:
        for j in (0, 1):
            add(f"    p{j}_{i} = e{j}_{i} if numpy.isfinite(e{j}_{i}) else 0.0")
    for j in (0, 1):
        add("    " + call("values" + suffix, {c["control"]: f"p{j}_{i}"
                                              for i, c in constraints.items()},
                          [f"y{j}_{i}" for i in constraints]))
    add("    lo = -numpy.inf")
    add("    hi = numpy.inf")
    add("    lo_by = -1")
    add("    hi_by = -1")
    for i in constraints:
        for j in (0, 1):
            add(f"    v{j} = f{j}_{i} and numpy.isfinite(e{j}_{i}) and "
                f"abs(y{j}_{i} - b{j}_{i}) <= t{j}_{i}")
        # the slope between the probes; where the variable has no value at one (beyond a
        # Newton loop's limits, compile/implicit), between the bounds the inverses reach
        add(f"    if numpy.isfinite(y0_{i}) and numpy.isfinite(y1_{i}):")
        add(f"        up = (y1_{i} - y0_{i}) * (p1_{i} - p0_{i}) >= 0.0")
        add("    else:")
        add(f"        up = (a1_{i} - a0_{i}) * (p1_{i} - p0_{i}) >= 0.0")
        add("    lower = -numpy.inf")
        add("    upper = numpy.inf")
        add("    if v0:")
        add(f"        if up:\n            lower = e0_{i}\n"
            f"        else:\n            upper = e0_{i}")
        add("    if v1:")
        add(f"        if up:\n            upper = min(upper, e1_{i})\n"
            f"        else:\n            lower = max(lower, e1_{i})")
        add(f"    if ((not v0) and f0_{i} and y0_{i} < b0_{i} - t0_{i}) or "
            f"((not v1) and f1_{i} and y1_{i} > b1_{i} + t1_{i}):")
        add("        lower = numpy.inf")
        add(f"    if c_on_{i}:")
        add(f"        if lower > lo:\n            lo = lower\n            lo_by = {i}")
        add(f"        if upper < hi:\n            hi = upper\n            hi_by = {i}")
    add("    return lo, hi, lo_by, hi_by")
    add("")
    if outer:
        return out
    items = [f"X[{k}, j]" for k in range(len(inputs))] + \
        [x for i in constraints for x in (f"LIM[{i}, 0, j]", f"LIM[{i}, 1, j]", f"ON[{i}, j]")]
    out += [
        "",
        f"@{jit}",
        "def admissible_array(X, LIM, ON):",
        "    m = LIM.shape[2]",
        "    lo = numpy.empty(m)",
        "    hi = numpy.empty(m)",
        "    lo_by = numpy.empty(m, numpy.int64)",
        "    hi_by = numpy.empty(m, numpy.int64)",
        "    for j in range(m):",
        f"        lo[j], hi[j], lo_by[j], hi_by[j] = admissible({', '.join(items)})",
        "    return lo, hi, lo_by, hi_by",
        "",
    ]
    return out


def _rate_check(add, call, rate_fn, L, control, indent):
    add(f"{indent}if not numpy.isfinite(cand):")
    add(f"{indent}    cand = lo")
    add(f"{indent}cand = min(max(cand, lo), hi)")
    add(indent + call(rate_fn, {control: "cand"}, ["r"]))
    add(f"{indent}if numpy.isfinite(r) and r < best_rate:")
    add(f"{indent}    best_rate = r")
    add(f"{indent}    best = cand")


_LOADED: dict[str, object] = {}


def run_kernel(module, arrays: dict, n: int, workers: int | None = None) -> None:
    """Run the kernel on chunks of designs in threads (it releases the GIL).

    Every array is passed C-contiguous so that one compiled specialisation serves all."""
    # HESS_THREADS caps the threads, e.g. at 1 in a Dask worker that is itself one of many
    cap = int(os.environ.get("HESS_THREADS") or os.cpu_count() or 1)
    workers = workers or min(cap, max(1, n // 8))
    edges = np.linspace(0, n, workers + 1).astype(int)

    keep = bool(arrays["KEEP"])
    traces = arrays["TR"]

    def part(a, b):
        sl = slice(a, b)
        tr = np.zeros((traces.shape[0], traces.shape[1], b - a)) if keep else traces.copy()
        s0 = np.ascontiguousarray(arrays["S0"][sl])
        tot = np.ascontiguousarray(arrays["TOT"][sl])
        fail = np.ascontiguousarray(arrays["FAIL"][sl])
        module.kernel(np.ascontiguousarray(arrays["PAR"][sl]), s0,
                      np.ascontiguousarray(arrays["EX"][sl]),
                      np.ascontiguousarray(arrays["LIM"][:, :, sl]),
                      np.ascontiguousarray(arrays["PEM"][:, sl]), arrays["DT"],
                      np.ascontiguousarray(arrays["LAM"][sl]), keep, tot, tr, fail)
        arrays["S0"][sl] = s0
        arrays["TOT"][sl] = tot
        arrays["FAIL"][sl] = fail
        if keep:
            traces[:, :, sl] = tr

    if workers == 1:
        part(0, n)
        return
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(lambda ab: part(*ab), zip(edges[:-1], edges[1:], strict=True)))


def load_kernel(source: str):
    """Import the kernel module from the cache folder (numba caches its machine code there)."""
    digest = hashlib.sha256(source.encode()).hexdigest()[:24]
    if digest in _LOADED:
        return _LOADED[digest]
    folder = cache.cache_dir() / "kernels"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"hess_kernel_{digest}.py"
    if not path.exists() or path.read_text(encoding="utf-8") != source:
        # a unique temporary name: two processes (Dask workers, test workers) may write the
        # same kernel at once, and each rename is atomic
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=path.stem, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(source)
        os.replace(tmp, path)
    name = f"hess_kernel_{digest}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _LOADED[digest] = module
    return module
