"""The vectorised kernel's ``exp`` (hessdsl.compile.lanes_math.hexp: glibc's algorithm without
a branch) against libm's own: the same bits, and the time per call.

    python benchmarks/exp_libm.py [--n 2000000]

The kernel with the design loop innermost (hessdsl.solve.lanes) gives the scalar kernel's
results to the bit only if its ``exp`` rounds as libm's does. hexp is glibc's algorithm
(Arm's optimized-routines: 2^(k/128) from a table, a degree-5 polynomial) in the variant with
fused multiply-adds that glibc selects on a processor that has them, its special cases as
selects. It prints how many inputs of each range (the special ones included: |x| >= 512,
results below the normal range, tiny, infinite and NaN inputs) differ from libm in any bit,
and ns per call of each in the same scalar loop (libm's is the baseline; in the vectorised
kernel hexp is computed 4 or 8 lanes at once). On a processor without FMA, glibc runs its
other variant and this comparison may find differences in the last bit.
"""

from __future__ import annotations

import argparse
import math
import time

import numba
import numpy as np

from hessdsl.compile.lanes_math import hexp


@numba.njit(error_model="numpy")
def glibc_exp(x):
    return hexp(x)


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
    ranges = ((-700, 700), (-50, 50), (-1, 1), (-1e-3, 1e-3), (-1e-12, 1e-12), (-745.2, -708),
              (512, 709.7), (-1e-300, 1e-300))
    for lo, hi in ranges:
        X = rng.uniform(lo, hi, n)
        A, B = np.empty_like(X), np.empty_like(X)
        both(X, A, B)
        differ = int((A.view(np.uint64) != B.view(np.uint64)).sum())
        print(f"x in [{lo:g}, {hi:g}]: {differ} of {n:,} differ from libm in any bit")
    X = np.array([np.inf, -np.inf, np.nan, 710.0, -746.0, 0.0, -0.0, 5e-324])
    A, B = np.empty_like(X), np.empty_like(X)
    both(X, A, B)
    differ = int((A.view(np.uint64) != B.view(np.uint64)).sum())
    print(f"inf, -inf, nan, 710, -746, 0, -0, 5e-324: {differ} differ from libm in any bit")
    X = rng.uniform(-5, 5, 5 * n)
    times = {}
    for fn in (libm_exp, glibc_exp) * 2:
        summed(X[:10], fn)
        t = time.perf_counter()
        summed(X, fn)
        times[fn] = min(times.get(fn, np.inf), (time.perf_counter() - t) / X.size)
    print(f"libm exp: {times[libm_exp] * 1e9:.2f} ns a call (baseline)")
    print(f"hexp:     {times[glibc_exp] * 1e9:.2f} ns a call, "
          f"{times[libm_exp] / times[glibc_exp]:.2f}x")


if __name__ == "__main__":
    main()
