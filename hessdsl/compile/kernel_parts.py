"""The pieces every generated kernel is built from: the names of its totals, traces and
arguments, and the generators of the admissible interval, the minimiser and the failure record
(hessdsl.compile.kernel_source assembles them)."""

from __future__ import annotations

from hessdsl.compile.names import DT, lam_name

STORE_TOTALS = ("E_ec", "E_t", "E_loss", "E_abs", "SoC0", "SoC", "delta", "T_peak")
CONVERTER_TOTALS = ("E_loss", "E_abs")
STORE_TRACES = {"P": "P", "I": "I", "V": "V", "SoC": "SoC", "T": "T", "delta": "ageing"}
# the first step with an empty admissible set: its interval, the limits that set it and the
# control it is of (with two controls: 0 the outer, 1 the inner); a state gone non-finite
FAIL = ("step", "lo", "hi", "lo_by", "hi_by", "nan_step", "nan_state", "control")
INTERVAL_TOLERANCE = 1e-9
# how far inside its limits (relative) the interior minimiser's control must be
LIMIT_MARGIN = 1e-9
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


class Names(dict):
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


def rest_sets(split: dict) -> dict[str, list]:
    """Which stores each rest function covers (code cached before two controls: all, rest)."""
    return split.get("rests") or {"rest": list(range(len(split["outputs"]["rest"])))}


def rest_calls(split: dict, fname: str, sets: list[list[int]]) -> list:
    """(function, [(output name, condition)]) of the rest function ``fname``: the control at
    which every store of a set carries no power, and when it applies (none of them exists)."""
    tags = ["_".join(str(j) for j in g) for g in sets]
    return [(fname, [(f"rest_{t}", " and ".join(f"not on_{j}" for j in g))
                     for t, g in zip(tags, sets, strict=True)])] if sets else []


def single_condition(rests: list) -> str:
    """When a store of ``rests`` does not exist (then it fixes the control)."""
    return " or ".join(f"({cond})" for _, outs in rests for _, cond in outs) or "False"


def interval_source(add, call, L, contract, fname: str, interval_args: list[str],
                    rests: list, x: str) -> None:
    """lo{x}, hi{x} (and the limits that set them, lo{x}_by, hi{x}_by) from ``fname``; where a
    store of ``rests`` does not exist it carries no power: it fixes the control (fixed{x},
    single{x}), and the control must meet the other stores' limits there."""
    lo, hi, lo_by, hi_by = f"lo{x}", f"hi{x}", f"lo{x}_by", f"hi{x}_by"
    fixed, single = f"fixed{x}", f"single{x}"
    add(f"            {lo}, {hi}, {lo_by}, {hi_by} = {fname}({', '.join(interval_args)})")
    add(f"            tol = {INTERVAL_TOLERANCE} * (1.0 + abs({L[contract.demand]}))")
    add(f"            {single} = {single_condition(rests)}")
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


def record_failure(add, lo: str, hi: str, lo_by: str, hi_by: str, control: int,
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


def minimise(add, call, L, split: dict, control: str, objective: str, numeric: bool) -> None:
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
        add("            last = numpy.nan")
        add("            zero = False")
        add(f"            for cand in ({', '.join(cands)},):")
        _rate_check(add, call, f"rate_{objective}", L, control, "                ", True)
    else:
        _newton_minimiser(add, call, L, control, objective, n_pos, n_neg)
    add(f"            {L[control]} = best")


def interior_minimiser(add, call, split: dict, control: str, objective: str,
                       single: str) -> bool:
    """Where the rate is convex (``convex_<objective>``; compile/convexity) and both sides
    have closed-form minimisers: ``inside``, whether the least rate over the rate's whole
    domain is at a control that meets every limit, and that control, ``ibest``; then it is
    the minimum over the admissible interval too, and the step needs neither the interval
    nor its ends' rates. The candidates are each side's stationary points (not those at the
    rate's domain's ends) and the kink; that the least of them is the domain's minimum is
    checked by the slopes just beside it (convex: falling before, rising after); a candidate
    at the domain's end (no slope beyond it) or beyond a limit (``limits``: the limited
    variables there) leaves ``inside`` False, and the step takes the general minimiser.
    False where there is no such minimiser to write."""
    if f"convex_{objective}" not in split["args"] or objective not in split["closed_form"] or \
            (split["constraints"] and "limits" not in split["args"]):
        return False
    pos = split["outputs"][f"stationary_{objective}_pos"]
    neg = split["outputs"][f"stationary_{objective}_neg"]
    add("            inside = False")
    add(f"            if not ({single}):")
    add("                " + call(f"convex_{objective}", None, ["convex"]))
    add("                if convex > 0.5:")
    ind = "                    "
    add(ind + call(f"stationary_{objective}_pos", None, [f"sp{i}" for i in range(len(pos))]))
    add(ind + call(f"stationary_{objective}_neg", None, [f"sn{i}" for i in range(len(neg))]))
    # the domain's ends (objective_code: end_<i>) are no interior minimum
    cands = [f"max(sp{i}, 0.0)" for i, n in enumerate(pos) if not n.startswith("end_")] + \
        [f"min(sn{i}, 0.0)" for i, n in enumerate(neg) if not n.startswith("end_")] + ["0.0"]
    add(ind + "ibest = numpy.nan")
    add(ind + "irate = numpy.inf")
    add(ind + "last = numpy.nan")
    add(ind + "zero = False")
    add(ind + f"for cand in ({', '.join(cands)},):")
    _skip_compared(add, ind + "    ", "not math.isfinite(cand)")
    _keep_least(add, call, f"rate_{objective}", control, ind + "    ", "ibest", "irate")
    add(ind + "if math.isfinite(ibest):")
    add(ind + f"    idelta = {NEWTON_TOLERANCE} * (1.0 + abs(ibest))")
    add(ind + "    " + call(f"drate_{objective}", {control: "ibest - idelta"}, ["ga"]))
    add(ind + "    " + call(f"drate_{objective}", {control: "ibest + idelta"}, ["gb"]))
    add(ind + "    if ga <= 0.0 and gb >= 0.0:")
    limits = split["constraints"]
    if limits:
        add(ind + "        " + call("limits", {control: "ibest"},
                                    [f"iy_{i}" for i in range(len(limits))]))
    # inside each limit by a margin: the interval's inverses round otherwise than ``limits``,
    # so a control within rounding of a bound is left to the general minimiser (which may
    # clip it to the interval's end)
    meets = " and ".join(
        f"((not c_on_{i}) or (b0_{i} + {LIMIT_MARGIN} * (1.0 + abs(b0_{i})) <= iy_{i} and "
        f"iy_{i} <= b1_{i} - {LIMIT_MARGIN} * (1.0 + abs(b1_{i}))))" for i in range(len(limits)))
    add(ind + f"        inside = {meets or 'True'}")
    return True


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
    compiled ``bounds``, ``values`` and ``reached`` (``_outer``: of the outer control) but
    the limits and the controls."""
    own = {c["bound"] for c in split["constraints"]} | \
        {c["control"] for c in split["constraints"]}
    suffix = "_outer" if outer else ""
    names = [a for f in ("bounds", "values", "reached") for a in split["args"].get(f + suffix, [])]
    return [a for a in dict.fromkeys(names) if a not in own]


def _rate_check(add, call, rate_fn, L, control, indent, in_loop: bool = False):
    """Compare the rate at ``cand`` (clipped to [lo, hi]) with the best so far. In a loop
    over candidates, one equal to the last compared, to the best or to 0 once compared has
    the same rate and is skipped (the clipped roots are often the interval's ends or 0: the
    paper study's energy kernel compared 0 about three times a step)."""
    add(f"{indent}if not math.isfinite(cand):")
    add(f"{indent}    cand = lo")
    add(f"{indent}cand = min(max(cand, lo), hi)")
    if in_loop:
        _skip_compared(add, indent, "(cand == best and best_rate < numpy.inf)")
    _keep_least(add, call, rate_fn, control, indent, "best", "best_rate")


def _skip_compared(add, indent: str, also: str) -> None:
    """In a loop over candidates: skip ``cand`` where it equals the last one compared or 0
    once compared (the same control has the same rate), or where ``also`` holds."""
    add(f"{indent}if cand == last or {also} or (zero and cand == 0.0):")
    add(f"{indent}    continue")
    add(f"{indent}last = cand")
    add(f"{indent}zero = zero or cand == 0.0")


def _keep_least(add, call, rate_fn: str, control: str, indent: str, best: str,
                best_rate: str) -> None:
    """The rate at ``cand``; ``cand`` becomes ``best`` where its rate is finite and less."""
    add(indent + call(rate_fn, {control: "cand"}, ["r"]))
    add(f"{indent}if math.isfinite(r) and r < {best_rate}:")
    add(f"{indent}    {best_rate} = r")
    add(f"{indent}    {best} = cand")
