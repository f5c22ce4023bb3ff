"""Each objective's generated functions, made when a run first minimises it: a first run
derives (with SymPy) and compiles only the objective it solves, not every one the topology
declares.

The topology's cached code holds, per objective, its rate as text (compile/power_split); the
objective's functions (compile/objective_code) are cached apart, keyed by that text, so
combinations that share a rate share them. A group's ``split`` is the view of one objective:
the topology's functions plus that objective's (and, where it has no closed-form minimiser,
the first other objective's that has, which starts its Newton iteration: solve/kernel), so the
kernel of an objective is the same text whatever else the process has run.
"""

from __future__ import annotations

import json
from dataclasses import replace

from hessdsl.compile import cache
from hessdsl.compile.codegen import load_functions
from hessdsl.model.flat import FlatModel

_PARTS = ("source", "array_source", "args", "outputs", "closed")


class ObjectiveCode:
    """The objective functions of one group's code (shared by its subsets and views)."""

    def __init__(self, flat: FlatModel, control: str | None, topology: dict):
        self.flat = flat
        self.control = control
        self.topology = topology  # the split without objective functions
        self._payloads: dict[str, dict] = {}
        self._views: dict[str, tuple[dict, dict]] = {}

    def _payload(self, key: str) -> dict:
        """The functions of objective ``key``: cached, or derived now (SymPy)."""
        if key not in self._payloads:
            rate = self.topology["objective_rates"][key]
            if "code" in rate:  # derived with the topology's code (compile/power_split._rates)
                self._payloads[key] = rate["code"]
                return rate["code"]
            k = cache.key("objective", key, self.control, rate["rate"],
                          json.dumps(rate["co_states"]))
            payload = cache.load(k, "objectives")
            if not (isinstance(payload, dict) and all(p in payload for p in _PARTS)):
                # SymPy, on a miss only: a cached objective loads without it
                from hessdsl.compile.objective_code import objective_code, read_rate

                payload = objective_code(key, self.control, read_rate(rate["rate"], self.flat),
                                         rate["co_states"])
                cache.store(k, payload, "objectives")
            self._payloads[key] = payload
        return self._payloads[key]

    def _covering(self, key: str) -> list[str]:
        """``key``, and the first other objective with closed-form minimisers if it has none."""
        rates = self.topology["objective_rates"]
        if key not in rates:
            return []
        if self._payload(key)["closed"]:
            return [key]
        guide = next((k for k in rates if k != key and self._payload(k)["closed"]), None)
        return [key] if guide is None else [key, guide]

    def view(self, key: str) -> tuple[dict, dict]:
        """(split, functions over numpy arrays) of the objective ``key``."""
        if key not in self._views:
            split = dict(self.topology, objective=key, args=dict(self.topology["args"]),
                         outputs=dict(self.topology["outputs"]), closed_form=[],
                         topology_source=self.topology["source"], objective_source="",
                         objective_functions=[])
            for k in self._covering(key):
                part = self._payload(k)
                split["source"] += "\n" + part["source"]
                split["objective_source"] += "\n" + part["source"]
                split["objective_functions"] += list(part["args"])
                split["array_source"] += "\n" + part["array_source"]
                split["args"].update(part["args"])
                split["outputs"].update(part["outputs"])
                if part["closed"]:
                    split["closed_form"].append(k)
            self._views[key] = split, load_functions(split["array_source"])
        return self._views[key]


def with_objective(group, objective):
    """``group`` (compile/study.Group) with the generated functions of ``objective`` (an
    Objective, or its key): itself where they are its own (a group rebuilt on a worker has
    only the view it was sent)."""
    key = objective if isinstance(objective, str) else objective.key
    if group.split.get("objective") == key or group.code is None:
        return group
    split, functions = group.code.view(key)
    return replace(group, split=split, functions=functions)
