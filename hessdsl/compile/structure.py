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


def _entry(text: str) -> bytes:
    return text.encode() + b"\0"


def structure_key(flat: FlatModel, roles: dict[str, str], contract: Contract,
                  objectives: list[str]) -> str:
    """A digest of what the vehicle's and the topology's code is generated from."""
    h = hashlib.sha256()
    h.update(_entry(repr(sorted(roles.items()))))
    h.update(_entry(repr(objectives)))
    shape = contract.as_dict()
    shape.pop("cls")
    for store in shape["stores"]:
        store.pop("cls")
    h.update(_entry(repr(shape)))
    h.update(_equations(flat, roles))
    return h.hexdigest()


# the equations' and declarations' part of the key per (flat model, roles): a load asks for
# it twice per combination (the wiring's verdict, then the code), 3 ms each for the paper
# study's; the model is held so that its id is not reused while it is here
_EQUATIONS: dict[tuple, tuple[FlatModel, bytes]] = {}


def _equations(flat: FlatModel, roles: dict[str, str]) -> bytes:
    """The simulated components' equations and the declarations they use, as key text."""
    memo = (id(flat), roles["vehicle"], roles["topology"])
    if memo in _EQUATIONS:
        return _EQUATIONS[memo][1]
    simulated = {(roles["vehicle"],), (roles["topology"],)}
    parts = []
    names = {v.name for v in flat.variables.values() if v.owner[:1] in simulated}
    for eq in flat.equations:
        if eq.owner[:1] in simulated:
            parts.append(_entry(f"{eq.owner}:{_canonical(eq.lhs)}={_canonical(eq.rhs)}"))
            names |= references(eq.lhs) | references(eq.rhs)
    parts += [_entry(_declaration(flat, name)) for name in sorted(names)]
    if len(_EQUATIONS) >= 32:  # the models of a few loads (the TUI, the language server)
        _EQUATIONS.pop(next(iter(_EQUATIONS)))
    _EQUATIONS[memo] = (flat, b"".join(parts))
    return _EQUATIONS[memo][1]
