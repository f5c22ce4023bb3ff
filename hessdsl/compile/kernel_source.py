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
3. the forward model at that control, the bookkeeping and the state update (``_advance``):
   the one step routine of every solver, in the kernel's time loop and in ``advance_array``,
   which the DP's forward pass runs with the controls it chose.

A kernel is up to four modules, each named by its source's digest: the admissible interval
with the functions it is built on (``interval_source``: the limits' inverses and checks), the
topology's other functions (``topology_source``: pre, forward, rest…), the objective's rate
and minimisers (``objective_source``), and the objective's kernel, which imports them. Every
objective of one generated code shares the first two (numba compiles them once: a second
objective compiles only its own rate, minimiser and loop), and an edit of a cell's or the
thermal equations that leaves the limits' inverses and the rate as they were leaves their
modules as they were: numba's cache serves their compiled code (about half of a kernel's
compile time), only the topology's functions and the kernel's loop compile again.
hessdsl.solve.kernel writes each source to the cache folder and imports it from there, so
numba's own cache makes a second run start without recompiling.
"""

from __future__ import annotations

import hashlib
import re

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

JIT = "numba.njit(cache=True, error_model='numpy', nogil=True)"
# compile/reached's values are only compared with their bounds, within 1e-6: a division by a
# value they share may multiply by its reciprocal (one division for both probes of a limit)
CHECK_JIT = "numba.njit(cache=True, error_model='numpy', nogil=True, fastmath={'arcp'})"
CHECKS = ("reached", "reached_outer")
# the generated functions the admissible interval calls: with it, the interval's own module
INTERVAL_FUNCTIONS = ("bounds", "values", "reached", "limits", "bounds_outer", "values_outer",
                      "reached_outer")
# the arguments of the kernel and of its step routine (hessdsl.solve.pmp.kernel_arrays fills
# them): arrays but D0, the column of PEM (the demand, steps x designs) of the first design, so
# that threads on chunks of designs share one demand array instead of copying theirs out
KERNEL_ARRAYS = ("PAR", "S", "EX", "LIM", "PEM", "D0", "DT", "LAM", "KEEP", "TOT", "TR",
                 "FAIL")
ARRAYS = ", ".join(KERNEL_ARRAYS)


class _Source:
    """What every generated function of one kernel shares: the names of the knowns and how
    to call a compiled function with them."""

    def __init__(self, split: dict, contract):
        self.split, self.contract = split, contract
        self.states = split["states"]
        self.params = [p for p in parameter_names(split, self.states)
                       if p not in (*contract.controls, contract.demand)]
        self.L = Names()
        self.totals = total_names(split, contract)
        self.index = {s.name: j for j, s in enumerate(contract.stores)}
        # pre is recomputed at a step's start only where it reads the step's inputs
        self.pre_reads_step = bool({DT, contract.demand} & set(split["args"]["pre"]))

    def call(self, fname, subs=None, out=None):
        L, split = self.L, self.split
        subs = subs or {}
        args = ", ".join(subs.get(a, L[a]) for a in split["args"][fname])
        outs = out if out is not None else [L[o] for o in split["outputs"][fname]]
        return f"({', '.join(outs)},) = {fname}({args})"

    def tot(self, name):
        return f"TOT[d, {self.totals.index(name)}]"

    def load(self, add, indent: str) -> None:
        """The design's parameters, states, stores, co-states and limits as locals."""
        L, split = self.L, self.split
        for j, p in enumerate(self.params):
            add(f"{indent}{L[p]} = PAR[d, {j}]")
        for j, s in enumerate(self.states):
            add(f"{indent}{L[s]} = S[d, {j}]")
        for j in range(len(self.contract.stores)):
            add(f"{indent}on_{j} = EX[d, {j}]")
        for j, lam in enumerate(costates(split)):
            add(f"{indent}{L[lam]} = LAM[d, {j}]")
        for i, c in enumerate(split["constraints"]):
            add(f"{indent}b0_{i} = LIM[{i}, 0, d]")
            add(f"{indent}b1_{i} = LIM[{i}, 1, d]")
            gate = f"on_{self.index[c['store']]}" if c["store"] else "True"
            add(f"{indent}c_on_{i} = {gate}")

    def interval(self) -> tuple[dict, dict]:
        """Per interval (the only or inner control's: False; the outer's: True) the names
        it depends on, and the arguments of its ``admissible`` function (those names' locals,
        then each limit's bounds and whether it applies)."""
        inputs = {outer: interval_inputs(self.split, outer) for outer in (False, True)}
        args = {outer: [self.L[a] for a in inputs[outer]] +
                [f"{x}_{i}" for i, c in enumerate(self.split["constraints"])
                 if bool(c.get("outer")) == outer for x in ("b0", "b1", "c_on")]
                for outer in (False, True)}
        return inputs, args

    def step_inputs(self, add, indent: str, k: str) -> None:
        add(f"{indent}{self.L[self.contract.demand]} = PEM[{k}, D0 + d]")
        add(f"{indent}{self.L[DT]} = DT[{k}]")


def module_name(source: str) -> str:
    """The name a generated module is imported under: its source's digest (one source, one
    file in the cache folder, one name)."""
    return f"hess_kernel_{hashlib.sha256(source.encode()).hexdigest()[:24]}"


def kernel_sources(split: dict, contract, objective, numeric: bool = False,
                   interior: bool = True) -> tuple[str, ...]:
    """Python sources of the modules of a kernel (numba-compiled on import), in the order
    they load: the admissible interval's (``interval_source``; none without a control), the
    topology's (``topology_source``; every objective of one code shares both, and numba's
    cache compiles them once), the objective's functions (``objective_source``; none where
    it has none) and the kernel of ``objective`` (hessdsl.compile.objectives.Objective),
    which imports them: each objective compiles only the code it runs. ``numeric`` uses the
    numeric minimiser even where a closed form exists, started from the middle of each side
    (a check of the closed forms); ``interior`` False leaves out the interior minimiser
    (kernel_steps.split_step: a check of it, and the baseline of its benchmark)."""
    interval = interval_source(split, contract)
    topology = topology_source(split, contract)
    src = _Source(split, contract)
    L, call, controls = src.L, src.call, contract.controls
    inputs, interval_args = src.interval()
    body: list[str] = []
    add = body.append
    add("    D = PAR.shape[0]")
    add("    N = PEM.shape[0]")
    add("    for d in range(D):")
    src.load(add, "        ")
    if len(controls) == 2:
        add(f"        SU = numpy.empty({2 * OUTER_SCAN})")
    src.step_inputs(add, "        ", "0")
    add("        " + call("pre"))
    add("        failed = False")
    add("        for k in range(N):")
    src.step_inputs(add, "            ", "k")
    add("            dt = DT[k]")
    if src.pre_reads_step:
        add("            " + call("pre"))
    if len(controls) == 1:
        split_step(add, call, L, split, contract, objective.key, interval_args[False], numeric,
                   interior)
    elif len(controls) == 2:
        nested_step(add, call, L, split, contract, objective.key, interval_args, numeric)
    ends = (("lo1", "hi1"), ("lo", "hi"))[-len(controls):] if controls else ()
    _advance(src, add, [x for c, (lo, hi) in zip(controls, ends, strict=True)
                        for x in (L[c], lo, hi)])
    own = split["objective_functions"]
    limits = _interval_functions(split, contract)
    objective_module = objective_source(split)
    shares = [(interval, [*limits, *_admissible_names(contract), "INTERVAL_INPUTS"]),
              (topology, [f for f in split["args"] if f not in own and f not in limits]),
              (objective_module, own)]
    modules = tuple(source for source, _ in shares if source)
    header = [
        '"""Generated by hessdsl: the power-split kernel of one objective. Do not edit."""',
        *MODULE_IMPORTS,
        *(f"from {module_name(source)} import {', '.join(names)}"
          for source, names in shares if source),
    ]
    header.append("")
    header.append(f"PARAMETERS = {src.params!r}")
    header.append(f"STATES = {src.states!r}")
    header.append(f"TOTALS = {src.totals!r}")
    header.append(f"TRACES = {trace_names(contract)!r}")
    header.append("")
    header += _advance_array_source(src)
    # no parfor: threads over design chunks (nogil) parallelise at a third of the compile time
    header.append(f"@{JIT}")
    header.append(f"def kernel({ARRAYS}):")
    return (*modules, "\n".join(header + body) + "\n")


# the imports every generated module starts with (the kernels, the vehicle's loop)
MODULE_IMPORTS = ["import math", "", "import numba", "import numpy", ""]


def _admissible_names(contract) -> list[str]:
    controls = contract.controls
    return (["admissible", "admissible_array"] if controls else []) + \
        (["admissible_outer"] if len(controls) == 2 else [])


def _interval_functions(split: dict, contract) -> list[str]:
    """The generated functions the admissible interval calls (none without a control: the
    kernel then checks its limits on the circuit itself, with ``values``)."""
    return [f for f in INTERVAL_FUNCTIONS if f in split["args"]] if contract.controls else []


def interval_source(split: dict, contract) -> str:
    """The admissible interval's module (empty without a control): the limits' inverses and
    checks (``bounds``, ``values``, ``reached``, with what of the topology's source they
    read) and ``admissible`` built on them."""
    controls = contract.controls
    if not controls:
        return ""
    src = _Source(split, contract)
    inputs, interval_args = src.interval()
    limits = _interval_functions(split, contract)
    lines = ['"""Generated by hessdsl: the admissible interval of one topology. Do not edit."""',
             *MODULE_IMPORTS, _needed(split["topology_source"], limits)]
    lines += [f"{fname} = {CHECK_JIT if fname in CHECKS else JIT}({fname})" for fname in limits]
    lines.append("")
    lines.append(f"INTERVAL_INPUTS = {inputs[False]!r}")
    lines.append("")
    lines += admissible_source(split, src.L, src.call, inputs[False], interval_args[False], JIT)
    if len(controls) == 2:
        lines += admissible_source(split, src.L, src.call, inputs[True], interval_args[True],
                                   JIT, outer=True)
    return "\n".join(lines) + "\n"


def topology_source(split: dict, contract) -> str:
    """The topology's module: its generated functions but the interval's (``pre``,
    ``forward``, ``rest``…: what no objective changes), which every objective's kernel
    imports."""
    own = split["objective_functions"]
    limits = _interval_functions(split, contract)
    functions = [f for f in split["args"] if f not in own and f not in limits]
    lines = ['"""Generated by hessdsl: the functions of one topology. Do not edit."""',
             *MODULE_IMPORTS, _needed(split["topology_source"], functions)]
    lines += [f"{fname} = {CHECK_JIT if fname in CHECKS else JIT}({fname})"
              for fname in functions]
    return "\n".join(lines) + "\n"


def objective_source(split: dict) -> str:
    """The objective's module (empty where it has no functions of its own): its rate and
    the rate's minimisers (``rate_*``, ``stationary_*``, ``newton_*``…), which read no other
    generated function: an edit of the topology that leaves them as they were leaves their
    compiled code in numba's cache."""
    own = split["objective_functions"]
    if not own:
        return ""
    return "\n".join(['"""Generated by hessdsl: the rate of one objective. Do not edit."""',
                      *MODULE_IMPORTS, split["objective_source"], "",
                      *(f"{fname} = {JIT}({fname})" for fname in own)]) + "\n"


def _needed(source: str, roots: list[str]) -> str:
    """The top-level statements of ``source`` that define ``roots`` and what they read from
    the module (a table's arrays and its interpolation, a Newton block's function), as
    written and in their order: a module of some of a source's functions whose text changes
    only where theirs does. Read as text, not parsed: the generator writes every statement
    at the top level on its lines from column 0 on and a function's body indented, and this
    runs on every run (parsing the paper's topology takes 10 ms, twice per pair, against
    0.4 ms for this; and CPython 3.11's parser is not safe to run in two threads at once, as
    the TUI's worker and its screen do). A top-level line it does not recognise is kept in
    every module."""
    blocks: list[list] = []  # [the name the statement defines (None: not known), its text]
    for line in source.splitlines(keepends=True):
        if blocks and line[:1] in (" ", "\t", "\n", "\r"):
            blocks[-1][1] += line
        else:
            found = _DEFINES.match(line)
            blocks.append([found and (found.group(1) or found.group(2)), line])
    defining: dict[str, list[int]] = {}
    for i, (name, _) in enumerate(blocks):
        defining.setdefault(name, []).append(i)
    keep = set(defining.get(None, []))
    todo, seen = list(roots), set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for i in defining.get(name, []):
            keep.add(i)
            todo += [n for n in _IDENTIFIER.findall(blocks[i][1]) if n in defining]
    return "".join(blocks[i][1] for i in sorted(keep))


_DEFINES = re.compile(r"(?:def ([A-Za-z_]\w*)\(|([A-Za-z_]\w*) = )")
_IDENTIFIER = re.compile(r"[A-Za-z_]\w*")


def _advance(src: _Source, add, chosen: list[str]) -> None:
    """Step k of design d at the chosen controls (each with its admissible interval, for the
    traces), from the pre outputs at the step's start: the forward model (a topology without
    a control: its circuit, checked against its limits), the totals, the traces, the
    explicit Euler update of the states (also into S), and the pre outputs at the new states.
    The one step routine: written into the kernel's time loop and into ``advance_array``,
    the DP's forward pass (a call instead costs a third of the kernel's time)."""
    L, call, split, contract, tot = src.L, src.call, src.split, src.contract, src.tot
    stores, controls = contract.stores, contract.controls
    for c, u in zip(controls, chosen[::3], strict=True):
        if L[c] != u:
            add(f"            {L[c]} = {u}")
    add("            if k == 0:")
    for j, st in enumerate(stores):
        add(f"                {tot('SoC0_' + st.name)} = {L[st.var('SoC')]} if on_{j} else 0.0")
        add(f"                {tot('T_peak_' + st.name)} = {L[st.var('T')]} if on_{j} else 0.0")
    if controls:
        add("            " + call("forward"))
    else:
        circuit_step(add, call, L, split, contract)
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
    for j, c in enumerate(controls):
        trace_src.update({leaf(c): L[c], f"{leaf(c)}_min": chosen[3 * j + 1],
                          f"{leaf(c)}_max": chosen[3 * j + 2]})
    for j, st in enumerate(stores):
        for t, member in STORE_TRACES.items():
            absent = "0.0" if absent_value(f"{t}_") == 0.0 else "numpy.nan"
            trace_src[f"{t}_{st.name}"] = f"{L[st.var(member)]} if on_{j} else {absent}"
    for t, name in enumerate(trace_names(contract)):
        add(f"                TR[{t}, k, d] = {trace_src[name]}")
    gates = []
    for j, s in enumerate(src.states):
        owner = contract.store_of(s)
        gates.append(f"on_{src.index[owner.name]}" if owner else "True")
        add(f"            if {gates[j]}:")
        add(f"                {L[s]} = {L[s]} + dt * {L['der(' + s + ')']}")
        add(f"            S[d, {j}] = {L[s]}")
    # the first state (in order) that is no longer finite, at the first step one is not: one
    # check per step, not one conditional store per state (a tenth of the vectorised kernel)
    if src.states:
        add("            bad = -1")
    for j in reversed(range(len(src.states))):
        add(f"            if {gates[j]} and not math.isfinite({L[src.states[j]]}):")
        add(f"                bad = {j}")
    if src.states:
        add("            if FAIL[d, 5] < 0 and bad >= 0:")
        add("                FAIL[d, 5] = k")
        add("                FAIL[d, 6] = bad")
    add("            " + call("pre"))
    for j, st in enumerate(stores):
        peak = tot("T_peak_" + st.name)
        add(f"            if on_{j} and {L[st.var('T')]} > {peak}:")
        add(f"                {peak} = {L[st.var('T')]}")
    add("            if k == N - 1:")
    for j, st in enumerate(stores):
        add(f"                if on_{j}:")
        add(f"                    {tot('SoC_' + st.name)} = {L[st.var('SoC')]}")
        add(f"                    {tot('delta_' + st.name)} = {L[st.var('ageing')]}")


def _advance_array_source(src: _Source) -> list[str]:
    """``advance_array``: step k of every design at the controls U (controls, designs) with
    intervals LO, HI, as the DP's forward pass runs it."""
    out = [f"@{JIT}", f"def advance_array(k, U, LO, HI, {ARRAYS}):",
           "    N = PEM.shape[0]",
           "    dt = DT[k]",
           "    for d in range(PAR.shape[0]):"]
    add = out.append

    def shifted(line: str) -> None:  # the step as the kernel's time loop holds it
        add(line[4:])

    src.load(add, "        ")
    src.step_inputs(add, "        ", "k")
    add("        " + src.call("pre"))
    _advance(src, shifted, [f"{a}[{j}, d]" for j in range(len(src.contract.controls))
                            for a in ("U", "LO", "HI")])
    add("")
    return out
