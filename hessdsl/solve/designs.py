"""The designs of a study as the solver takes them: the drive cycle each design runs
(read once per distinct cycle), and groups of designs sliced and joined (a chunk, a batch)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hessdsl import diskcache
from hessdsl.compile.study import Group
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.solve import cycle as cycles


@dataclass
class Progress:
    """How far a run is: designs done of the total, seconds since it began, and how many of
    the done were not solved again, their inputs solved before (solve/reuse)."""

    done: int
    total: int
    elapsed_s: float
    reused: int = 0


CYCLE_SETTINGS = ("file", "time_column", "speed_column", "grade_column", "time_scale",
                  "grade", "repeat")  # the parameters of HESS.Cycles.Cycle the solver reads


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """One distinct cycle of a study, as driven (after repeat, time scale and grade)."""

    name: str
    repeat: int
    samples: cycles.CycleSamples
    intervals: cycles.Intervals

    def info(self) -> dict:
        return {"name": self.name, "repeat": self.repeat,
                "distance_km": self.samples.distance_m / 1e3,
                "duration_s": self.samples.duration_s, "steps": self.intervals.n}


@dataclass
class Batch:
    """Designs solved together: same generated code and same cycle, from one or more groups."""

    group: Group  # the designs, merged into one group
    members: np.ndarray  # (n, 2): (group index, design index) of every design
    cycle: int  # index into Study.cycles


def cycle_settings(group: Group) -> list[tuple]:
    """The cycle of every design of a group: (class, folder of the .hess file that names the
    CSV, where it names it, settings...).

    Settings may be swept (e.g. ``sweep cycle.grade in {0, 0.02};``), so they are read per
    design; designs with equal settings share one loaded cycle."""
    c = group.roles["cycle"]
    var = group.flat.variables[f"{c}.file"]
    if var.value is None:
        raise HessError(Diagnostic(var.span, f"cycle '{c}' has no file",
                                   ("set file = \"my_cycle.csv\" or use a shipped cycle",)))
    columns = []
    for name in CYCLE_SETTINGS:
        value = group.params[f"{c}.{name}"]
        columns.append([value] * group.n if isinstance(value, str) else
                       np.broadcast_to(np.asarray(value, dtype=float), (group.n,)).tolist())
    head = (group.flat.components[c].rsplit(".", 1)[-1], str(Path(var.value_file).parent),
            getattr(var.value, "span", None) or var.span)
    return [head + row for row in zip(*columns, strict=True)]


def load_cycle(settings: tuple, span: Span) -> DriveCycle:
    """Read and prepare the cycle one :func:`cycle_settings` row describes: from the cache
    folder while the file's bytes, the settings and hessdsl's code are unchanged (the CSV
    reader checks every cell: 9 ms of a warm run for the paper study's cycle)."""
    folder, file = settings[1], settings[3]
    try:  # where the study names the cycle (settings[2]) only words errors
        key = diskcache.digest(diskcache.package_digest(), repr(settings[:2] + settings[3:]),
                               (Path(folder) / file).read_bytes())
    except OSError:  # the reader words what is wrong with the file
        return _read_cycle(settings, span)
    cycle = diskcache.load_pickle("cycles", key)
    if not isinstance(cycle, DriveCycle):
        cycle = _read_cycle(settings, span)
        diskcache.store_pickle("cycles", key, cycle)
    return cycle


def _read_cycle(settings: tuple, span: Span) -> DriveCycle:
    name, folder, named_at, file, time_col, speed_col, grade_col, scale, grade, n = settings
    path = Path(folder) / file
    try:
        samples = cycles.read_cycle_csv(path, time_col, speed_col, grade_col or None, name=name)
    except HessError as err:
        if any(d.span.line for d in err.diagnostics):
            raise  # a problem inside the CSV: its own line and column say where
        # the file itself (missing, empty, unreadable): point at where the study names it
        raise HessError([Diagnostic(named_at, f"{d.message}: {path}", (
            *d.hints, f"the path is relative to the folder of {Path(named_at.path).name}"))
            for d in err.diagnostics]) from None
    if scale != 1:
        samples = cycles.scale_time(samples, scale, span=span)
    if grade:
        samples = cycles.with_grade(samples, grade, span=span)
    if n != int(n):
        raise HessError(Diagnostic(span, f"repeat must be a whole number, found {n:g}"))
    if n != 1:
        samples = cycles.repeat(samples, int(n), span=span)
    return DriveCycle(name, int(n), samples, cycles.intervals(samples))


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
