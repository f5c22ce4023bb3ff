"""The paper kernel with the design loop innermost, vectorised by LLVM: time and results
against the generated scalar kernel, in one process.

    python benchmarks/kernel_lanes.py [--width 16] [--exp libm|glibc] [--repeat 5]

A probe of the shape issue 12 asks for, not the product's kernel: the generated scalar kernel
(compile/kernel_source; the general minimiser's, without the interior minimiser of
compile/kernel_parts) is rewritten as source, so it follows any topology whose step has no
loop of its own (one control with closed-form candidates; the TCO's Newton iterations and
two nested controls are refused). What LLVM's loop vectoriser needs, each found from its
remarks (``--remarks``):

- the designs in tiles of a width known when compiling (``--width``, >= 16: a shorter loop
  counts as tiny and gets no run-time checks), every per-design array, the values one step
  hands the next and the traces of one step as slots of one flat workspace indexed with
  unsigned integers (numba wraps signed indices, which hides the address from the
  vectoriser; slots of one array at constant distances need no run-time alias check);
- every generated function inlined, the candidates unrolled, every ``if`` as selects (both
  sides computed; a store under a condition stores the old value otherwise), ``and``/``or``
  as ``&``/``|``, every conditional expression as one LLVM ``select`` (``hsel``: numba
  lowers ``a if c else b`` to two blocks, and its SSA pass over thousands of them took 22 of
  the 55 s the kernel compiled in; with selects it compiles in 10 s); integer powers
  multiplied out as numba's own int_power does (its loop stops the vectoriser);
  ``math.sqrt`` as LLVM's intrinsic (numba calls libm's, which may set errno);
  ``--exp glibc``: glibc's exp without branches (benchmarks/exp_libm.py's algorithm, with
  glibc's special cases as selects), otherwise libm's, called per lane.

It prints both kernels' times on one thread and on every core, and whether the totals,
states and failures are identical to the bit.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import itertools
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# the vectorisable sqrt and exp the rewritten kernel calls (exp_libm is this folder's)
HELPERS = '''
import llvmlite.ir as _ir
from numba import types as _types
from numba.core.extending import intrinsic as _intrinsic

from exp_libm import exp_parts, fma

_P1009 = float.fromhex("0x1p1009")
_PM1022 = float.fromhex("0x1p-1022")


@_intrinsic
def hsqrt(typingctx, x):
    def codegen(context, builder, signature, args):
        t = args[0].type
        f = builder.module.declare_intrinsic("llvm.sqrt", [t], _ir.FunctionType(t, [t]))
        return builder.call(f, args)
    return _types.float64(_types.float64), codegen


@_intrinsic
def hsel(typingctx, c, a, b):
    """a if c else b as one LLVM select: no branch (numba lowers a conditional expression to
    two blocks, which its SSA pass and LLVM's vectoriser both pay for)."""
    t = a if a == b else typingctx.unify_types(a, b)

    def codegen(context, builder, signature, args):
        cv, av, bv = args
        cv = context.cast(builder, cv, signature.args[0], _types.boolean)
        av = context.cast(builder, av, signature.args[1], signature.return_type)
        bv = context.cast(builder, bv, signature.args[2], signature.return_type)
        return builder.select(cv, av, bv)
    return t(c, a, b), codegen


@numba.njit(inline="always", error_model="numpy")
def hexp(x):
    abstop, ki, sbits, tmp = exp_parts(x)
    scale = numpy.uint64(sbits).view(numpy.float64)
    normal = fma(scale, tmp, scale)
    # 512 <= |x| < 1024: glibc's specialcase, k > 0 (fused) and k < 0 (not fused)
    s_pos = numpy.uint64(sbits - numpy.uint64(1009 << 52)).view(numpy.float64)
    y_pos = _P1009 * fma(s_pos, tmp, s_pos)
    s_neg = numpy.uint64(sbits + numpy.uint64(1022 << 52)).view(numpy.float64)
    y = s_neg + s_neg * tmp
    lo = s_neg - y + s_neg * tmp
    hi = 1.0 + y
    lo = 1.0 - hi + y + lo
    y2 = (hi + lo) - 1.0
    y2 = 0.0 if y2 == 0.0 else y2
    y_neg = _PM1022 * (y2 if y < 1.0 else y)
    large = y_pos if (ki & numpy.uint64(0x80000000)) == numpy.uint64(0) else y_neg
    huge = 0.0 if x == -numpy.inf else ((1.0 + x) if abstop >= numpy.uint64(0x7ff) else
                                         (0.0 if x < 0.0 else numpy.inf))
    special = (1.0 + x) if abstop < numpy.uint64(0x3c9) else (
        huge if abstop >= numpy.uint64(0x409) else large)
    return special if abstop - numpy.uint64(0x3c9) >= numpy.uint64(0x3f) else normal
'''


class Refused(Exception):
    pass


def _names(node, ctx):
    """The names ``node`` reads (ctx ast.Load) or assigns (ast.Store)."""
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ctx)}


class _Rename(ast.NodeTransformer):
    """Names renamed by ``mapping``."""

    def __init__(self, mapping):
        self.m = mapping

    def visit_Name(self, node):
        if node.id in self.m:
            return ast.copy_location(ast.Name(self.m[node.id], node.ctx), node)
        return node


def inline(stmts, defs, counter):
    """Every statement ``targets = f(args)`` with f a generated function replaced by f's body
    (its locals renamed apart), recursively."""
    out = []
    for s in stmts:
        for field in ("body", "orelse"):
            if hasattr(s, field) and isinstance(getattr(s, field), list):
                setattr(s, field, inline(getattr(s, field), defs, counter))
        if isinstance(s, ast.Assign) and isinstance(s.value, ast.Call) and \
                isinstance(s.value.func, ast.Name) and s.value.func.id in defs:
            f = defs[s.value.func.id]
            n = next(counter)
            local = {a.arg for a in f.args.args} | _names(f, ast.Store)
            m = {v: f"i{n}_{v}" for v in local}
            for a, arg in zip(f.args.args, s.value.args, strict=True):
                out.append(ast.Assign([ast.Name(m[a.arg], ast.Store())], arg, lineno=0))
            body = [_Rename(m).visit(ast.parse(ast.unparse(st)).body[0]) for st in f.body]
            ret = body[-1]
            if not isinstance(ret, ast.Return) or any(isinstance(x, ast.Return) for st in body[:-1]
                                                      for x in ast.walk(st)):
                raise Refused(f"{f.name} returns before its end")
            out.extend(inline(body[:-1], defs, counter))
            out.append(ast.Assign(s.targets, ret.value, lineno=0))
        else:
            out.append(s)
    return out


def unroll(stmts):
    """``for x in (a, b, ...): body`` as the body once per element; a ``continue`` only as a
    top-level ``if c: continue``, which guards the rest of the body."""
    out = []
    for s in stmts:
        for field in ("body", "orelse"):
            if hasattr(s, field) and isinstance(getattr(s, field), list):
                setattr(s, field, unroll(getattr(s, field)))
        if isinstance(s, ast.For):
            if not isinstance(s.iter, ast.Tuple) or s.orelse or not isinstance(s.target, ast.Name):
                raise Refused("a loop inside the step")
            for e in s.iter.elts:
                out.append(ast.Assign([ast.Name(s.target.id, ast.Store())], e, lineno=0))
                out.extend(_guard(s.body))
        else:
            out.append(s)
    return out


def _guard(body):
    """A copy of a loop body whose top-level ``if c: continue`` guards the rest instead."""
    body = [ast.parse(ast.unparse(st)).body[0] for st in body]
    for i, st in enumerate(body):
        if isinstance(st, ast.If) and len(st.body) == 1 and isinstance(st.body[0], ast.Continue) \
                and not st.orelse:
            rest = _guard(body[i + 1:])
            return body[:i] + ([ast.If(ast.UnaryOp(ast.Not(), st.test), rest, [])] if rest else [])
        if any(isinstance(x, (ast.Continue, ast.Break)) for x in ast.walk(st)):
            raise Refused("a continue or break the rewrite does not know")
    return body


def exposed(stmts, defined):
    """Names read by ``stmts`` before every path assigns them (given ``defined``), and the
    names defined on every path after them."""
    reads = set()
    defined = set(defined)
    for s in stmts:
        if isinstance(s, ast.If):
            reads |= _names(s.test, ast.Load) - defined
            r1, d1 = exposed(s.body, defined)
            r2, d2 = exposed(s.orelse, defined)
            reads |= r1 | r2
            defined = d1 & d2
        elif isinstance(s, (ast.Assign, ast.AugAssign, ast.Expr)):
            value = s.value
            reads |= _names(value, ast.Load) - defined
            targets = s.targets if isinstance(s, ast.Assign) else [s.target] \
                if isinstance(s, ast.AugAssign) else []
            for t in targets:
                reads |= _names(t, ast.Load) - defined  # subscripts' indices
                if isinstance(s, ast.AugAssign) and isinstance(t, ast.Name):
                    reads |= {t.id} - defined
            for t in targets:
                defined |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name) and
                            isinstance(n.ctx, ast.Store)}
        else:
            raise Refused(f"a statement the rewrite does not know: {ast.unparse(s)[:60]}")
    return reads, defined


class _Tile(ast.NodeTransformer):
    """Per-design arrays as slots of the workspace WS[t, slot, w] (tile t, lane w)."""
    def __init__(self, offsets, W):
        self.offsets, self.W = offsets, W

    def visit_Subscript(self, node):
        self.generic_visit(node)
        if not isinstance(node.value, ast.Name):
            return node
        a = node.value.id
        idx = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
        def const(e):
            if not isinstance(e, ast.Constant):
                raise Refused(f"a slot that is not a constant: {ast.unparse(node)}")
            return e.value
        if a in ("PAR", "S", "EX", "LAM", "TOT", "FAIL", "CARRY"):
            if ast.unparse(idx[0]) != "d":
                raise Refused(ast.unparse(node))
            slot = self.offsets[a] + const(idx[1])
        elif a == "LIM":
            slot = self.offsets[a] + 2 * const(idx[0]) + const(idx[1])
        elif a == "PEM":
            return ast.parse(f"PEM[numpy.uint64((t * N + {ast.unparse(idx[0])}) * {self.W}) + w]",
                             mode="eval").body
        elif a == "TR":  # the step's traces: copied out after the step where KEEP
            slot = self.offsets["TRS"] + const(idx[0])
        elif a == "DT" and ast.unparse(idx[0]) == "k":
            return ast.Name("dt_k", ast.Load())
        else:
            return node
        return ast.parse(f"WS[tw + numpy.uint64({slot * self.W})]", mode="eval").body


def _with(stmts, ex):
    """Each EX load followed by its conversion to a flag."""
    out = []
    for s in stmts:
        out.append(s)
        for e in ex:
            if isinstance(s, ast.Assign) and ast.unparse(s.targets[0]) == ast.unparse(e.targets[0]):
                out.append(ast.parse(ast.unparse(e)).body[0])
    return out


class _Powers(ast.NodeTransformer):
    """x ** n for an integer literal n as numba's int_power computes it (square and multiply
    from the lowest bit; 1/r for n < 0), so that no loop is left in the step."""
    def visit_BinOp(self, node):
        self.generic_visit(node)
        if not isinstance(node.op, ast.Pow):
            return node
        e = node.right
        neg = isinstance(e, ast.UnaryOp) and isinstance(e.op, ast.USub)
        c = e.operand if neg else e
        if not (isinstance(c, ast.Constant) and type(c.value) is int) or c.value > 64:
            return node
        n, a, r = c.value, f"({ast.unparse(node.left)})", None
        if n == 0:
            return ast.parse("1.0", mode="eval").body
        # a is repeated textually: the compiler's CSE merges the copies
        while n:
            if n & 1:
                r = a if r is None else f"({r} * {a})"
            n >>= 1
            if n:
                a = f"({a} * {a})"
        if neg:
            r = f"(1.0 / {r})"
        return ast.parse(r, mode="eval").body


class _Flat:
    """Branches of the step as selects (if-conversion): both sides of an ``if`` computed, each
    assignment under a fresh name, the names merged by a select after it; a store under a
    condition becomes a store of the select between the new and the old value. The body of
    ``if KEEP`` (the traces) runs always: it writes the workspace's trace slots, which the
    kernel copies out only where KEEP."""

    def __init__(self):
        self.fresh = itertools.count()
        self.temps = set()

    def run(self, stmts, defined):
        out = []
        for s in stmts:
            new = self.stmt(s, defined)
            for x in new:
                defined |= _names(x, ast.Store)
            out.extend(new)
        return out

    def stmt(self, s, defined):
        if not isinstance(s, ast.If):
            return [s]
        if ast.unparse(s.test) == "KEEP" and not s.orelse:  # the traces: always into WS
            return self.run(s.body, defined)
        n = next(self.fresh)
        c = f"q{n}"
        self.temps.add(c)
        out = [ast.Assign([ast.Name(c, ast.Store())], s.test, lineno=0)]
        sides = []
        for side, stmts in (("t", s.body), ("f", s.orelse)):
            mapping = {}
            cond = c if side == "t" else f"(not {c})"
            body = [_assign(ast.parse(ast.unparse(x)).body[0]) for x in stmts]
            for x in self.run(body, set(defined)):
                if not isinstance(x, ast.Assign) or len(x.targets) != 1:
                    raise Refused(f"a statement under a condition: {ast.unparse(x)[:60]}")
                value = ast.unparse(_Rename(dict(mapping)).visit(x.value))
                target = x.targets[0]
                if isinstance(target, ast.Subscript):  # a store: the old value otherwise
                    old = ast.unparse(_Rename(dict(mapping)).visit(target))
                    out.append(ast.parse(f"{old} = ({value}) if {cond} else {old}").body[0])
                    continue
                for nm in [v for v in ast.walk(target) if isinstance(v, ast.Name)]:
                    mapping[nm.id] = f"{nm.id}_{side}{n}"
                    self.temps.add(mapping[nm.id])
                out.append(ast.parse(f"{ast.unparse(_Rename(mapping).visit(target))} = {value}"
                                     ).body[0])
            sides.append(mapping)
        t, f = sides
        for name in sorted((set(t) | set(f)) - self.temps):
            a, b = t.get(name, name), f.get(name, name)
            if name not in defined and (name not in t or name not in f):
                out.append(ast.parse(f"{name} = {a if name in t else b}").body[0])
            else:
                out.append(ast.parse(f"{name} = {a} if {c} else {b}").body[0])
        return out


def _assign(s):
    """``t op= v`` as ``t = t op v``."""
    if isinstance(s, ast.AugAssign):
        load = ast.parse(ast.unparse(s.target), mode="eval").body
        return ast.Assign([s.target], ast.BinOp(load, s.op, s.value), lineno=0)
    return s


class _Selects(ast.NodeTransformer):
    """``a if c else b`` as ``hsel(c, a, b)``."""
    def visit_IfExp(self, node):
        self.generic_visit(node)
        return ast.Call(ast.Name("hsel", ast.Load()), [node.test, node.body, node.orelse], [])


class _Bools(ast.NodeTransformer):
    """``a and b`` / ``a or b`` of flags as ``&`` / ``|``: no branch."""
    def visit_BoolOp(self, node):
        self.generic_visit(node)
        op = ast.BitAnd() if isinstance(node.op, ast.And) else ast.BitOr()
        vals = [ast.Call(ast.Name("bool", ast.Load()), [v], []) for v in node.values]
        e = vals[0]
        for v in vals[1:]:
            e = ast.BinOp(e, op, v)
        return e


def lanes(topology: str, kernel: str, sizes: dict, W: int) -> tuple[str, list, dict]:
    """The kernel function of ``kernel`` with the design loop innermost, in tiles of W designs:
    every generated function inlined, the candidates unrolled, the branches as selects, the
    per-design arrays and the values one step hands the next (CARRY) as slots of one flat
    workspace WS[tile, slot, lane]; with the names carried and each array's first slot."""
    tree_t, tree_k = ast.parse(topology), ast.parse(kernel)
    defs = {f.name: f for tree in (tree_t, tree_k) for f in tree.body
            if isinstance(f, ast.FunctionDef) and f.name not in ("kernel",)}
    k = next(f for f in tree_k.body if isinstance(f, ast.FunctionDef) and f.name == "kernel")
    # the names the kernel assigns before its design loop
    head_names = _names(ast.Module([s for s in k.body if not isinstance(s, ast.For)], []),
                        ast.Store)
    loop_d = next(s for s in k.body if isinstance(s, ast.For))
    i_k = next(i for i, s in enumerate(loop_d.body) if isinstance(s, ast.For))
    prelude, loop_k = loop_d.body[:i_k], loop_d.body[i_k]
    if loop_d.body[i_k + 1:]:
        raise Refused("statements after the time loop")
    counter = itertools.count()
    prelude = [_Powers().visit(s) for s in unroll(inline(prelude, defs, counter))]
    step = [_Powers().visit(s) for s in unroll(inline(loop_k.body, defs, counter))]
    pre_defined = exposed(prelude, head_names | {"d"})[1]
    reads, _ = exposed(step, head_names | {"k", "d"})
    assigned_in_step = _names(ast.Module(step, []), ast.Store)
    carried = sorted(reads & assigned_in_step)
    constant = (reads - assigned_in_step) & _names(ast.Module(prelude, []), ast.Store)
    everywhere = _names(ast.Module(prelude + step, []), ast.Store)
    missing = ((reads - pre_defined) & everywhere) - head_names
    if missing:
        raise Refused(f"read before assigned: {sorted(missing)}")
    # the prelude again inside the step loop, for the values that do not change over the steps
    loads = []
    for s in prelude:
        tgt = _names(s, ast.Store) if isinstance(s, ast.Assign) else set()
        if tgt and tgt <= constant:
            if _names(s.value, ast.Load) & set(carried):
                raise Refused("a constant computed from a carried value")
            loads.append(s)
    offsets, at = {}, 0
    for a in ("PAR", "S", "EX", "LAM", "TOT", "FAIL", "LIM", "CARRY", "TRS"):
        offsets[a] = at
        at += {"CARRY": len(carried), "TRS": sizes["TR"]}[a] if a in ("CARRY", "TRS") else \
            sizes[a]
    T = _Tile(offsets, W)
    loads = [ast.parse(ast.unparse(s)).body[0] for s in loads]
    store = [ast.parse(f"CARRY[d, {j}] = {v}").body[0] for j, v in enumerate(carried)]
    flags = {t.id for s in ast.walk(ast.Module(prelude + step, [])) if isinstance(s, ast.Assign)
             and isinstance(s.value, ast.Constant) and isinstance(s.value.value, bool)
             for t in s.targets if isinstance(t, ast.Name)}
    fetch = [ast.parse(f"{v} = CARRY[d, {j}] != 0.0" if v in flags else f"{v} = CARRY[d, {j}]"
                       ).body[0] for j, v in enumerate(carried)]
    ex = [ast.parse(f"{v} = {v} != 0.0").body[0] for s in prelude if isinstance(s, ast.Assign)
          and ast.unparse(s.value).startswith("EX[") for v in _names(s, ast.Store)]
    prelude = [T.visit(s) for s in _with(prelude, ex)]
    loads = [T.visit(s) for s in _with(loads, ex)]
    step = [T.visit(s) for s in step]
    store = [T.visit(s) for s in store]
    fetch = [T.visit(s) for s in fetch]
    prelude = [_Selects().visit(x) for x in prelude]
    lines = ["def kernel(WS, PEM, DT, KEEP, TR):",
             "    N = DT.shape[0]",
             f"    for t in range(WS.shape[0] // {at * W}):",
             f"        tile = numpy.uint64(t * {at * W})",
             f"        for w in range(numpy.uint64({W})):", "            tw = tile + w"]
    lines += ["            " + ast.unparse(s).replace("\n", "\n            ")
              for s in prelude + store]
    lines += ["        for k in range(N):", "            dt_k = DT[k]",
              f"            for w in range(numpy.uint64({W})):",
              "                tw = tile + w"]
    known = set(carried) | constant | {"k", "d", "tw", "tile", "t", "w", "N"}
    step = [_Selects().visit(_Bools().visit(x)) for x in _Flat().run(step, known)]
    lines += ["                " + ast.unparse(s).replace("\n", "\n                ")
              for s in loads + fetch + step + store]
    lines += ["            if KEEP:", f"                for w in range({W}):",
              f"                    for i in range({sizes['TR']}):",
              f"                        TR[((t * {sizes['TR']} + i) * N + k) * {W} + w] = "
              f"WS[t * {at * W} + ({offsets['TRS']} + i) * {W} + w]"]
    return "\n".join(lines) + "\n", carried, offsets


ORDER = ("PAR", "S", "EX", "LAM", "TOT", "FAIL")


def tiled(M: np.ndarray, PEM: np.ndarray, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Designs' rows ``M`` (design, slot) as the flat workspace (tile, slot, lane) and the
    demand (steps x designs) as (tile, step, lane), flat; the last design repeated to fill
    the last tile."""
    D, N = M.shape[0], PEM.shape[0]
    tiles = -(-D // W)
    M = np.concatenate([M, np.repeat(M[-1:], tiles * W - D, axis=0)])
    P = np.concatenate([PEM, np.repeat(PEM[:, -1:], tiles * W - D, axis=1)], axis=1)
    return (M.reshape(tiles, W, -1).transpose(0, 2, 1).ravel(),
            np.ascontiguousarray(P.T.reshape(tiles, W, N).transpose(0, 2, 1).ravel()))


def untiled(WS: np.ndarray, D: int, W: int) -> np.ndarray:
    """The workspace's rows (design, slot) of its first D designs."""
    slots = WS.size // (-(-D // W) * W)
    return WS.reshape(-1, slots, W).transpose(0, 2, 1).reshape(-1, slots)[:D]


def in_threads(workers: int, n: int, part) -> None:
    """``part(a, b)`` on ``workers`` threads, over consecutive shares [a, b) of range(n)."""
    edges = np.linspace(0, n, workers + 1).astype(int)
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(lambda e: part(*e), zip(edges[:-1], edges[1:], strict=True)))


def pack(a: dict, W: int, carried: list, traces: int) -> tuple[np.ndarray, np.ndarray]:
    """The workspace (tile, slot, lane) and the demand (tile, step, lane) of the kernel's
    arrays ``a``."""
    D = a["PAR"].shape[0]
    cols = [a[k] for k in ORDER] + [a["LIM"].transpose(2, 0, 1).reshape(D, -1),
                                    np.zeros((D, len(carried) + traces))]
    return tiled(np.concatenate([c.astype(float) for c in cols], axis=1), a["PEM"], W)


def unpack(WS: np.ndarray, a: dict, W: int, offsets: dict) -> None:
    M = untiled(WS, a["PAR"].shape[0], W)
    for k in ("S", "TOT", "FAIL"):
        a[k][:] = M[:, offsets[k]:offsets[k] + a[k].shape[1]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "models" / "paper_study.hess"))
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--exp", choices=("libm", "glibc"), default="libm")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--remarks", action="store_true", help="print LLVM's vectoriser remarks")
    ap.add_argument("--fastmath", default="", help="LLVM fast-math flags for the rewritten "
                    "kernel, e.g. arcp,contract (results then differ from the scalar kernel's)")
    opts = ap.parse_args()
    if opts.remarks:
        import llvmlite.binding as llvm
        for kind in ("", "-missed", "-analysis"):
            llvm.set_option("", f"--pass-remarks{kind}=loop-vectorize")
    from kernel import general_sources  # benchmarks/kernel.py

    import hessdsl
    from hessdsl.solve.kernel import load_kernel, run_kernel
    from hessdsl.solve.pmp import kernel_arrays

    study = hessdsl.load(opts.study)
    b = next(iter(study.batches()))
    drive = study.drive(b.group, b.cycle)
    # the general minimiser's kernel: the interior one's checks assign their control on one
    # branch only, which the rewrite cannot turn into selects
    sources = general_sources(b.group, "energy")
    topology, kernel = "\n".join(sources[:-1]), sources[-1]  # the functions it inlines
    scalar = load_kernel(*sources)
    base = kernel_arrays(b.group, scalar, drive)
    W = opts.width
    sizes = {k: base[k].shape[1] for k in ORDER}
    sizes.update(LIM=2 * base["LIM"].shape[0], TR=base["TR"].shape[0])
    source, carried, offsets = lanes(topology, kernel, sizes, W)
    if opts.exp == "glibc":
        source = source.replace("math.exp(", "hexp(")
    source = source.replace("math.sqrt(", "hsqrt(")
    at = kernel.index("@numba.njit(cache=True, error_model='numpy', nogil=True)\ndef kernel(")
    flags = sorted(f for f in opts.fastmath.split(",") if f)
    module_source = kernel[:at] + HELPERS + "\n@numba.njit(error_model='numpy', nogil=True" + \
        (f", fastmath={set(flags)!r}" if flags else "") + ")\n" + source
    scalar.compiled()  # the topology's module, which the rewritten one imports
    folder = tempfile.mkdtemp(prefix="hess_lanes_")
    path = Path(folder) / "hess_lanes_kernel.py"
    path.write_text(module_source, encoding="utf-8")
    sys.path.insert(0, str(Path(__file__).parent))
    spec = importlib.util.spec_from_file_location("hess_lanes_kernel", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)

    def fresh() -> dict:
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in base.items()}

    def run_lanes(workers: int) -> tuple[float, dict]:
        a = fresh()
        WS, PEM = pack(a, W, carried, sizes["TR"])
        tiles, N = -(-a["PAR"].shape[0] // W), a["DT"].shape[0]
        per = WS.size // tiles
        TR = np.zeros(tiles * sizes["TR"] * W)  # KEEP is off: never written

        def part(t0: int, t1: int) -> None:
            module.kernel(WS[t0 * per:t1 * per], PEM[t0 * N * W:t1 * N * W], a["DT"],
                          a["KEEP"], TR[t0 * sizes["TR"] * W:t1 * sizes["TR"] * W])

        t = time.perf_counter()
        in_threads(workers, tiles, part)
        dt = time.perf_counter() - t
        unpack(WS, a, W, offsets)
        return dt, a

    def run_scalar(workers: int) -> tuple[float, dict]:
        a = fresh()
        t = time.perf_counter()
        run_kernel(scalar, a, a["PAR"].shape[0], workers)
        return time.perf_counter() - t, a

    t = time.perf_counter()
    run_lanes(1)
    print(f"rewritten kernel compiled in {time.perf_counter() - t:.1f} s "
          f"({len(carried)} values carried per design, tiles of {W}, exp: {opts.exp})")
    run_scalar(1)
    cells = base["PAR"].shape[0] * base["PEM"].shape[0]
    print(f"{base['PAR'].shape[0]} designs x {base['PEM'].shape[0]} steps, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for workers in sorted({1, os.cpu_count() or 1}):
        ts, a0 = min((run_scalar(workers) for _ in range(opts.repeat)), key=lambda r: r[0])
        tl, a1 = min((run_lanes(workers) for _ in range(opts.repeat)), key=lambda r: r[0])
        same = all(np.array_equal(a0[k].view(np.uint64), a1[k].view(np.uint64))
                   for k in ("TOT", "S", "FAIL"))
        with np.errstate(all="ignore"):
            rel = max(float(np.nanmax(np.where(a0[k] == a1[k], 0.0,
                                               np.abs(a1[k] - a0[k]) / np.abs(a0[k]))))
                      for k in ("TOT", "S"))
        verdict = "identical to the bit" if same else f"differ (at most {rel:.1e} relative)"
        print(f"{workers} thread{'s' if workers > 1 else ' '}: scalar {ts * 1e3:7.1f} ms "
              f"({ts / cells * 1e9:5.1f} ns per step and design), design loop innermost "
              f"{tl * 1e3:7.1f} ms ({tl / cells * 1e9:5.1f} ns), {ts / tl:.2f}x; totals, states "
              f"and failures {verdict}")


if __name__ == "__main__":
    main()
