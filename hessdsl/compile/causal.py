"""Causal sorting of acausal equations: bipartite matching, then strongly connected components.

Works on the incidence structure only (which unknowns appear in which equation), so it needs
no SymPy: `hess check` uses it to report under- and over-determined models quickly.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Note, Span


@dataclass(frozen=True)
class Block:
    """Equations solved together for the same number of unknowns (size 1 unless a loop)."""

    equations: tuple[int, ...]
    unknowns: tuple[str, ...]


def sort_equations(incidence: list[set[str]], unknowns: list[str], spans: list[Span],
                   model: str, labels: list[str] | None = None,
                   unknown_spans: dict[str, Span] | None = None) -> list[Block]:
    """Order equations into blocks; raise a located error for structurally singular systems.

    ``unknown_spans`` (where each unknown is declared) locates an under-determined report at
    the first free variable rather than at the first equation."""
    # imported here: a run on cached code sorts nothing and need not load scipy (0.25 s)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components, maximum_bipartite_matching

    index = {u: j for j, u in enumerate(unknowns)}
    rows, cols = [], []
    for i, used in enumerate(incidence):
        for u in used:
            if u in index:
                rows.append(i)
                cols.append(index[u])
    n_eq, n_var = len(incidence), len(unknowns)
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_eq, n_var))
    match = maximum_bipartite_matching(graph, perm_type="column") if n_eq and n_var else \
        np.full(n_eq, -1)
    matched_vars = {int(j) for j in match if j >= 0}
    free_vars = [unknowns[j] for j in range(n_var) if j not in matched_vars]
    extra_eqs = [i for i in range(n_eq) if match[i] < 0]
    if free_vars or extra_eqs:
        raise HessError(_singular(model, n_eq, n_var, free_vars, extra_eqs, spans, labels,
                                  unknown_spans or {}, incidence, unknowns, match))
    # equation i needs the equation that solves each unknown it uses
    solver_of = {int(match[i]): i for i in range(n_eq)}
    dep_rows, dep_cols = [], []
    for i, used in enumerate(incidence):
        for u in used:
            j = index.get(u)
            if j is not None and solver_of[j] != i:
                dep_rows.append(i)
                dep_cols.append(solver_of[j])
    dep = csr_matrix((np.ones(len(dep_rows)), (dep_rows, dep_cols)), shape=(n_eq, n_eq))
    n_comp, label = connected_components(dep, directed=True, connection="strong")
    members: list[list[int]] = [[] for _ in range(n_comp)]
    for i, c in enumerate(label):
        members[c].append(i)
    # topological order of the component DAG (Kahn), deterministic by smallest equation index
    first = [min(m) for m in members]
    needs = [0] * n_comp
    users: list[set[int]] = [set() for _ in range(n_comp)]
    for i, j in zip(dep_rows, dep_cols, strict=True):
        a, b = int(label[i]), int(label[j])
        if a != b and a not in users[b]:
            users[b].add(a)
            needs[a] += 1
    ready = [(first[c], c) for c in range(n_comp) if needs[c] == 0]
    heapq.heapify(ready)
    order: list[int] = []
    while ready:
        _, c = heapq.heappop(ready)
        order.append(c)
        for u in users[c]:
            needs[u] -= 1
            if needs[u] == 0:
                heapq.heappush(ready, (first[u], u))
    return [Block(tuple(sorted(members[c])),
                  tuple(unknowns[int(match[i])] for i in sorted(members[c]))) for c in order]


def _singular(model, n_eq, n_var, free_vars, extra_eqs, spans, labels, unknown_spans,
              incidence, unknowns, match) -> list[Diagnostic]:
    out = []
    if free_vars:
        where = unknown_spans.get(free_vars[0]) or (spans[0] if spans else Span(model))
        shown = ", ".join(f"'{v}'" for v in free_vars[:12]) + (" …" if len(free_vars) > 12
                                                                 else "")
        out.append(Diagnostic(
            where, f"'{model}' is under-determined: {n_eq} equations for {n_var} unknowns; "
                   f"nothing determines {shown}",
            ("add an equation for each, make it an input, or give it a value as a parameter",)))
    solver_of = {unknowns[int(j)]: i for i, j in enumerate(match) if j >= 0}
    for i in extra_eqs[:12]:
        text = labels[i] if labels else "this equation"
        clashes = sorted(u for u in incidence[i] if u in solver_of)
        out.append(Diagnostic(
            spans[i], f"'{model}' is over-determined: {text} has no unknown left to solve for"
                      f" ({n_eq} equations for {n_var} unknowns)" +
                      (": " + ", ".join(f"'{u}'" for u in clashes) +
                       (" is" if len(clashes) == 1 else " are") +
                       " already determined by other equations" if clashes else ""),
            ("remove it, or turn one of the quantities it fixes from a parameter or input "
             "into a variable",),
            notes=tuple(Note(spans[solver_of[u]], f"'{u}' is determined here")
                        for u in clashes[:4])))
    return out
