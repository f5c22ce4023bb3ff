"""Connection sets (Modelica 3, chapter 9): the equations `connect()` stands for.

Every connector instance takes part twice: as an *inside* connector (seen from the model that
contains its component) and, in the model that declares it, as an *outside* connector. The
connect() statements join these elements into sets; for each set of two or more, the
potential variables are equal and the flow variables sum to zero (inside ones counted +,
outside ones -). A flow variable whose inside element is connected to nothing is zero: no
current leaves through a pin nothing is attached to. The top model's own connectors are
where its user connects it: their flows stay free, and `hess check` counts them as the
equations a connection will add (Modelica's local balance).
"""

from __future__ import annotations

from dataclasses import dataclass

from hessdsl.diagnostics import Span
from hessdsl.lang import ast
from hessdsl.model.flat import FlatEquation


@dataclass
class Connection:
    """One connect(a, b): each side a connector instance and whether it is outside (declared
    in the model that writes the connect) or inside (in one of its components)."""

    a: object  # elaborate.Instance of a connector
    a_outside: bool
    b: object
    b_outside: bool
    span: Span
    owner: tuple[str, ...]


def variables(connector) -> tuple[list, list]:
    """(potential, flow) variable slots of a connector instance, in declaration order;
    parameters, constants, inputs and outputs are not connection variables."""
    potential, flow = [], []
    for el in connector.elements.values():
        for slot in getattr(el, "items", (el,)):
            if not hasattr(slot, "decl"):
                continue  # a component in a connector: refused where the connector is made
            if slot.decl.variability != "variable" or "output" in slot.decl.prefixes:
                continue
            (flow if "flow" in slot.decl.prefixes else potential).append(slot)
    return potential, flow


def equations(connectors: list, connections: list[Connection]
              ) -> tuple[list[FlatEquation], list[str]]:
    """The connection equations, and the flows of the top model's own connectors."""
    parent: dict[tuple[int, bool], tuple[int, bool]] = {}

    def find(k):
        while parent.setdefault(k, k) != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    members: dict[tuple[int, bool], tuple] = {}
    first_span: dict[tuple[int, bool], Connection] = {}
    for c in connections:
        ka, kb = (id(c.a), c.a_outside), (id(c.b), c.b_outside)
        members[ka], members[kb] = (c.a, c.a_outside), (c.b, c.b_outside)
        first_span.setdefault(ka, c)
        first_span.setdefault(kb, c)
        parent[find(ka)] = find(kb)
    sets: dict[tuple[int, bool], list] = {}
    for k in members:
        sets.setdefault(find(k), []).append(k)
    out: list[FlatEquation] = []
    for keys in sets.values():
        if len(keys) < 2:
            continue
        where = first_span[keys[0]]
        span, owner = where.span, where.owner

        def ref(slot, span=span):
            return ast.Ref((slot.flat.name,), span=span)

        insts = [members[k] for k in keys]
        slots = [variables(inst) for inst, _ in insts]
        for i, head in enumerate(slots[0][0]):
            for other in slots[1:]:
                out.append(FlatEquation(ref(head), ref(other[0][i]), span, owner))
        for i in range(len(slots[0][1])):
            terms = []
            for (_, outside), (_, flows) in zip(insts, slots, strict=True):
                term = ref(flows[i])
                terms.append(ast.Unary("-", term, span=span) if outside else term)
            total = terms[0]
            for t in terms[1:]:
                total = ast.Binary("+", total, t, span=span)
            out.append(FlatEquation(total, ast.Num(0.0, "0", span=span), span, owner,
                                    "flows of a connection set sum to zero"))
    connected = {k for keys in sets.values() if len(keys) >= 2 for k in keys}
    boundary: list[str] = []
    for inst in connectors:
        if (id(inst), False) in connected:
            continue
        if len(inst.path) <= 1:  # the top model's connectors (or the top connector itself)
            boundary.extend(slot.flat.name for slot in variables(inst)[1])
            continue
        for slot in variables(inst)[1]:
            out.append(FlatEquation(ast.Ref((slot.flat.name,), span=slot.flat.span),
                                    ast.Num(0.0, "0", span=slot.flat.span), slot.flat.span,
                                    inst.path, "an unconnected flow is zero"))
    return out, boundary
