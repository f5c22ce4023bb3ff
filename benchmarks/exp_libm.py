"""glibc's exp written in numba against libm's own: the same bits, and the time per call.

    python benchmarks/exp_libm.py [--n 2000000]

A vectorised kernel needs an ``exp`` inlined into the design loop (numba calls libm's, which
stops the loop vectoriser), and results identical to the bit need it to round as libm's
does. This is glibc's algorithm (Arm's optimized-routines: 2^(k/128) from a table, a degree-5
polynomial), in the variant with fused multiply-adds that glibc selects on a processor that
has them; the table is computed here with mpmath. It prints how many inputs of each range
differ from libm in any bit, and ns per call of each in the same loop (libm's is the
baseline). On a processor without FMA, glibc runs its other variant and this comparison
may find differences in the last bit.
"""

from __future__ import annotations

import argparse
import math
import struct
import time

import llvmlite.ir as ir
import mpmath
import numba
import numpy as np
from numba import types
from numba.core.extending import intrinsic

N = 128


def table() -> np.ndarray:
    """tab[2k] = bits of T[k], tab[2k+1] = bits of H[k] - (k << 45), where
    2^(k/N) ~= H[k] * (1 + T[k]) (glibc's __exp_data.tab)."""
    mpmath.mp.prec = 200
    tab = np.empty(2 * N, np.uint64)
    for k in range(N):
        exact = mpmath.power(2, mpmath.mpf(k) / N)
        high = float(exact)
        tab[2 * k] = struct.unpack("<Q", struct.pack("<d", float((exact - high) / high)))[0]
        tab[2 * k + 1] = (struct.unpack("<Q", struct.pack("<d", high))[0] - (k << 45)) % 2**64
    return tab


TAB = table()
INV_LN2_N = float.fromhex("0x1.71547652b82fep0") * N
NEG_LN2_HI_N = -float.fromhex("0x1.62e42fefa0000p-8")
NEG_LN2_LO_N = -float.fromhex("0x1.cf79abc9e3b3ap-47")
SHIFT = float.fromhex("0x1.8p52")
C2, C3, C4, C5 = (float.fromhex(h) for h in ("0x1.ffffffffffdbdp-2", "0x1.555555555543cp-3",
                                              "0x1.55555cf172b91p-5", "0x1.1111167a4d017p-7"))


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once (LLVM's fma intrinsic)."""
    def codegen(context, builder, signature, args):
        t = args[0].type
        f = builder.module.declare_intrinsic("llvm.fma", [t], ir.FunctionType(t, [t, t, t]))
        return builder.call(f, args)
    return types.float64(types.float64, types.float64, types.float64), codegen


@numba.njit(error_model="numpy", inline="always")
def exp_parts(x):
    """glibc's reduction and polynomial for exp(x) = scale * (1 + tmp): the top 12 bits of
    |x| (which decide whether x is special), k in the bits of ki, the bits of scale (sbits,
    its exponent possibly out of range for |x| >= 512) and tmp (x86-64 glibc's disassembly
    gives the order of the fused operations)."""
    abstop = (np.float64(x).view(np.uint64) >> np.uint64(52)) & np.uint64(0x7ff)
    kd = fma(x, INV_LN2_N, SHIFT)
    ki = np.float64(kd).view(np.uint64)
    kd = kd - SHIFT
    r = fma(kd, NEG_LN2_LO_N, fma(kd, NEG_LN2_HI_N, x))
    idx = np.uint64(2) * (ki & np.uint64(N - 1))
    tail = np.uint64(TAB[idx]).view(np.float64)
    sbits = TAB[idx + np.uint64(1)] + (ki << np.uint64(45))
    r2 = r * r
    tmp = fma(r2 * r2, fma(r, C5, C4), fma(fma(r, C3, C2), r2, tail + r))
    return abstop, ki, sbits, tmp


@numba.njit(error_model="numpy")
def glibc_exp(x):
    """exp(x) as glibc's __ieee754_exp_fma computes it; tiny, huge and special inputs take
    libm's own path."""
    abstop, _, sbits, tmp = exp_parts(x)
    if abstop - np.uint64(0x3c9) >= np.uint64(0x3f):
        return math.exp(x)
    scale = np.uint64(sbits).view(np.float64)
    return fma(scale, tmp, scale)


@numba.njit
def libm_exp(x):
    return math.exp(x)


@numba.njit
def both(X, A, B):
    for i in range(X.size):
        A[i] = libm_exp(X[i])
        B[i] = glibc_exp(X[i])


@numba.njit
def summed(X, fn):
    s = 0.0
    for i in range(X.size):
        s += fn(X[i])
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2_000_000)
    n = ap.parse_args().n
    rng = np.random.default_rng(1)
    for lo, hi in ((-700, 700), (-50, 50), (-1, 1), (-1e-3, 1e-3), (-1e-12, 1e-12)):
        X = rng.uniform(lo, hi, n)
        A, B = np.empty_like(X), np.empty_like(X)
        both(X, A, B)
        differ = int((A.view(np.uint64) != B.view(np.uint64)).sum())
        print(f"x in [{lo:g}, {hi:g}]: {differ} of {n:,} differ from libm in any bit")
    X = rng.uniform(-5, 5, 5 * n)
    times = {}
    for fn in (libm_exp, glibc_exp) * 2:
        summed(X[:10], fn)
        t = time.perf_counter()
        summed(X, fn)
        times[fn] = min(times.get(fn, np.inf), (time.perf_counter() - t) / X.size)
    print(f"libm exp:  {times[libm_exp] * 1e9:.2f} ns a call (baseline)")
    print(f"glibc_exp: {times[glibc_exp] * 1e9:.2f} ns a call, "
          f"{times[libm_exp] / times[glibc_exp]:.2f}x")


if __name__ == "__main__":
    main()
