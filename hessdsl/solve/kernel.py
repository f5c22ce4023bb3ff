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
3. the forward model at that control, bookkeeping, and the state update.

The module source is written to the cache folder and imported from there, so numba's own
cache makes a second run start without recompiling.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hessdsl.compile import cache
from hessdsl.compile.names import DT, LAM

TOTALS = ("E_ec_hp", "E_ec_he", "E_t_hp", "E_t_he", "E_loss_hp", "E_loss_he", "E_loss_dc",
          "E_he_abs", "SoC0_hp", "SoC0_he", "SoC_hp", "SoC_he", "delta_hp", "delta_he",
          "T_peak_hp", "T_peak_he")
TRACES = ("P_dc", "P_hp", "P_he", "I_hp", "I_he", "V_hp", "V_he", "SoC_hp", "SoC_he", "T_hp",
          "T_he", "delta_hp", "delta_he", "P_dc_min", "P_dc_max")
FAIL = ("step", "lo", "hi", "lo_by", "hi_by", "nan_step", "nan_state")
MINIMISERS = {"energy": "energy", "energy_cs": "energy", "tco": "tco"}  # per objective
INTERVAL_TOLERANCE = 1e-9
NEWTON_ITERATIONS = 40
# relative step at which Newton stops: the rate is flat there, so its error is ~1e-14
NEWTON_TOLERANCE = 1e-7


class _Names(dict):
    def __missing__(self, name):
        ident = f"x{len(self)}"
        self[name] = ident
        return ident


def absent_value(trace: str) -> float:
    """What a trace of a pack that does not exist (γ = 0 or 1) shows: no power and no current;
    its voltage, SoC, temperature and ageing are undefined (NaN: a gap in plots, not 0 K)."""
    return 0.0 if trace.startswith(("P_", "I_")) else float("nan")


def parameter_names(split: dict, states: list[str]) -> list[str]:
    """Every argument of the generated functions that is neither computed nor a state."""
    computed = {o for outs in split["outputs"].values() for o in outs}
    special = {DT, LAM} | {c["bound"] for c in split["constraints"]} | \
        {c["control"] for c in split["constraints"]}
    names = set()
    for fargs in split["args"].values():
        names |= set(fargs)
    return sorted(names - computed - set(states) - special)


def kernel_source(split: dict, topo: str, control: str, demand: str,
                  minimiser: str = "energy") -> str:
    """Python source of the kernel module (numba-compiled on import) for one ``minimiser``
    (see MINIMISERS): each objective compiles only the code it runs."""
    states = split["states"]
    params = parameter_names(split, states)
    params = [p for p in params if p not in (control, demand)]
    L = _Names()
    P = f"{topo}."
    constraints = split["constraints"]

    def call(fname, subs=None, out=None):
        subs = subs or {}
        args = ", ".join(subs.get(a, L[a]) for a in split["args"][fname])
        outs = out if out is not None else [L[o] for o in split["outputs"][fname]]
        return f"({', '.join(outs)},) = {fname}({args})"

    def pack_of(name):
        for b in ("hp", "he"):
            if name.startswith(f"{P}{b}."):
                return b
        return None

    inputs = interval_inputs(split)
    interval_args = [L[a] for a in inputs] + \
        [f"{x}_{i}" for i in range(len(constraints)) for x in ("b0", "b1", "c_on")]
    n_pos = len(split["outputs"]["stationary_pos"])
    n_neg = len(split["outputs"]["stationary_neg"])
    body: list[str] = []
    add = body.append
    add("    D = PAR.shape[0]")
    add("    N = PEM.shape[0]")
    add("    for d in range(D):")
    for j, p in enumerate(params):
        add(f"        {L[p]} = PAR[d, {j}]")
    for j, s in enumerate(states):
        add(f"        {L[s]} = S0[d, {j}]")
    add("        on_hp = EX[d, 0]")
    add("        on_he = EX[d, 1]")
    add(f"        {L[LAM]} = LAM[d]")
    for i in range(len(constraints)):
        add(f"        b0_{i} = LIM[{i}, 0, d]")
        add(f"        b1_{i} = LIM[{i}, 1, d]")
        pk = pack_of(constraints[i]["variable"])
        add(f"        c_on_{i} = {'on_' + pk if pk else 'True'}")
    add(f"        {L[demand]} = PEM[0, d]")
    add(f"        {L[DT]} = DT[0]")
    add("        " + call("pre"))
    for b in ("hp", "he"):
        add(f"        TOT[d, {TOTALS.index('SoC0_' + b)}] = "
            f"{L[P + b + '.cell.SoC']} if on_{b} else 0.0")
        add(f"        peak_{b} = {L[P + b + '.cell.T']} if on_{b} else 0.0")
    add("        failed = False")
    add("        for k in range(N):")
    add(f"            {L[demand]} = PEM[k, d]")
    add(f"            {L[DT]} = DT[k]")
    add("            dt = DT[k]")
    add("            " + call("pre"))
    # 1. admissible interval (the one rule, shared with the DP through admissible_array)
    add(f"            lo, hi, lo_by, hi_by = admissible({', '.join(interval_args)})")
    # a single pack carries everything: the control is fixed, and must meet that pack's limits
    add(f"            tol = {INTERVAL_TOLERANCE} * (1.0 + abs({L[demand]}))")
    add("            single = (not on_hp) or (not on_he)")
    add(f"            fixed = {L[demand]} if not on_hp else 0.0")
    add("            if single and (fixed < lo - tol or fixed > hi + tol) and lo <= hi + tol:")
    add("                if fixed < lo:")
    add("                    hi = fixed")
    add("                    hi_by = -1")
    add("                else:")
    add("                    lo = fixed")
    add("                    lo_by = -1")
    add("            if lo > hi + tol and not failed:")
    add("                failed = True")
    add("                FAIL[d, 0] = k")
    add("                FAIL[d, 1] = lo")
    add("                FAIL[d, 2] = hi")
    add("                FAIL[d, 3] = lo_by")
    add("                FAIL[d, 4] = hi_by")
    add("            if hi < lo:")
    add("                hi = lo")
    add("            if single:")
    add("                lo = fixed")
    add("                hi = fixed")
    # 2. the minimiser
    add("            pos_lo = max(lo, 0.0)")
    add("            pos_hi = max(pos_lo, hi)")
    add("            neg_hi = min(hi, 0.0)")
    add("            neg_lo = min(lo, neg_hi)")
    add("            best = lo")
    add("            best_rate = numpy.inf")
    add("            " + call("stationary_pos", None, [f"sp{i}" for i in range(n_pos)]))
    add("            " + call("stationary_neg", None, [f"sn{i}" for i in range(n_neg)]))
    if minimiser == "energy":
        cands = [f"min(max(sp{i}, pos_lo), pos_hi)" for i in range(n_pos)] + \
                [f"min(max(sn{i}, neg_lo), neg_hi)" for i in range(n_neg)] + \
                ["lo", "hi", "min(max(0.0, lo), hi)"]
        for c in cands:
            add(f"            cand = {c}")
            _rate_check(add, call, "rate_energy", L, control, "            ")
    else:
        _tco_minimiser(add, call, L, control, n_pos, n_neg)
    add(f"            {L[control]} = best")
    # 3. forward, bookkeeping, update
    add("            " + call("forward"))
    for b in ("hp", "he"):
        Ib, Vb, Vocb = L[f"{P}{b}.I"], L[f"{P}{b}.V"], L[f"{P}{b}.Voc"]
        add(f"            if on_{b}:")
        add(f"                TOT[d, {TOTALS.index('E_ec_' + b)}] += {Vocb} * {Ib} * dt")
        add(f"                TOT[d, {TOTALS.index('E_t_' + b)}] += {Vb} * {Ib} * dt")
        add(f"                TOT[d, {TOTALS.index('E_loss_' + b)}] += ({Vocb} - {Vb}) * {Ib} * dt")
    add("            if on_he:")
    add(f"                TOT[d, {TOTALS.index('E_loss_dc')}] += {L[P + 'dcdc.P_loss']} * dt")
    add(f"                TOT[d, {TOTALS.index('E_he_abs')}] += abs({L[P + 'dcdc.P_bat']}) * dt")
    add("            if KEEP:")
    trace_src = {"P_dc": L[control], "P_dc_min": "lo", "P_dc_max": "hi"}
    for b in ("hp", "he"):
        trace_src.update({f"P_{b}": L[f"{P}{b}.P"], f"I_{b}": L[f"{P}{b}.I"],
                          f"V_{b}": L[f"{P}{b}.V"], f"SoC_{b}": L[f"{P}{b}.cell.SoC"],
                          f"T_{b}": L[f"{P}{b}.cell.T"], f"delta_{b}": L[f"{P}{b}.cell.delta"]})
    for t, name in enumerate(TRACES):
        b = name.rsplit("_", 1)[-1]
        absent = "0.0" if absent_value(name) == 0.0 else "numpy.nan"
        gate = f" if on_{b} else {absent}" if b in ("hp", "he") and not name.startswith("P_dc") \
            else ""
        add(f"                TR[{t}, k, d] = {trace_src[name]}{gate}")
    for j, s in enumerate(states):
        b = pack_of(s)
        add(f"            if on_{b}:")
        add(f"                {L[s]} = {L[s]} + dt * {L['der(' + s + ')']}")
        add(f"                if FAIL[d, 5] < 0 and not numpy.isfinite({L[s]}):")
        add("                    FAIL[d, 5] = k")
        add(f"                    FAIL[d, 6] = {j}")
    add("            " + call("pre"))
    for b in ("hp", "he"):
        add(f"            if on_{b} and {L[P + b + '.cell.T']} > peak_{b}:")
        add(f"                peak_{b} = {L[P + b + '.cell.T']}")
    for j, s in enumerate(states):
        add(f"        S0[d, {j}] = {L[s]}")
    for b in ("hp", "he"):
        add(f"        if on_{b}:")
        add(f"            TOT[d, {TOTALS.index('SoC_' + b)}] = {L[P + b + '.cell.SoC']}")
        add(f"            TOT[d, {TOTALS.index('delta_' + b)}] = {L[P + b + '.cell.delta']}")
        add(f"        TOT[d, {TOTALS.index('T_peak_' + b)}] = peak_{b}")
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
    header.append(f"INTERVAL_INPUTS = {inputs!r}")
    header.append("")
    header += _admissible_source(split, L, call, inputs, interval_args, jit)
    # no parfor: threads over design chunks (nogil) parallelise at a third of the compile time
    header.append(f"@{jit}")
    header.append("def kernel(PAR, S0, EX, LIM, PEM, DT, LAM, KEEP, TOT, TR, FAIL):")
    return "\n".join(header + body) + "\n"


def _tco_minimiser(add, call, L, control, n_pos: int, n_neg: int) -> None:
    """The TCO rate's minimiser over [lo, hi]: convex on each side of the kink, so the
    minimiser is an end unless the slope changes sign inside; Newton starts from the energy
    objective's minimiser, which the ageing term only nudges.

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
        add("                " + call("drate_tco", {control: "na + ea"}, ["ga"]))
        add("                " + call("drate_tco", {control: "nb - eb"}, ["gb"]))
        add("            if ga < 0.0 and gb > 0.0:")
        add("                x = 0.5 * (na + nb)")
        for i in range(count):
            add(f"                if {prefix}{i} > na and {prefix}{i} < nb:")
            add(f"                    x = {prefix}{i}")
        add(f"                for _ in range({NEWTON_ITERATIONS}):")
        add("                    " + call("newton_tco", {control: "x"}, ["g", "h"]))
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
        _rate_check(add, call, "rate_tco", L, control, "                ")
    for c in ("lo", "hi", "min(max(0.0, lo), hi)"):
        add("            cand = " + c)
        _rate_check(add, call, "rate_tco", L, control, "            ")


def interval_inputs(split: dict) -> list[str]:
    """The knowns the admissible interval depends on (parameters, states, demand, step): the
    arguments of the compiled ``bounds`` and ``values`` but the limits and the controls."""
    own = {c["bound"] for c in split["constraints"]} | \
        {c["control"] for c in split["constraints"]}
    names = split["args"]["bounds"] + split["args"]["values"]
    return [a for a in dict.fromkeys(names) if a not in own]


def _admissible_source(split: dict, L, call, inputs: list[str], interval_args: list[str],
                       jit: str) -> list[str]:
    """``admissible``: [lo, hi] of the control at one point and the limits that set them,
    from every limit of the topology. Each limit's two bounds are inverted (``bounds``) and
    checked against the variable itself (``values``); a bound the branch never reaches
    leaves that side open, or closes it when the whole branch violates it. ``admissible_array``
    runs it over flat arrays (the DP's grid of states)."""
    constraints = split["constraints"]
    n = len(constraints)
    out = [f"@{jit}", f"def admissible({', '.join(interval_args)}):"]
    add = out.append
    for i in range(n):
        for j in (0, 1):
            add(f"    f{j}_{i} = numpy.isfinite(b{j}_{i})")
            add(f"    a{j}_{i} = b{j}_{i} if f{j}_{i} else 0.0")
            add(f"    t{j}_{i} = 1e-6 * (1.0 + abs(a{j}_{i}))")
    for j in (0, 1):
        add("    " + call("bounds", {c["bound"]: f"a{j}_{i}" for i, c in enumerate(constraints)},
                          [f"e{j}_{i}" for i in range(n)]))
    for i in range(n):
        for j in (0, 1):
            add(f"    p{j}_{i} = e{j}_{i} if numpy.isfinite(e{j}_{i}) else 0.0")
    for j in (0, 1):
        add("    " + call("values", {c["control"]: f"p{j}_{i}"
                                     for i, c in enumerate(constraints)},
                          [f"y{j}_{i}" for i in range(n)]))
    add("    lo = -numpy.inf")
    add("    hi = numpy.inf")
    add("    lo_by = -1")
    add("    hi_by = -1")
    for i in range(n):
        for j in (0, 1):
            add(f"    v{j} = f{j}_{i} and numpy.isfinite(e{j}_{i}) and "
                f"abs(y{j}_{i} - b{j}_{i}) <= t{j}_{i}")
        add(f"    up = (y1_{i} - y0_{i}) * (p1_{i} - p0_{i}) >= 0.0")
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
    items = [f"X[{k}, j]" for k in range(len(inputs))] + \
        [x for i in range(n) for x in (f"LIM[{i}, 0, j]", f"LIM[{i}, 1, j]", f"ON[{i}, j]")]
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
        tmp = path.with_suffix(".tmp")
        tmp.write_text(source, encoding="utf-8")
        tmp.replace(path)
    name = f"hess_kernel_{digest}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _LOADED[digest] = module
    return module
