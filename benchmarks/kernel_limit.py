"""The hardware limit issue 12 measures the generated kernel against: the paper study's energy
split written by hand for this one model, once with the design loop innermost (vectorised by
LLVM) and once as its scalar twin, next to the generated kernel in one process.

    python benchmarks/kernel_limit.py [--repeat 5]

The generated kernel runs as a run runs it (hessdsl.solve.kernel.run_kernel: the vectorised
kernel of hessdsl.solve.lanes where this processor has it, with the designs it marks solved
again by the scalar kernel; ``HESS_NO_LANES=1``: the scalar kernel alone). Not the product:
the physics of models/paper_study.hess (Tremblay cell with temperature, the
DC-DC converter, the paper's limits) is typed in here by its parameters' names, and only the
designs with both packs whose sizing holds are solved (the generated kernel too, for its
times: every one of them, none skipped as a repeat of another's inputs). What is computed
from a design's parameters alone (reciprocals, products) is computed once per design
(``derived``). The step (``step``), per design:

- the cell laws of both packs at the step's states (6 ``exp``: the temperature laws of Voc
  and R and the exponential zone);
- the energy rate's stationary point on each side of the converter's kink in closed form
  (the rate is convex there, so its minimiser is the positive side's, else the negative
  side's, else the kink) and the admissible interval in closed form (each pack's current
  bounded by its current, end-of-step SoC and voltage limits and its maximum-power point,
  mapped to power, through the converter): the minimiser clipped to the interval;
- the forward model at that control (2 square roots, the ageing rates' 2 ``exp``) and the
  explicit Euler step of the six states;

8 ``exp``, 2 square roots and 8 divisions in all. Both loops run that one function: the
scalar twin one design at a time through the cycle, the vectorised one a tile of designs
per time step, in one flat workspace with unsigned indices, every branch a select
(benchmarks/kernel_lanes.py's recipe) and ``exp`` a polynomial without a table or a branch
(``vexp``: not libm's rounding). It prints each one's time on one thread and on every core,
in ns per step and design, the generated kernel's on the same designs and its ratio to each,
and how far J_energy and the end states are from the generated kernel's.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hessdsl.solve.lanes import WIDTH, in_threads, tiled, untiled  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# what the step reads of one pack: design-only values computed once per design (derived)
PACK = ("Ns", "Np", "n", "inv_n", "inv_Np", "A", "B", "K", "inv_Q", "R25", "Tref", "inv_Tref",
        "V0", "aK", "aQ", "aR", "cR", "dV0dT", "mQ", "T_amb", "kappa", "heat", "age", "b_cy")
PACKS = ("hess.he", "hess.hp")
STATES = tuple(f"{p}.cell.{s}" for p in PACKS for s in ("T", "delta", "It"))
LIMITED = tuple(f"{p}.cell.{v}" for p in PACKS for v in ("I", "SoC", "V"))
# per pack: I_min, I_max, (1 - SoC_max)·Q, (1 - SoC_min)·Q, V_min, V_max
LIMITS = 2 * len(LIMITED)
INPUTS = 2 + 2 * len(PACK) + LIMITS  # eta, 1/eta, the packs, the limits
SLOTS = INPUTS + len(STATES) + 2  # + J_energy, infeasible


def derived(par: dict, lim: np.ndarray) -> np.ndarray:
    """Each design's inputs of the step (INPUTS columns) from the product's parameters (by
    name) and limits (LIMITED order, min and max): reciprocals and products of parameters
    computed here once, not at every step."""
    cols = [par["hess.dcdc.eta"], 1.0 / par["hess.dcdc.eta"]]
    for p in PACKS:
        def g(name, p=p):
            return par[f"{p}.{name}"]
        Q = g("cell.Q")
        n = g("Np") * g("Ns")
        cols += [g("Ns"), g("Np"), n, 1.0 / n, 1.0 / g("Np"), g("cell.A"), g("cell.B"),
                 g("cell.K"), 1.0 / Q, g("cell.R25"), g("cell.Tref"), 1.0 / g("cell.Tref"),
                 g("cell.V0"), g("cell.alphaK"), g("cell.alphaQ"), g("cell.alphaR"),
                 g("cell.cR"), g("cell.dV0dT"), g("cell.m") * Q, g("cell.T_amb"),
                 g("cell.kappa"), 1.0 / (g("cell.cp") * g("cell.mass")),
                 g("cell.a_cy") / (Q * (1.0 - g("cell.SoH_EoL"))), g("cell.b_cy")]
    for i, p in enumerate(PACKS):
        Q = par[f"{p}.cell.Q"]
        current, soc, volts = (lim[:, 6 * i + j:6 * i + j + 2] for j in (0, 2, 4))
        cols += [current[:, 0], current[:, 1], (1.0 - soc[:, 1]) * Q, (1.0 - soc[:, 0]) * Q,
                 volts[:, 0], volts[:, 1]]
    return np.ascontiguousarray(np.column_stack(cols))


# The step, written once for both loops (numba inlines it into each).
STEP = '''
import numba
import numpy

from hessdsl.compile.lanes_math import hsel, hsqrt

LN2_HI = float.fromhex("0x1.62e42fee00000p-1")
LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")
INV_LN2 = float.fromhex("0x1.71547652b82fep0")
SHIFT = float.fromhex("0x1.8p52")


@numba.njit(inline="always", error_model="numpy")
def vexp(x):
    """exp(x) for |x| < 700 without a table or a branch (vectorisable): x = k·ln 2 + r,
    |r| <= ln 2 / 2, e^r by its Taylor series to r^13 (error below 1e-16 relative), 2^k in the
    exponent's bits. Not libm's rounding: within an ulp or two of it."""
    kd = x * INV_LN2 + SHIFT
    k = numpy.float64(kd).view(numpy.int64) - numpy.float64(SHIFT).view(numpy.int64)
    kd = kd - SHIFT
    r = (x - kd * LN2_HI) - kd * LN2_LO
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    return p * numpy.int64((k + 1023) << 52).view(numpy.float64)


@numba.njit(inline="always", error_model="numpy")
def cell(It, T, A, B, K, inv_Q, R25, Tref, inv_Tref, V0, aK, aQ, aR, cR, dV0dT, mQ):
    """Voc and R of one cell at its states (the Tremblay cell with temperature)."""
    x = 1.0 / T - inv_Tref
    mQt = mQ * (aQ * (T - Tref) + 1.0)
    used = It * inv_Q
    Voc = V0 + dV0dT * (T - Tref) + K * mQt * vexp(aK * x) / (mQt - It) + A * vexp(-B * It)
    return Voc, R25 * (cR * used * used + 1.0) * vexp(aR * x)


@numba.njit(inline="always", error_model="numpy")
def power_bounds(It, Voc, inv_R, R, n, inv_dt, Imin, Imax, q_lo, q_hi, Vmin, Vmax):
    """The pack's power at the least and the largest cell current its limits allow."""
    lo = max(Imin, max((q_lo - It) * inv_dt, (Voc - Vmax) * inv_R))
    hi = min(min(Imax, (q_hi - It) * inv_dt), min((Voc - Vmin) * inv_R, 0.5 * Voc * inv_R))
    return n * lo * (Voc - R * lo), n * hi * (Voc - R * hi)


@numba.njit(inline="always", error_model="numpy")
def step(P_em, dt, inv_dt, eta, inv_eta, e, h, L, S):
    """One step of one design: (J_energy rate, infeasible, the six states after it).
    e, h: the packs' PACK values, L: the limits, S: the states."""
    (e_Ns, e_Np, e_n, e_in, e_iNp, e_A, e_B, e_K, e_iQ, e_R25, e_Tref, e_iTref, e_V0, e_aK,
     e_aQ, e_aR, e_cR, e_dV0dT, e_mQ, e_Tamb, e_kappa, e_heat, e_age, e_bcy) = e
    (h_Ns, h_Np, h_n, h_in, h_iNp, h_A, h_B, h_K, h_iQ, h_R25, h_Tref, h_iTref, h_V0, h_aK,
     h_aQ, h_aR, h_cR, h_dV0dT, h_mQ, h_Tamb, h_kappa, h_heat, h_age, h_bcy) = h
    e_T, e_d, e_It, h_T, h_d, h_It = S
    e_voc, e_r = cell(e_It, e_T, e_A, e_B, e_K, e_iQ, e_R25, e_Tref, e_iTref, e_V0, e_aK,
                      e_aQ, e_aR, e_cR, e_dV0dT, e_mQ)
    h_voc, h_r = cell(h_It, h_T, h_A, h_B, h_K, h_iQ, h_R25, h_Tref, h_iTref, h_V0, h_aK,
                      h_aQ, h_aR, h_cR, h_dV0dT, h_mQ)
    e_ir, h_ir = 1.0 / e_r, 1.0 / h_r
    Ve, Re = e_Ns * e_voc, e_Ns * e_r * e_iNp  # the packs' open-circuit voltage, resistance
    Vh, Rh = h_Ns * h_voc, h_Ns * h_r * h_iNp
    # the rate's stationary point on each side of the converter's kink
    Ve2, Vh2 = Ve * Ve, Vh * Vh
    a_pos, a_neg = Ve2 * (inv_eta * inv_eta), Ve2 * (eta * eta)
    free = Vh2 - 4.0 * Rh * P_em
    u_pos = 0.25 * (Vh2 * Ve2 - a_pos * free) / (a_pos * Rh + Vh2 * Re * inv_eta)
    u_neg = 0.25 * (Vh2 * Ve2 - a_neg * free) / (a_neg * Rh + Vh2 * Re * eta)
    u = hsel(u_pos > 0.0, u_pos, hsel(u_neg < 0.0, u_neg, 0.0))
    # the admissible interval
    e_lo, e_hi = power_bounds(e_It, e_voc, e_ir, e_r, e_n, inv_dt, L[0], L[1], L[2], L[3],
                              L[4], L[5])
    h_lo, h_hi = power_bounds(h_It, h_voc, h_ir, h_r, h_n, inv_dt, L[6], L[7], L[8], L[9],
                              L[10], L[11])
    lo = max(hsel(e_lo >= 0.0, e_lo * eta, e_lo * inv_eta), P_em - h_hi)
    hi = min(hsel(e_hi >= 0.0, e_hi * eta, e_hi * inv_eta), P_em - h_lo)
    u = min(max(u, lo), hi)
    # the forward model at u: the cells' currents
    Pe = hsel(u >= 0.0, u * inv_eta, u * eta)
    e_i = (e_voc - hsqrt(e_voc * e_voc - 4.0 * e_r * Pe * e_in)) * (0.5 * e_ir)
    h_i = (h_voc - hsqrt(h_voc * h_voc - 4.0 * h_r * (P_em - u) * h_in)) * (0.5 * h_ir)
    rate = Ve * (e_i * e_Np) + Vh * (h_i * h_Np)
    e_a, h_a = abs(e_i), abs(h_i)
    return rate, lo > hi + 1e-9 * (1.0 + abs(P_em)), (
        e_T + dt * (e_r * e_i * e_i - e_kappa * (e_T - e_Tamb)) * e_heat,
        e_d + dt * e_a * e_age * vexp(e_bcy * e_a), e_It + dt * e_i,
        h_T + dt * (h_r * h_i * h_i - h_kappa * (h_T - h_Tamb)) * h_heat,
        h_d + dt * h_a * h_age * vexp(h_bcy * h_a), h_It + dt * h_i)
'''


def loops_source(W: int) -> str:
    """The two loops around ``step``: the scalar twin (a design's values in locals through the
    cycle) and the vectorised one (tiles of W designs, the design loop innermost, every value
    of a design a slot of the flat workspace WS[tile, slot, lane], unsigned indices)."""
    nst, at_lim, at_s = len(STATES), 2 + 2 * len(PACK), INPUTS
    at_j, at_bad = at_s + nst, at_s + nst + 1

    def call(read, demand: str) -> str:
        packs = [", ".join(read(2 + len(PACK) * i + j) for j in range(len(PACK))) for i in (0, 1)]
        limits = ", ".join(read(at_lim + i) for i in range(LIMITS))
        return (f"step({demand}, dt, inv_dt, {read(0)}, {read(1)}, ({packs[0]},), "
                f"({packs[1]},), ({limits},), s)")

    def lane(j: int) -> str:
        return f"WS[tile + numpy.uint64({j * W}) + w]"

    states = ", ".join(f"S[d, {i}]" for i in range(nst))
    return "\n".join([
        "@numba.njit(error_model='numpy', nogil=True)",
        "def scalar(PAR, S, PEM, DT, OUT):",
        '    """OUT: J_energy, infeasible (1.0) per design."""',
        "    for d in range(PAR.shape[0]):",
        f"        s = ({states},)",
        "        J = 0.0",
        "        bad = False",
        "        for k in range(DT.shape[0]):",
        "            dt = DT[k]",
        "            inv_dt = 1.0 / dt",
        "            r, b, s = " + call(lambda j: f"PAR[d, {j}]", "PEM[k, d]"),
        "            J += r * dt",
        "            bad = bad | b",
        f"        {states} = s",
        "        OUT[d, 0] = J",
        "        OUT[d, 1] = 1.0 if bad else 0.0",
        "",
        "",
        "@numba.njit(error_model='numpy', nogil=True)",
        "def lanes(WS, PEM, DT):",
        "    N = DT.shape[0]",
        f"    for t in range(WS.shape[0] // {SLOTS * W}):",
        f"        tile = numpy.uint64(t * {SLOTS * W})",
        f"        row = numpy.uint64(t * {W}) * numpy.uint64(N)",
        "        for k in range(N):",
        "            dt = DT[k]",
        "            inv_dt = 1.0 / dt",
        f"            at = row + numpy.uint64(k * {W})",
        f"            for w in range(numpy.uint64({W})):",
        "                s = (" + ", ".join(lane(at_s + i) for i in range(nst)) + ",)",
        "                r, b, s = " + call(lambda j: lane(j), "PEM[at + w]"),
        f"                {lane(at_j)} += r * dt",
        f"                {lane(at_bad)} = hsel(b, 1.0, {lane(at_bad)})",
        "                " + ", ".join(lane(at_s + i) for i in range(nst)) + " = s",
    ]) + "\n"


def load(W: int):
    """The step's module (the scalar twin and the vectorised loop), written to a temporary
    folder (hsel, hsqrt: hessdsl.compile.lanes_math's select and square root)."""
    folder = Path(tempfile.mkdtemp(prefix="hess_limit_"))
    path = folder / "hess_limit_kernel.py"
    path.write_text(STEP + "\n\n" + loops_source(W), encoding="utf-8")
    sys.path.insert(0, str(folder))
    spec = importlib.util.spec_from_file_location("hess_limit_kernel", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    opts = ap.parse_args()
    import hessdsl
    from hessdsl.compile.kernel_source import kernel_sources
    from hessdsl.solve.kernel import load_kernel, run_kernel
    from hessdsl.solve.pmp import design_constraint_failures, kernel_arrays

    study = hessdsl.load(str(ROOT / "models" / "paper_study.hess"))
    (batch,) = study.batches()
    group, drive = batch.group, study.drive(batch.group, batch.cycle)
    generated = load_kernel(*kernel_sources(group.split, group.contract,
                                            group.objectives["energy"]))
    base = kernel_arrays(group, generated, drive)
    sized = np.array([r is None for r in design_constraint_failures(group)])
    both = sized & base["EX"].all(axis=1)
    constraints = [c["variable"] for c in group.split["constraints"]]
    assert constraints == list(LIMITED), constraints
    assert list(generated.STATES) == list(STATES), generated.STATES
    D, N = int(both.sum()), len(drive.dt)
    par = dict(zip(generated.PARAMETERS, base["PAR"][both].T, strict=True))
    PAR = derived(par, base["LIM"][:, :, both].transpose(2, 0, 1).reshape(D, -1))
    PEM = np.ascontiguousarray(base["PEM"][:, both])
    S0, DT = base["S"][both].copy(), base["DT"]
    W = WIDTH
    t = time.perf_counter()
    module = load(W)

    def run_scalar(workers: int) -> tuple[float, np.ndarray, np.ndarray]:
        S, OUT = S0.copy(), np.zeros((D, 2))
        t = time.perf_counter()
        in_threads(workers, D, lambda a, b: module.scalar(PAR[a:b], S[a:b], PEM[:, a:b], DT,
                                                          OUT[a:b]))
        return time.perf_counter() - t, S, OUT

    tiles = -(-D // W)
    M = tiled(np.concatenate([PAR, S0, np.zeros((D, 2))], axis=1))
    P = np.concatenate([PEM, np.repeat(PEM[:, -1:], tiles * W - D, axis=1)], axis=1)
    P = np.ascontiguousarray(P.T.reshape(tiles, W, N).transpose(0, 2, 1)).ravel()

    def run_lanes(workers: int) -> tuple[float, np.ndarray, np.ndarray]:
        WS = M.copy()
        t = time.perf_counter()
        in_threads(workers, tiles, lambda a, b: module.lanes(WS[a * SLOTS * W:b * SLOTS * W],
                                                             P[a * N * W:b * N * W], DT))
        dt = time.perf_counter() - t
        out = untiled(WS, D)
        return dt, out[:, INPUTS:INPUTS + len(STATES)], out[:, INPUTS + len(STATES):]

    def run_generated(workers: int) -> tuple[float, np.ndarray, np.ndarray]:
        a = kernel_arrays(group, generated, drive)
        t = time.perf_counter()
        run_kernel(generated, a, group.n, workers, both)
        return time.perf_counter() - t, a["S"][both], a

    run_scalar(1), run_lanes(1), run_generated(1)
    print(f"hand-written kernels compiled in {time.perf_counter() - t:.1f} s (tiles of {W})")
    print(f"{D} designs with both packs x {N} steps, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    _, S_gen, a = run_generated(1)
    feasible = a["FAIL"][both, 0] < 0
    J_gen = a["TOT"][both, 0]
    for name, fn in (("scalar twin", run_scalar), ("design loop innermost", run_lanes)):
        _, S, OUT = fn(1)
        agree = (OUT[:, 1] == 0) == feasible
        ok = feasible & (OUT[:, 1] == 0)
        dJ = np.max(np.abs(OUT[ok, 0] - J_gen[ok]) / np.abs(J_gen[ok]))
        # each state against its largest value (a pack left idle ends at 0 or 1e-18)
        dS = np.max(np.abs(S[ok] - S_gen[ok]) / np.abs(S_gen[ok]).max(axis=0))
        print(f"{name}: feasible as the generated kernel's on {int(agree.sum())} of {D}; "
              f"J_energy within {dJ:.1e} relative, end states within {dS:.1e} of each "
              "one's largest")
    cells = D * N
    for workers in sorted({1, os.cpu_count() or 1}):
        times = {}
        for _ in range(opts.repeat):
            for name, fn in (("generated", run_generated), ("scalar", run_scalar),
                             ("lanes", run_lanes)):
                times[name] = min(times.get(name, np.inf), fn(workers)[0])
        g = times["generated"]
        print(f"{workers} thread{'s' if workers > 1 else ' '}: " + ", ".join(
            f"{name} {s * 1e3:6.1f} ms ({s / cells * 1e9:5.1f} ns)"
            for name, s in times.items()) +
              f"; generated / scalar twin {g / times['scalar']:.2f}x, generated / design loop "
              f"innermost {g / times['lanes']:.2f}x")


if __name__ == "__main__":
    main()
