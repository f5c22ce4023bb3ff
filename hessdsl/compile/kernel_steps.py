"""The generated code of one time step: one control (``split_step``), two nested controls
(``nested_step``) and a circuit without a control (``circuit_step``)."""

from __future__ import annotations

from hessdsl.compile.kernel_parts import (
    FAIL,
    GOLDEN,
    INTERVAL_TOLERANCE,
    NEWTON_TOLERANCE,
    OUTER_ITERATIONS,
    OUTER_SCAN,
    interior_minimiser,
    interval_source,
    minimise,
    record_failure,
    rest_calls,
    rest_sets,
    single_condition,
)


def split_step(add, call, L, split: dict, contract, objective: str,
                interval_args: list[str], numeric: bool, interior: bool = True) -> None:
    """Steps 1 and 2 of one time step with one control: the admissible interval and the
    minimiser; an empty interval makes the design infeasible at this step. Where the rate's
    minimum over its whole domain meets every limit (kernel_parts.interior_minimiser), that
    is the step's control and the interval is computed only for the traces (``interior``
    False: every step computes the interval, as a check and a baseline of that shortcut)."""
    control = contract.controls[0]
    rests = rest_calls(split, "rest", [[j] for j in rest_sets(split)["rest"]])
    single = single_condition(rests)
    general = add
    if interior and not numeric and \
            interior_minimiser(add, call, split, control, objective, single):
        add("            if inside:")
        add(f"                {L[control]} = ibest")
        add("                if KEEP:")
        add(f"                    lo, hi, lo_by, hi_by = admissible({', '.join(interval_args)})")
        add("                    if hi < lo:")
        add("                        hi = lo")
        add("                else:")
        add("                    lo = ibest")
        add("                    hi = ibest")
        add("            else:")

        def general(line: str) -> None:
            add("\n".join("    " + part for part in line.split("\n")))

    interval_source(general, call, L, contract, "admissible", interval_args, rests, "")
    record_failure(general, "lo", "hi", "lo_by", "hi_by", 0)
    general("            if hi < lo:")
    general("                hi = lo")
    general("            if single:")
    general("                lo = fixed")
    general("                hi = fixed")
    minimise(general, call, L, split, control, objective, numeric)


def nested_step(add, call, L, split: dict, contract, objective: str,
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
    sets = rest_sets(split)
    interval_source(add, call, L, contract, "admissible_outer", interval_args[True],
                    rest_calls(split, "rest_outer", [[j] for j in sets["rest_outer"]]) +
                    rest_calls(split, "rest_pairs", sets["rest_pairs"]), "1")
    record_failure(add, "lo1", "hi1", "lo1_by", "hi1_by", 0)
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
    add("                        if math.isfinite(p) and math.isfinite(q) and "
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

    interval_source(shifted, call, L, contract, "admissible", interval_args[False],
                    rest_calls(split, "rest", [[j] for j in sets["rest"]]), "")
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
    minimise(shifted, call, L, split, inner, objective, numeric)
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
    record_failure(add, "g_lo", "g_hi", "g_lo_by", "g_hi_by", 1, "i_best < 0")
    add("            if i_best < 0:")
    add("                u1_best = g_u1")
    add("                u2_best = g_lo")
    add("                lo2_best = g_lo")
    add("                hi2_best = max(g_hi, g_lo)")
    add(f"            {L[outer]} = u1_best")
    add(f"            {L[inner]} = u2_best")
    add("            lo = lo2_best")
    add("            hi = hi2_best")


def circuit_step(add, call, L, split: dict, contract) -> None:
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
            f"(y{i} if math.isfinite(y{i}) else numpy.inf)")
