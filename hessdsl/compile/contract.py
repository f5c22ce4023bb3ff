"""The solver's contract with a storage topology, read from the model by interface.

The interfaces live in the standard library, not here: `HESS.Topologies.Topology` (the
demand, the mass, its declared objectives), `HESS.Packs.Storage` (what a store exposes) and
`HESS.Converters.Converter` (what a converter exposes). Python knows those three class names
and the members they declare (the STORE and CONVERTER tuples mirror the .hess files; a test
checks they agree); everything else (how many stores, their names, the wiring, the controls)
comes from the user's model:

- the stores and converters are the topology's components whose class extends the interface;
- the demand is the topology input that shares its name with a variable the vehicle computes,
  the mass fed back is the vehicle input that shares its name with a topology parameter;
- the controls are the topology's other inputs (free: the solver chooses them);
- the objectives are what the topology declares (`objective energy(rate = energy)`) and
  what the study writes: hessdsl.compile.objectives, the one registry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.model.flat import FlatModel

TOPOLOGY = "HESS.Topologies.Topology"
STORAGE = "HESS.Packs.Storage"
CONVERTER = "HESS.Converters.Converter"

# members of HESS.Packs.Storage the solver reads, per store
STORE_PARAMETERS = ("strings", "series", "E_store", "m_store", "sustained")
STORE_VARIABLES = ("P", "V", "I", "Voc", "SoC", "T", "ageing")
# members of HESS.Converters.Converter the solver reads, per converter
CONVERTER_VARIABLES = ("P_bus", "P_bat", "P_loss")


@dataclass
class Store:
    name: str  # component name inside the topology ("hp")
    path: str  # flat path ("hess.hp")
    cls: str  # its class
    states: list[str] = field(default_factory=list)  # the states below it

    def var(self, member: str) -> str:
        return f"{self.path}.{member}"


@dataclass
class Contract:
    """What the solver reads from one topology (JSON-serialisable: cached with the code)."""

    topology: str  # component path ("hess")
    cls: str  # its class
    demand: str  # flat name of the demand input
    vehicle_demand: str  # the vehicle variable bound to it
    mass: tuple[str, str] | None  # (topology parameter, vehicle input) fed back, or None
    controls: list[str]
    stores: list[Store]
    converters: list[str]  # flat paths

    def store_of(self, name: str) -> Store | None:
        """The store a flat variable belongs to (None: the topology's own or a converter's)."""
        for s in self.stores:
            if name.startswith(s.path + "."):
                return s
        return None

    def sustained(self, params: dict) -> list[Store]:
        """The stores a charge-sustaining objective brings back to their start SoC."""
        return [s for s in self.stores
                if bool(np.any(np.asarray(params.get(s.var("sustained"), False))))]

    def as_dict(self) -> dict:
        return asdict(self)


def declaration_span(study_node, component: str, default: Span) -> Span:
    """Where the study declares ``component`` (its first path segment)."""
    for d in getattr(study_node, "declarations", ()):
        if d.name == component.split(".", 1)[0]:
            return d.span
    return default


def read_contract(flat: FlatModel, topology: str, vehicle: str, span: Span) -> Contract:
    """The contract of component ``topology``; a topology the solver cannot handle is a
    Diagnostic at ``span`` (where the study declares it)."""
    owner = tuple(topology.split("."))
    children = [p for p in flat.components if p.startswith(topology + ".")
                and "." not in p[len(topology) + 1:]]
    stores = [Store(p.rsplit(".", 1)[-1], p, flat.components[p])
              for p in children if STORAGE in flat.component_bases.get(p, ())]
    converters = [p for p in children if CONVERTER in flat.component_bases.get(p, ())]
    for s in stores:
        s.states = [v.name for v in flat.states() if v.name.startswith(s.path + ".")]
    inputs = [v.name for v in flat.variables.values()
              if v.owner == owner and v.variability == "input"]
    car = {n.rsplit(".", 1)[-1]: n for n, v in flat.variables.items()
           if v.owner == (vehicle,)}
    bound = [i for i in inputs if i.rsplit(".", 1)[-1] in car
             and flat.variables[car[i.rsplit(".", 1)[-1]]].variability != "input"]
    problems = []
    if not stores:
        problems.append(Diagnostic(span, f"topology '{topology}' has no store: declare a "
                                          f"component whose class extends {STORAGE}"))
    if len(bound) != 1:
        problems.append(Diagnostic(span, f"topology '{topology}' must have one input bound to "
                                          f"the vehicle's demand (found {len(bound)})",
                                   (f"extend {TOPOLOGY}",)))
    controls = [i for i in inputs if i not in bound]
    mass = None
    for n, v in flat.variables.items():
        leaf = n.rsplit(".", 1)[-1]
        if v.owner == (vehicle,) and v.variability == "input" and \
                f"{topology}.{leaf}" in flat.variables and \
                flat.variables[f"{topology}.{leaf}"].is_parameter:
            mass = (f"{topology}.{leaf}", n)
    if problems:
        raise HessError(problems)
    demand = bound[0]
    return Contract(topology, flat.components[topology], demand,
                    car[demand.rsplit(".", 1)[-1]], mass, controls, stores, converters)
