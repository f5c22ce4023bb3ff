"""The kernel with the design loop innermost, vectorised by LLVM (issue 12's shape): the
generated scalar kernel (compile/kernel_source) rewritten as source, so it follows any topology
whose step has no loop of its own (one control with closed-form candidates; the TCO's Newton
iterations and two nested controls are refused, and run in the scalar kernel).

Where the scalar kernel has the interior minimiser (compile/kernel_parts.interior_minimiser),
each step runs in three loops over a tile's lanes (``_phases``): up to the interior minimum,
vectorised; the general minimiser for each lane whose interior minimum is not inside every
limit, one lane at a time, calling the scalar kernel's own functions (the admissible
interval, the candidates' rates); the rest of the step, vectorised. The values one loop hands
the next are slots of the workspace. Every design's totals, states and failures are the
scalar kernel's to the bit: the same operations in the same order, ``exp`` as libm rounds it
(compile/lanes_math.hexp). What LLVM's loop vectoriser needs, each found from its remarks
(benchmarks/kernel_lanes.py ``--remarks``):

- the designs in tiles of a width known when compiling (``WIDTH``, >= 16: a shorter loop
  counts as tiny and gets no run-time checks), every per-design array and the values one step
  hands the next (``CARRY``) as slots of one flat workspace ``WS[tile, slot, lane]`` indexed
  with unsigned integers (numba wraps signed indices, which hides the address from the
  vectoriser; slots of one array at constant distances need no run-time alias check); the
  demand gathered, step by step, from where it is (``PEM``, steps x designs, flat; each
  lane's column ``COL``) into a slot of the tile (``DEM``) before the loop over its lanes,
  which then reads the workspace alone (a gather in that loop: "cannot identify array
  bounds"; a copy of the demand in tiles: the paper study's 21 MB, 60-130 ms on fresh memory);
- every generated function inlined, the candidates unrolled, every ``if`` as selects (both
  sides computed; a store under a condition stores the old value otherwise), ``and``/``or``
  as ``&``/``|``, every conditional expression as one LLVM ``select`` (``hsel``: numba lowers
  ``a if c else b`` to two blocks, and its SSA pass over thousands of them took 22 of the 55 s
  a kernel compiled in), integer powers multiplied out as numba's own int_power does (its
  loop stops the vectoriser), ``math.sqrt`` as LLVM's intrinsic and ``math.exp`` as ``hexp``;
- no traces: a run that keeps them runs the scalar kernel.
"""

from __future__ import annotations

import ast
import hashlib
import itertools
from pathlib import Path

from hessdsl.compile.kernel_source import module_name

# designs per tile: the lanes of the vectorised loop (8 doubles a vector with AVX-512) twice
WIDTH = 16
# the per-design arrays of the scalar kernel in the workspace, in this order, then each limit's
# two bounds (LIM), the step's demand (DEM) and the values carried from step to step and from
# one loop over the lanes to the next (CARRY)
ROWS = ("PAR", "S", "EX", "LAM", "TOT", "FAIL")
_HELPERS = Path(__file__).with_name("lanes_math.py")


class Refused(Exception):
    """A kernel this rewrite does not take (the scalar kernel runs it)."""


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
        elif isinstance(s, ast.For):  # its body may not run: it defines nothing after it
            reads |= _names(s.iter, ast.Load) - defined
            reads |= exposed(s.body, defined | _names(s.target, ast.Store))[0]
        elif not isinstance(s, (ast.Continue, ast.Break)):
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
        if a in (*ROWS, "CARRY"):
            if ast.unparse(idx[0]) != "d":
                raise Refused(ast.unparse(node))
            slot = self.offsets[a] + const(idx[1])
        elif a == "LIM":
            slot = self.offsets[a] + 2 * const(idx[0]) + const(idx[1])
        elif a == "PEM":  # the step's demand: gathered into its slot before the loop
            slot = self.offsets["DEM"]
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
    condition becomes a store of the select between the new and the old value."""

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



def _without_traces(stmts):
    """``if KEEP: a else: b`` as ``b``, everywhere: this kernel keeps no traces."""
    out = []
    for s in stmts:
        if isinstance(s, ast.If) and isinstance(s.test, ast.Name) and s.test.id == "KEEP":
            out.extend(_without_traces(s.orelse))
            continue
        for field in ("body", "orelse"):
            if isinstance(getattr(s, field, None), list):
                setattr(s, field, _without_traces(getattr(s, field)))
        out.append(s)
    return out


def _phases(step):
    """The step as the loops over a tile's lanes that run it in turn, each (statements,
    vectorised): where the step has the interior minimiser (``if inside: u = ibest ... else:
    <general minimiser>``), the step up to the interior minimum (every lane), the general
    minimiser for each lane whose minimum is not inside every limit (one lane at a time, its
    functions called as the scalar kernel calls them) and the rest of the step (every lane);
    else the whole step, vectorised."""
    for i, s in enumerate(step):
        if isinstance(s, ast.If) and isinstance(s.test, ast.Name) and s.test.id == "inside":
            if not all(isinstance(x, ast.Assign) and ast.unparse(x.value) == "ibest"
                       for x in s.body):
                raise Refused("an interior minimiser the rewrite does not know")
            start = next(j for j, x in enumerate(step) if isinstance(x, ast.Assign) and
                         ast.unparse(x) == "inside = False")
            first = step[:start + 1] + ast.parse("ibest = 0.0").body + step[start + 1:i]
            return [(first + s.body, True), (s.orelse, False), (step[i + 1:], True)]
    return [(step, True)]


def lanes_source(sources: tuple[str, ...], sizes: dict) -> tuple[str, dict]:
    """The module of the kernel ``sources`` (a kernel's modules, the kernel last) with the
    design loop innermost, in tiles of WIDTH designs, for the per-design arrays' ``sizes``
    (ROWS and LIM: each array's columns): its source and each array's first slot
    (``offsets``; ``slots``: the workspace's slots per design; CARRY: the values kept from
    step to step and from one loop over the lanes to the next, see _phases). Refused where
    the vectorised step has a loop of its own."""
    W = WIDTH
    trees = [ast.parse(source) for source in sources]
    defs = {f.name: f for tree in trees for f in tree.body
            if isinstance(f, ast.FunctionDef) and f.name != "kernel"}
    k = next(f for f in trees[-1].body if isinstance(f, ast.FunctionDef) and f.name == "kernel")
    body = _without_traces(k.body)
    # the names the kernel assigns before its design loop
    head_names = _names(ast.Module([s for s in body if not isinstance(s, ast.For)], []),
                        ast.Store)
    loop_d = next(s for s in body if isinstance(s, ast.For))
    i_k = next(i for i, s in enumerate(loop_d.body) if isinstance(s, ast.For))
    prelude, loop_k = loop_d.body[:i_k], loop_d.body[i_k]
    if loop_d.body[i_k + 1:]:
        raise Refused("statements after the time loop")
    counter = itertools.count()
    prelude = [_Powers().visit(s) for s in unroll(inline(prelude, defs, counter))]
    phases = [([_Powers().visit(s) for s in unroll(inline(p, defs, counter))] if vector else p,
               vector) for p, vector in _phases(loop_k.body)]
    pre_defined = exposed(prelude, head_names | {"d"})[1]
    assigned = set().union(*(_names(ast.Module(p, []), ast.Store) for p, _ in phases))
    # read before assigned: in the step as one (from the step before), in each phase's loop
    defined, step_reads = head_names | {"k", "d"}, set()
    for p, _ in phases:
        r, defined = exposed(p, defined)
        step_reads |= r
    # (the general minimiser's loop reads ``inside``: which lanes it runs for)
    phase_reads = [exposed(p, head_names | {"k", "d"})[0] | (set() if vector else {"inside"})
                   for p, vector in phases]
    carried = sorted(set().union(*phase_reads) & assigned)
    constant = (set().union(*phase_reads) - assigned) & _names(ast.Module(prelude, []),
                                                               ast.Store)
    everywhere = _names(ast.Module(prelude, []), ast.Store) | assigned
    missing = ((step_reads - pre_defined) & everywhere) - head_names
    if missing:
        raise Refused(f"read before assigned: {sorted(missing)}")
    # the prelude again inside each loop over the lanes, for the values constant over the steps
    loads = []
    for s in prelude:
        tgt = _names(s, ast.Store) if isinstance(s, ast.Assign) else set()
        if tgt and tgt <= constant:
            if _names(s.value, ast.Load) & set(carried):
                raise Refused("a constant computed from a carried value")
            loads.append(s)
    offsets, at = {}, 0
    for a in (*ROWS, "LIM", "DEM", "CARRY"):
        offsets[a] = at
        at += {"DEM": 1, "CARRY": len(carried)}.get(a) or sizes[a]
    offsets["slots"] = at
    T = _Tile(offsets, W)
    slot = {v: j for j, v in enumerate(carried)}
    flags = {t.id for s in ast.walk(ast.Module(prelude + [x for p, _ in phases for x in p], []))
             if isinstance(s, ast.Assign) and isinstance(s.value, ast.Constant)
             and isinstance(s.value.value, bool) for t in s.targets if isinstance(t, ast.Name)}

    def fetch(names) -> list:
        return [T.visit(ast.parse(f"{v} = CARRY[d, {slot[v]}] != 0.0" if v in flags else
                                  f"{v} = CARRY[d, {slot[v]}]").body[0]) for v in sorted(names)]

    def store(names) -> list:
        return [T.visit(ast.parse(f"CARRY[d, {slot[v]}] = {v}").body[0]) for v in sorted(names)]

    def text(stmts, indent: str) -> list[str]:
        return [indent + ast.unparse(s).replace("\n", "\n" + indent) for s in stmts]

    ex = [ast.parse(f"{v} = {v} != 0.0").body[0] for s in prelude if isinstance(s, ast.Assign)
          and ast.unparse(s.value).startswith("EX[") for v in _names(s, ast.Store)]
    loads = [T.visit(ast.parse(ast.unparse(s)).body[0]) for s in _with(loads, ex)]
    pre_store = store(pre_defined & set(carried))
    prelude = [_Selects().visit(T.visit(s)) for s in _with(prelude, ex)]

    def gather(indent: str, row: str) -> list[str]:
        """The tile's demand at step ``row`` into its slot, from each lane's column."""
        return [f"{indent}for w in range(numpy.uint64({W})):",
                f"{indent}    WS[tile + numpy.uint64({offsets['DEM'] * W}) + w] = "
                f"PEM[numpy.uint64({row}) * NC + COL[numpy.uint64(t * {W}) + w]]"]

    lines = ["def kernel(WS, PEM, COL, DT):",
             "    N = DT.shape[0]",
             "    NC = numpy.uint64(PEM.shape[0] // N)",
             f"    for t in range(WS.shape[0] // {at * W}):",
             f"        tile = numpy.uint64(t * {at * W})", *gather("        ", "0"),
             f"        for w in range(numpy.uint64({W})):", "            tw = tile + w",
             *text(prelude + pre_store, "            "),
             "        for k in range(N):", "            dt_k = DT[k]", *gather("            ", "k")]
    known = set(carried) | constant | {"k", "d", "tw", "tile", "t", "w", "N"}
    for (p, vector), reads in zip(phases, phase_reads, strict=True):
        mine = _names(ast.Module(p, []), ast.Store) & set(carried)
        lines += [f"            for w in range(numpy.uint64({W})):",
                  "                tw = tile + w"]
        p = [T.visit(s) for s in p]
        if vector:
            p = [_Selects().visit(_Bools().visit(x)) for x in _Flat().run(p, known)]
            lines += text(loads + fetch(reads & set(carried)) + p + store(mine), "                ")
        else:  # the lanes whose interior minimum is not inside every limit, one at a time
            lines += text(fetch({"inside"}), "                ")
            lines += ["                if not inside:"]
            lines += text(loads + fetch(reads & set(carried) - {"inside"}) + p + store(mine),
                          "                    ")
    code = "\n".join(lines).replace("math.sqrt(", "hsqrt(").replace("math.exp(", "hexp(")
    helpers = hashlib.sha256(_HELPERS.read_bytes()).hexdigest()[:16]
    source = "\n".join([
        f'"""Generated by hessdsl: the kernel {module_name(sources[-1])} with the design loop '
        'innermost. Do not edit."""',
        "import math", "", "import numba", "import numpy", "",
        *(f"from {module_name(s)} import *  # noqa: F403" for s in sources),
        f"from hessdsl.compile.lanes_math import hexp, hsel, hsqrt  # lanes_math {helpers}",
        "", "", "@numba.njit(cache=True, error_model='numpy', nogil=True)", code, ""])
    return source, offsets
