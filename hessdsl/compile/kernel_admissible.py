"""The generated admissible interval of the control: every limit inverted and checked."""

from __future__ import annotations


def admissible_source(split: dict, L, call, inputs: list[str], interval_args: list[str],
                       jit: str, outer: bool = False) -> list[str]:
    """``admissible``: [lo, hi] of the control at one point and the limits that set them,
    from every limit of the topology. Each limit's two bounds are inverted (``bounds``) and
    checked against the variable itself (``values``, or ``reached`` where the compiler
    composed the two: compile/reached); a bound the branch never reaches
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
            add(f"    f{j}_{i} = math.isfinite(b{j}_{i})")
            add(f"    a{j}_{i} = b{j}_{i} if f{j}_{i} else 0.0")
            add(f"    t{j}_{i} = 1e-6 * (1.0 + abs(a{j}_{i}))")
    for j in (0, 1):
        add("    " + call("bounds" + suffix,
                          {c["bound"]: f"a{j}_{i}" for i, c in constraints.items()},
                          [f"e{j}_{i}" for i in constraints]))
    for i in constraints:
        for j in (0, 1):
            add(f"    p{j}_{i} = e{j}_{i} if math.isfinite(e{j}_{i}) else 0.0")
    _values(add, call, L, split, constraints, suffix)
    add("    lo = -numpy.inf")
    add("    hi = numpy.inf")
    add("    lo_by = -1")
    add("    hi_by = -1")
    for i in constraints:
        for j in (0, 1):
            add(f"    v{j} = f{j}_{i} and math.isfinite(e{j}_{i}) and "
                f"abs(y{j}_{i} - b{j}_{i}) <= t{j}_{i}")
        # the slope between the probes; where the variable has no value at one (beyond a
        # Newton loop's limits, compile/implicit), between the bounds the inverses reach
        add(f"    if math.isfinite(y0_{i}) and math.isfinite(y1_{i}):")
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


def _values(add, call, L, split: dict, constraints: dict, suffix: str) -> None:
    """``y{j}_{i}``: each limited variable at the control its inverse found for bound j
    (where it found none, at control 0). From ``reached`` where the compiler composed the
    inverse with the variable, else from ``values`` at that control, which also serves a
    composed limit where the inverse found no control or a known is not finite (a state
    that diverged: an infinite resistance the composition cancelled would pass the check,
    where the forward value is not a number)."""
    direct = {int(n.split("#")[1]) for n in split["outputs"].get("reached" + suffix, [])}
    direct &= set(constraints)
    if not direct:
        for j in (0, 1):
            add("    " + _call_values(call, constraints, suffix, direct, j))
        return
    for j in (0, 1):
        add("    " + call("reached" + suffix,
                          {constraints[i]["bound"]: f"a{j}_{i}" for i in direct},
                          [f"y{j}_{i}" for i in sorted(direct)]))
    own = {c[k] for c in constraints.values() for k in ("bound", "control")}
    knowns = [L[a] for a in dict.fromkeys(split["args"]["values" + suffix] +
                                          split["args"]["reached" + suffix]) if a not in own]
    add(f"    known = {' and '.join(f'math.isfinite({x})' for x in knowns) or 'True'}")
    every = direct == set(constraints)  # then the forward values only where needed
    if every:
        found = " and ".join(f"math.isfinite(e{j}_{i})" for i in sorted(direct) for j in (0, 1))
        add(f"    if not (known and {found}):")
    indent = "        " if every else "    "
    for j in (0, 1):
        add(indent + _call_values(call, constraints, suffix, direct, j))
        for i in sorted(direct):
            add(f"{indent}y{j}_{i} = y{j}_{i} if known and math.isfinite(e{j}_{i}) "
                f"else w{j}_{i}")


def _call_values(call, constraints: dict, suffix: str, direct: set, j: int) -> str:
    """``values`` at the controls of bound j: into ``y`` for the limits without a composed
    check, ``w`` for those with one."""
    return call("values" + suffix, {c["control"]: f"p{j}_{i}" for i, c in constraints.items()},
                [f"w{j}_{i}" if i in direct else f"y{j}_{i}" for i in constraints])
