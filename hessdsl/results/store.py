"""The one result store: finished design points, optima per pair, traces; every view reads it."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from hessdsl.diagnostics import Diagnostic, Span
from hessdsl.model import units

KWH = 3.6e6  # J per kWh


def objective_unit(objective) -> tuple[str, float]:
    """The unit a point reports its objective total ``J`` in, and its size in SI: kWh for
    an energy, else the SI unit of the integral."""
    if objective.dims == units.unit("J", Span("")).dims:
        return "kWh", KWH
    return objective.unit, 1.0


def metric_names(stores) -> list[str]:
    """The reported quantities of results-json.md, per store by its component name."""
    def each(pattern):
        return [pattern.format(s) for s in stores]

    return ["J_E_kWh", "J_TCO_usd", *each("E_ec_{}_kWh"), *each("E_t_{}_kWh"), "E_shaft_kWh",
            "E_em_kWh", "E_loss_em_kWh", "E_loss_dc_kWh", *each("E_loss_{}_kWh"),
            "mass_cells_kg", *[k for st in stores for k in (f"Ns_{st}", f"Np_{st}")],
            *each("dSoC_{}"), *each("delta_{}"), *each("T_peak_{}_K")]


@dataclass
class Point:
    """One design point: a pair of cells, the swept values, and every reported quantity."""

    pair: tuple[str, ...]  # (the cell of each store, labels of other swept values …)
    chemistry: tuple[str, ...]  # of each store
    gamma: float | None  # None where the topology has no γ
    values: dict[str, float]  # swept values (all value sweeps, by path)
    feasible: bool
    reason: str | None
    metrics: dict[str, float]
    extra: dict[str, float] = field(default_factory=dict)  # E_he_abs_kWh, lam, …
    group: int = 0
    index: int = 0  # design index within the group
    cycle: int = 0  # index into Results.cycles
    column: int = 0  # column of this design in the time traces of its cycle
    topology: str = ""  # the topology's class
    stores: tuple[dict, ...] = ()  # name, class, cell, chemistry of every store
    # the reason as a Diagnostic where it cites a line of the model (None: it cites none, or
    # the point was read back from JSON, whose reason is text only)
    why: Diagnostic | None = field(default=None, compare=False)

    @property
    def store_names(self) -> list[str]:
        return [s["name"] for s in self.stores]

    @property
    def cells(self) -> tuple[str, ...]:
        """The cell of each store (the part of ``pair`` that names the cells)."""
        return self.pair[:len(self.stores)]

    def as_json(self) -> dict:
        out = {"gamma": _json_number(self.gamma), "feasible": self.feasible,
               "reason": self.reason}
        for k in metric_names(self.store_names):
            v = self.metrics.get(k)
            out[k] = _json_number(v) if self.feasible or k.startswith(("N", "mass")) else None
        out["J"] = _json_number(self.metrics.get("J")) if self.feasible else None
        if len(self.values) > 1:
            out["sweep"] = {k: _json_number(v) for k, v in self.values.items()}
        for k, v in self.extra.items():  # the shot co-states (of a feasible design only)
            if k.startswith("lam_") and k.endswith("_V"):
                out[k] = _json_number(v) if self.feasible else None
        return out


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", text).strip("_")


def pair_label(pair: tuple[str, ...], cells: int = 2) -> str:
    """'NCA_M35A-NMC_VTC4' (the first ``cells`` entries: a cell per store), then the labels
    of other swept values: '…__E_tot_75_kWh'."""
    return "__".join(["-".join(_safe(c) for c in pair[:cells]),
                      *[_safe(x) for x in pair[cells:]]])


def _json_number(v):
    if v is None:
        return None
    v = float(v)
    if not math.isfinite(v):
        return None
    if v.is_integer() and abs(v) < 2**53:
        return int(v) if abs(v) >= 1 or v == 0 else v
    return v


def _cycle_json(info: dict) -> dict:
    return {k: (_json_number(v) if isinstance(v, float) else v) for k, v in info.items()}


def efficiencies(p: Point) -> dict[str, float | None]:
    """Paper Table IV (paper-study §7) at a design point, per store by name, then the
    throughput efficiency of each store (topologies.md: 1 − E_loss/∫|P_ec| dt, meaningful
    also where one store charges another)."""
    m = p.metrics

    def ratio(a, b):
        return a / b if b and math.isfinite(a) and math.isfinite(b) and b != 0 else None

    through = p.extra.get("E_conv_abs_kWh", 0.0)
    out = {f"eff_{s}": ratio(m[f"E_t_{s}_kWh"], m[f"E_ec_{s}_kWh"]) for s in p.store_names}
    out["eff_dc"] = (1 - m["E_loss_dc_kWh"] / through) if through else None
    out["eff_em"] = ratio(m["E_shaft_kWh"], m["E_em_kWh"])
    for s in p.store_names:
        moved = p.extra.get(f"E_abs_{s}_kWh", 0.0)
        out[f"eff_through_{s}"] = (1 - m[f"E_loss_{s}_kWh"] / moved) if moved else None
    return out


def store_efficiency(e: dict, store: str) -> tuple[float | None, bool]:
    """What a table shows as ``store``'s efficiency, from :func:`efficiencies` ``e``: the
    paper's net-energy ratio E_t/E_ec (Table IV) where it is one, in (0, 1] (the store gave
    out more than it took in), else (its throughput efficiency, True): the ratio of a store
    that ends where it began (charge-sustaining, E_ec near 0: -129) or gains energy (1.10)
    is no efficiency."""
    net = e.get(f"eff_{store}")
    if net is not None and 0 < net <= 1:
        return net, False
    return e.get(f"eff_through_{store}"), True


@dataclass
class Results:
    study: str
    source: str
    objective: object  # the Objective minimised (hessdsl.compile.objectives)
    cycles: list[dict]  # name, repeat, distance_km, duration_s, steps of every cycle driven
    points: list[Point] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    traces: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)  # cycle -> (N, D)
    times: list[np.ndarray] = field(default_factory=list)  # per cycle: start of each interval
    method: str = "pmp"  # how the power split was solved: pmp, or dp (the global reference)
    reused: int = 0  # designs not solved again: their inputs were solved before (solve/reuse)
    # designs each kernel ran: (kernel, why not the vectorised one) -> count, a design once
    # per kernel call (solve/kernel.KernelUse: the scalar kernel may be 3x slower)
    kernels: dict[tuple[str, str | None], int] = field(default_factory=dict)

    def count_kernel(self, use) -> None:
        """Count a kernel call's designs (a solve/kernel.KernelUse) by its kernel."""
        key = (use.kernel, use.why)
        self.kernels[key] = self.kernels.get(key, 0) + use.designs

    @property
    def cycle(self) -> dict:
        """The cycle of the study; for a study that sweeps cycles, the first one."""
        return self.cycles[0]

    def cycle_of(self, point: Point) -> dict:
        return self.cycles[point.cycle]

    def time_of(self, point: Point) -> np.ndarray:
        """Start time of each interval of the point's cycle."""
        return self.times[point.cycle]

    def pairs(self) -> list[tuple[str, str]]:
        seen: list[tuple[str, str]] = []
        for p in self.points:
            if p.pair not in seen:
                seen.append(p.pair)
        return seen

    def cells_in(self, pair) -> int:
        """How many entries of ``pair`` name cells (one per store of its topology)."""
        return len(self.points_of(pair)[0].stores)

    def grid(self) -> tuple[list[tuple[str, ...]], list[tuple[str, ...]]]:
        """The cell combinations (a cell per store) and the combinations of the other swept
        values (cycle=…, E_tot=…; one empty one when nothing else is swept), in the order of
        the results: every pair is a cell combination followed by one such combination."""
        pairs = self.pairs()
        return (list(dict.fromkeys(p[:self.cells_in(p)] for p in pairs)),
                list(dict.fromkeys(p[self.cells_in(p):] for p in pairs)))

    def points_of(self, pair) -> list[Point]:
        return [p for p in self.points if p.pair == pair]

    def key_metric(self) -> str:
        """The metric the run minimised: the objective's total, in objective_unit."""
        return "J"

    def optimum(self, pair) -> Point | None:
        """The feasible point of least objective (ties: the smaller γ)."""
        key = self.key_metric()
        best = None
        for p in self.points_of(pair):
            if p.feasible and (best is None or p.metrics[key] < best.metrics[key]):
                best = p
        return best

    def binding_reason(self, pair) -> str:
        """Why a combination has no feasible design: the first failure among the designs whose
        sizing holds (the limit that binds once the power constraint is met), else the first."""
        pts = [p for p in self.points_of(pair) if not p.feasible and p.reason]
        sized = [p for p in pts if p.extra.get("design_constraints_ok")]
        return (sized or pts)[0].reason if pts else "no design points"

    def stores(self) -> list[str]:
        """Component names of the energy stores, in the order of the traces: every store has a
        state-of-charge trace ``SoC_<store>`` (empty for a run that kept no traces)."""
        keys = next(iter(self.traces.values()), {})
        return [k.removeprefix("SoC_") for k in keys if k.startswith("SoC_")]

    def trace(self, point: Point) -> dict[str, np.ndarray]:
        """Time traces of one point (requires a run with keep_traces=True)."""
        block = self.traces.get(point.cycle)
        if block is None:
            raise KeyError("this run kept no traces; run with keep_traces=True")
        return {k: np.asarray(v[:, point.column], dtype=float) for k, v in block.items()}

    # -- as data (hessdsl.results.frames): columns from the JSON contract, not fixed here;
    # frames is imported on use: it loads pyarrow (heavy) and builds on this module
    def to_pandas(self):
        """One row per design point as a pandas DataFrame (the `frames` extra)."""
        from hessdsl.results import frames  # pyarrow: heavy, on use only (see above)

        return frames.to_pandas(self)

    def to_arrow(self):
        """One row per design point as a pyarrow Table."""
        from hessdsl.results import frames  # pyarrow: heavy, on use only (see above)

        return frames.to_arrow(self)

    def traces_frame(self, point: Point, long: bool = False):
        """Time traces of one design as a DataFrame: wide (t_s and a column per quantity) or
        long (t_s, quantity, value)."""
        from hessdsl.results import frames  # pyarrow: heavy, on use only (see above)

        return frames.traces_frame(self, point, long)

    def to_json(self, version: str) -> dict:
        pairs = []
        for pair in self.pairs():
            pts = self.points_of(pair)
            best = self.optimum(pair)
            first = pts[0]
            entry = {}
            for st in first.stores:
                entry[st["name"]] = st["cell"]
                entry[f"{st['name']}_chemistry"] = st["chemistry"]
            entry.update({"topology": first.topology, "stores": [dict(s) for s in first.stores],
                          "points": [p.as_json() for p in pts], "optimum": None})
            if len(pair) > len(first.stores):
                entry["sweep"] = list(pair[len(first.stores):])
            if len(self.cycles) > 1:
                entry["cycle"] = _cycle_json(self.cycle_of(pts[0]))
            if best is not None:
                entry["optimum"] = {"gamma": _json_number(best.gamma),
                                    "J": _json_number(best.metrics["J"]),
                                    "J_E_kWh": _json_number(best.metrics["J_E_kWh"]),
                                    "J_TCO_usd": _json_number(best.metrics["J_TCO_usd"]),
                                    **{k: _json_number(v)
                                       for k, v in efficiencies(best).items()}}
            else:
                entry["no_feasible_design"] = self.binding_reason(pair)
            pairs.append(entry)
        return {
            "hessdsl_version": version, "study": self.study, "source": self.source,
            "objective": self.objective.name, "method": self.method,
            "objective_unit": objective_unit(self.objective)[0],
            "cycle": _cycle_json(self.cycle),
            **({"cycles": [_cycle_json(c) for c in self.cycles]} if len(self.cycles) > 1 else {}),
            "pairs": pairs,
            "timing_s": {k: round(v, 6) for k, v in self.timings.items()},
            "kernels": [{"kernel": k, "design_runs": n, "why": why}
                        for (k, why), n in self.kernels.items()],
        }
