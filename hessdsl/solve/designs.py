"""The designs of a study as the solver takes them: how far a run is, and groups of designs
sliced and joined (a chunk, a batch). The cycle each design drives is compile/cycle's."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hessdsl.compile.study import Group


@dataclass
class Progress:
    """How far a run is: designs done of the total, seconds since it began, and how many of
    the done were not solved again, their inputs solved before (solve/reuse)."""

    done: int
    total: int
    elapsed_s: float
    reused: int = 0


@dataclass
class Batch:
    """Designs solved together: same generated code and same cycle, from one or more groups."""

    group: Group  # the designs, merged into one group
    members: np.ndarray  # (n, 2): (group index, design index) of every design
    cycle: int  # index into Study.cycles


def subset(group: Group, idx: np.ndarray) -> Group:
    """The designs ``idx`` of a group (arrays sliced, everything else shared)."""
    def part(values: dict) -> dict:
        return {k: (v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (group.n,) else v)
                for k, v in values.items()}

    return replace(group, params=part(group.params), kernel_params=part(group.kernel_params),
                   value_points=[group.value_points[i] for i in idx])


def concatenate(parts: list[Group]) -> Group:
    """Groups with the same generated code as one group over all their designs."""
    first = parts[0]
    if len(parts) == 1:
        return first

    def joined(which) -> dict:
        out = {}
        for k, v in which(first).items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (first.n,):
                out[k] = np.concatenate([which(p)[k] for p in parts])
            else:
                out[k] = v
        return out

    return replace(first, params=joined(lambda g: g.params),
                   kernel_params=joined(lambda g: g.kernel_params),
                   value_points=[pt for p in parts for pt in p.value_points])
