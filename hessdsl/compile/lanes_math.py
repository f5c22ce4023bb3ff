"""What the kernel with the design loop innermost (compile/kernel_lanes) calls instead of a
branch or a libm call, so that LLVM's loop vectoriser takes its loop: a select, LLVM's own
square root and fused multiply-add, and glibc's ``exp`` without a branch.

``hexp`` is glibc's algorithm (Arm's optimized-routines: 2^(k/128) from a table, a degree-5
polynomial) in the variant with fused multiply-adds that glibc runs on a processor with FMA
and AVX2, its special cases (|x| >= 512, tiny, infinite, NaN) as selects: it returns libm's
bits there (benchmarks/exp_libm.py compares 16 million inputs, tests/test_lanes.py a few
hundred thousand and the special ones), so the vectorised kernel's
results are the scalar kernel's to the bit. A processor without FMA runs glibc's other variant,
and hessdsl.solve.lanes does not use this kernel there.
"""

from __future__ import annotations

import struct
from fractions import Fraction

import llvmlite.ir as ir
import numba
import numpy as np
from numba import types
from numba.core.extending import intrinsic

N = 128


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def _table() -> np.ndarray:
    """tab[2k] = bits of T[k], tab[2k+1] = bits of H[k] - (k << 45), where
    2^(k/N) ~= H[k] * (1 + T[k]) (glibc's __exp_data.tab): H the double nearest 2^(k/N), T
    the double nearest the relative rest, both from 2^(k/N) to 200 bits."""
    tab = np.empty(2 * N, np.uint64)
    for k in range(N):
        exact = _root(k)
        high = float(exact)
        tab[2 * k] = _bits(float((exact - Fraction(high)) / Fraction(high)))
        tab[2 * k + 1] = (_bits(high) - (k << 45)) % 2**64
    return tab


def _root(k: int) -> Fraction:
    """2^(k/N) to about 200 bits, by Newton's iteration on y^N = 2^k in exact rationals."""
    if k == 0:
        return Fraction(1)
    target = Fraction(2 ** k)
    y = Fraction(2 ** (k / N))
    for _ in range(4):  # 53 bits doubled four times
        y = y - (y ** N - target) / (N * y ** (N - 1))
        y = Fraction(round(y * 2 ** 220), 2 ** 220)
    return y


TAB = _table()
INV_LN2_N = float.fromhex("0x1.71547652b82fep0") * N
NEG_LN2_HI_N = -float.fromhex("0x1.62e42fefa0000p-8")
NEG_LN2_LO_N = -float.fromhex("0x1.cf79abc9e3b3ap-47")
SHIFT = float.fromhex("0x1.8p52")
C2, C3, C4, C5 = (float.fromhex(h) for h in ("0x1.ffffffffffdbdp-2", "0x1.555555555543cp-3",
                                              "0x1.55555cf172b91p-5", "0x1.1111167a4d017p-7"))
_P1009 = float.fromhex("0x1p1009")
_PM1022 = float.fromhex("0x1p-1022")


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once (LLVM's fma intrinsic)."""
    def codegen(context, builder, signature, args):
        t = args[0].type
        f = builder.module.declare_intrinsic("llvm.fma", [t], ir.FunctionType(t, [t, t, t]))
        return builder.call(f, args)
    return types.float64(types.float64, types.float64, types.float64), codegen


@intrinsic
def hsqrt(typingctx, x):
    """LLVM's square root (numba calls libm's, which may set errno: a call the vectoriser
    cannot widen)."""
    def codegen(context, builder, signature, args):
        t = args[0].type
        f = builder.module.declare_intrinsic("llvm.sqrt", [t], ir.FunctionType(t, [t]))
        return builder.call(f, args)
    return types.float64(types.float64), codegen


@intrinsic
def hsel(typingctx, c, a, b):
    """a if c else b as one LLVM select: no branch (numba lowers a conditional expression to
    two blocks, which its SSA pass and LLVM's vectoriser both pay for)."""
    t = a if a == b else typingctx.unify_types(a, b)

    def codegen(context, builder, signature, args):
        cv, av, bv = args
        cv = context.cast(builder, cv, signature.args[0], types.boolean)
        av = context.cast(builder, av, signature.args[1], signature.return_type)
        bv = context.cast(builder, bv, signature.args[2], signature.return_type)
        return builder.select(cv, av, bv)
    return t(c, a, b), codegen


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


@numba.njit(inline="always", error_model="numpy")
def hexp(x):
    """exp(x) as glibc's __ieee754_exp_fma computes it, its special cases as selects."""
    abstop, ki, sbits, tmp = exp_parts(x)
    scale = np.uint64(sbits).view(np.float64)
    normal = fma(scale, tmp, scale)
    # 512 <= |x| < 1024: glibc's specialcase, k > 0 (fused) and k < 0 (not fused)
    s_pos = np.uint64(sbits - np.uint64(1009 << 52)).view(np.float64)
    y_pos = _P1009 * fma(s_pos, tmp, s_pos)
    s_neg = np.uint64(sbits + np.uint64(1022 << 52)).view(np.float64)
    y = s_neg + s_neg * tmp
    lo = s_neg - y + s_neg * tmp
    hi = 1.0 + y
    lo = 1.0 - hi + y + lo
    y2 = (hi + lo) - 1.0
    y2 = 0.0 if y2 == 0.0 else y2
    y_neg = _PM1022 * (y2 if y < 1.0 else y)
    large = y_pos if (ki & np.uint64(0x80000000)) == np.uint64(0) else y_neg
    huge = 0.0 if x == -np.inf else ((1.0 + x) if abstop >= np.uint64(0x7ff) else
                                     (0.0 if x < 0.0 else np.inf))
    special = (1.0 + x) if abstop < np.uint64(0x3c9) else (
        huge if abstop >= np.uint64(0x409) else large)
    return special if abstop - np.uint64(0x3c9) >= np.uint64(0x3f) else normal
