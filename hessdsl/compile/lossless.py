"""The lossless twin of a topology (paper Fig. 5's ideal converter), read from the model: per
converter, the parameter whose declared bound makes the converter's loss vanish.

A converter's loss is its interface member ``P_loss`` (HESS.Converters.Converter); its own
equations define it (``P_loss = P_bat - P_bus``, ``P_bat = if ... then P_bus/eta ...``). The
loss is expanded through them into the converter's inputs and parameters, and every bounded
parameter is tried at each of its numeric bounds: where the loss simplifies to zero, that
bound is the lossless value. Nothing here knows a converter's class or parameter names."""

from __future__ import annotations

import sympy as sp

from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.diagnostics import Diagnostic, HessError
from hessdsl.lang import ast
from hessdsl.model.flat import FlatModel

LOSS = "P_loss"  # the interface member (HESS.Converters.Converter) that is the converter's loss
EXPANSIONS = 8  # substitutions through the converter's equations before giving up


def lossless_values(flat: FlatModel, converters: list[str]) -> dict[str, float]:
    """The parameter value (flat name -> SI value) that makes each converter lossless; a
    converter whose loss no single bound removes is an error at the equation of its loss."""
    out: dict[str, float] = {}
    for converter in converters:
        found = _lossless_bound(flat, converter)
        if found is None:
            loss = f"{converter}.{LOSS}"
            where = next((eq.span for eq in flat.equations if isinstance(eq.lhs, ast.Ref)
                          and eq.lhs.name[0] == loss), flat.variables[loss].span)
            raise HessError(Diagnostic(
                where, f"converter '{converter}' has no parameter whose declared bound "
                          f"makes its {LOSS} zero: its lossless twin is undefined",
                ("declare the bounds of its efficiency parameter, e.g. (min = 0, max = 1)",)))
        out[found[0]] = found[1]
    return out


def _lossless_bound(flat: FlatModel, converter: str) -> tuple[str, float] | None:
    owner = tuple(converter.split("."))
    defined = {eq.lhs.name[0]: to_sympy(eq.rhs) for eq in flat.equations
               if eq.owner == owner and isinstance(eq.lhs, ast.Ref)}
    loss = symbol(f"{converter}.{LOSS}")
    for _ in range(EXPANSIONS):
        names = {str(s) for s in loss.free_symbols} & defined.keys()
        if not names:
            break
        loss = loss.subs({symbol(n): defined[n] for n in names})
    for var in flat.variables.values():
        if not (var.is_parameter and var.base_type == "Real" and var.owner == owner):
            continue
        for bound in (var.max, var.min):
            value = to_sympy(bound) if isinstance(bound, ast.Num) and bound.unit is None \
                else None  # a plain number: with a unit it is not yet in SI
            if value is not None and sp.simplify(loss.subs(symbol(var.name), value)) == 0:
                return var.name, float(value)
    return None
