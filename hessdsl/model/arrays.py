"""Arrays while elaborating: every array is unrolled into scalars before the flat model.

An array value (`{1, 2, 3}`, `v` of `Real v[3]`, `z[2, :]`) is an `Arr`: its resolved scalar
elements in row-major order and its shape. Operators follow Modelica: `+`/`-` between arrays
of one size, `*` and `/` by a scalar elementwise, `*` between arrays the scalar / matrix
product. Nothing here knows instances or names; elaborate.py resolves and calls these.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.lang import ast

MAX_ELEMENTS = 100_000  # elements of one array, or equations of one for loop


@dataclass
class Arr:
    """An array value: resolved scalar expressions, row-major, and the shape."""

    items: list
    shape: tuple[int, ...]


@dataclass(frozen=True)
class ElementOf(ast.Expr):
    """Element ``position`` (row-major) of an array-valued expression: the value of one element
    of an array declaration. Written by the elaborator, never parsed. Unless ``strict``, a
    scalar value stands for every element (`Real v[3](start = 0)`)."""

    array: ast.Expr
    position: int
    shape: tuple[int, ...]
    strict: bool
    target: str  # the declared array, for messages


def shape_text(shape: tuple[int, ...]) -> str:
    return "{" + ", ".join(map(str, shape)) + "}"


def indices(shape: tuple[int, ...]):
    """1-based index tuples in row-major order."""
    return itertools.product(*(range(1, n + 1) for n in shape))


def label(name: str, index: tuple[int, ...]) -> str:
    return f"{name}[{','.join(map(str, index))}]"


def size(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def check_size(shape: tuple[int, ...], span: Span, what: str) -> None:
    if size(shape) > MAX_ELEMENTS:
        raise HessError(Diagnostic(span, f"{what} has {size(shape)} elements; the limit is "
                                         f"{MAX_ELEMENTS}"))


def select(items: list, shape: tuple[int, ...], picks: list[int | None]) -> tuple[list, tuple]:
    """The elements at ``picks`` (a 0-based index per dimension, None for all of it) and the
    shape that remains (the dimensions picked whole)."""
    ranges = [range(n) if p is None else (p,) for p, n in zip(picks, shape, strict=True)]
    strides = [size(shape[d + 1:]) for d in range(len(shape))]
    out = [items[sum(i * s for i, s in zip(idx, strides, strict=True))]
           for idx in itertools.product(*ranges)]
    return out, tuple(n for p, n in zip(picks, shape, strict=True) if p is None)


def total(items: list, span: Span) -> ast.Expr:
    """`a + b + …` of resolved scalars, 0 for none."""
    if not items:
        return ast.Num(0.0, "0", span=span)
    out = items[0]
    for x in items[1:]:
        out = ast.Binary("+", out, x, span=span)
    return out


def product(a: Arr, b: Arr, span: Span, times) -> Arr | ast.Expr:
    """Modelica's `*` between arrays: vector·vector a scalar, matrix·vector, vector·matrix and
    matrix·matrix products; ``times`` multiplies two resolved scalars."""
    sa, sb = a.shape, b.shape
    if len(sa) > 2 or len(sb) > 2 or sa[-1] != sb[0]:
        raise HessError(Diagnostic(span, f"size mismatch for '*': {shape_text(sa)} and "
                                         f"{shape_text(sb)}",
                                   ("'*' between arrays is the scalar or matrix product; "
                                    "the inner sizes must agree",)))
    n, m = sa[-1], (sa[0] if len(sa) == 2 else 1)
    p = sb[1] if len(sb) == 2 else 1
    # a vector on the left is a 1 x n row, on the right an n x 1 column (row-major either way)
    c = [total([times(a.items[r * n + k], b.items[k * p + j]) for k in range(n)], span)
         for r in range(m) for j in range(p)]
    shape = (*sa[:-1], *sb[1:])
    return Arr(c, shape) if shape else c[0]


def stack(parts: list[Arr | ast.Expr], span: Span) -> Arr:
    """`{a, b, c}`: scalars make a vector; arrays of one shape make a dimension more."""
    arrays = [isinstance(p, Arr) for p in parts]
    if not any(arrays):
        return Arr(list(parts), (len(parts),))
    if not all(arrays):
        raise HessError(Diagnostic(span, "an array literal mixes arrays and scalars"))
    inner = parts[0].shape
    for p in parts[1:]:
        if p.shape != inner:
            raise HessError(Diagnostic(span, f"the rows of an array literal differ in size: "
                                             f"{shape_text(inner)} and {shape_text(p.shape)}"))
    return Arr([x for p in parts for x in p.items], (len(parts), *inner))


def range_values(start: float, step: float, stop: float, span: Span) -> list[float]:
    """`start:step:stop`, inclusive of stop up to rounding (as the sweeps count)."""
    if step == 0:
        raise HessError(Diagnostic(span, "a range needs a step other than 0"))
    count = (stop - start) / step
    if count < 0:
        return []
    if not count <= MAX_ELEMENTS:
        raise HessError(Diagnostic(span, f"the range has more than {MAX_ELEMENTS} values"))
    n = int(count + 1e-9) + 1
    return [start + i * step for i in range(n)]
