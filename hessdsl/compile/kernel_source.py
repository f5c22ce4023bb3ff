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
   own interval (``nested_step``);
3. the forward model at that control, bookkeeping, and the state update.

hessdsl.solve.kernel writes the module source to the cache folder and imports it from there,
so numba's own cache makes a second run start without recompiling.
"""

from __future__ import annotations

from hessdsl.compile.kernel_admissible import admissible_source
from hessdsl.compile.kernel_parts import (
    OUTER_SCAN,
    STORE_TRACES,
    Names,
    absent_value,
    costates,
    interval_inputs,
    leaf,
    parameter_names,
    total_names,
    trace_names,
)
from hessdsl.compile.kernel_steps import circuit_step, nested_step, split_step
from hessdsl.compile.names import DT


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
    L = Names()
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
        circuit_step(add, call, L, split, contract)
    else:
        if len(controls) == 1:
            split_step(add, call, L, split, contract, objective.key, interval_args[False],
                        numeric)
        else:
            nested_step(add, call, L, split, contract, objective.key, interval_args, numeric)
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
        header += admissible_source(split, L, call, inputs[False], interval_args[False], jit)
    if len(controls) == 2:
        header += admissible_source(split, L, call, inputs[True], interval_args[True], jit,
                                     outer=True)
    # no parfor: threads over design chunks (nogil) parallelise at a third of the compile time
    header.append(f"@{jit}")
    header.append("def kernel(PAR, S0, EX, LIM, PEM, DT, LAM, KEEP, TOT, TR, FAIL):")
    return "\n".join(header + body) + "\n"
