"""What the generated code of a combination is made from, with the parameters' values left out:
the key of the code cache (compile/cache).

Generated code depends on the equations of the vehicle and the topology, on the declarations
they use (variability, type, dimensions, states and whether they have a start value, which
variables have limits) and on the contract read from them. Parameter values, start values and
the values of limits are runtime arrays: editing them keeps the key, and the few forms nominal
values chose are re-judged at load (compile/nominal). Literal numbers and table points in the
equations are part of the structure (they are written into the code).
"""

from __future__ import annotations

import dataclasses
import hashlib

from hessdsl.compile.contract import Contract
from hessdsl.lang import ast
from hessdsl.model.evaluate import references
from hessdsl.model.flat import FlatModel

_FIELDS: dict[type, tuple[str, ...]] = {}  # a node class's fields but its span


def _canonical(e) -> str:
    """An expression as text that differs exactly when the expression does (spans and the
    spelling of numbers left out; a number is its SI value)."""
    kind = type(e)
    if kind is ast.Num:
        return repr(float(e.value))
    if kind is tuple:
        return "(" + ",".join(map(_canonical, e)) + ")"
    names = _FIELDS.get(kind)
    if names is None:
        names = _FIELDS[kind] = tuple(f.name for f in dataclasses.fields(kind)
                                      if f.name != "span") \
            if dataclasses.is_dataclass(kind) else ()
    if not names:
        return repr(e)
    return kind.__name__ + "(" + ",".join(_canonical(getattr(e, n)) for n in names) + ")"


def _declaration(flat: FlatModel, name: str) -> str:
    v = flat.variables.get(name)
    if v is None:
        return f"{name}:?"
    # a state needs a start value; another variable's start only steers a judged choice
    return (f"{name}:{v.variability}:{v.base_type}:{v.dims}:{v.owner}:{v.is_state}:"
            f"{v.is_state and v.start is not None}:{v.min is not None}:{v.max is not None}")


def structure_key(flat: FlatModel, roles: dict[str, str], contract: Contract,
                  objectives: list[str]) -> str:
    """A digest of what the vehicle's and the topology's code is generated from."""
    simulated = {(roles["vehicle"],), (roles["topology"],)}
    h = hashlib.sha256()

    def add(text: str) -> None:
        h.update(text.encode())
        h.update(b"\0")

    add(repr(sorted(roles.items())))
    add(repr(objectives))
    shape = contract.as_dict()
    shape.pop("cls")
    for store in shape["stores"]:
        store.pop("cls")
    add(repr(shape))
    names = {v.name for v in flat.variables.values() if v.owner[:1] in simulated}
    for eq in flat.equations:
        if eq.owner[:1] in simulated:
            add(f"{eq.owner}:{_canonical(eq.lhs)}={_canonical(eq.rhs)}")
            names |= references(eq.lhs) | references(eq.rhs)
    for name in sorted(names):
        add(_declaration(flat, name))
    return h.hexdigest()
