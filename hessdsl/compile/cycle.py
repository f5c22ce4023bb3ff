"""Drive cycles: a strict CSV reader, repetition and time scaling, discretisation, and the
cycle every design of a study drives (its settings read off the elaborated model, each
distinct one read once, from the cache folder while its file and settings are unchanged).
`hess check` reads them as `hess run` does, so a cycle the reader refuses is an error before
any solving, at the line that sets it.

A drive cycle is a speed trace v_k at strictly increasing times t_k, with a road grade
(rise over run) per sample. :func:`read_cycle_csv` reads one from a CSV file and reports
every problem as a :class:`~hessdsl.diagnostics.HessError` whose span names the file and the
1-based line; ``Span.column`` is the 1-based index of the offending cell (CSV field), or 1
when the whole line is at fault. File-level problems (missing file, empty file) have line 0.

:func:`intervals` turns samples into the intervals the vehicle model works on
(paper-study §1): for k = 0..N-2, dt = t[k+1]-t[k], v̄ = (v[k]+v[k+1])/2,
a = (v[k+1]-v[k])/dt.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hessdsl import diskcache
from hessdsl.csvtable import missing_column, not_increasing, read_table
from hessdsl.diagnostics import Collector, Diagnostic, HessError, Note, Span, error
from hessdsl.model.flat import FlatModel

DEFAULT_MAX_SAMPLES = 2_000_000
"""Files with more samples than this are refused (about 23 days at 1 Hz)."""


def _readonly(a) -> np.ndarray:
    out = np.array(a, dtype=np.float64)  # always a copy: callers cannot alias our data
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class CycleSamples:
    """A sampled drive cycle: times ``t`` (s), speeds ``v`` (m/s), ``grade`` (rise/run).

    ``source`` says where it came from (a file path, or a description after
    :func:`repeat` etc.). The arrays are read-only float64 copies. Equality is identity
    (numpy arrays have no single truth value); compare the arrays to compare cycles.
    """

    name: str
    t: np.ndarray
    v: np.ndarray
    grade: np.ndarray
    source: str

    def __post_init__(self) -> None:
        t, v, grade = _readonly(self.t), _readonly(self.v), _readonly(self.grade)
        if t.ndim != 1 or t.shape != v.shape or t.shape != grade.shape:
            raise ValueError(
                f"t, v and grade must be 1-D arrays of one length, got shapes "
                f"{t.shape}, {v.shape}, {grade.shape}"
            )
        if t.size < 2:
            raise ValueError(f"a drive cycle needs at least 2 samples, got {t.size}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "grade", grade)

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, in s."""
        return float(self.t[-1] - self.t[0])

    @functools.cached_property  # read by every chunk of a sweep
    def distance_m(self) -> float:
        """Distance driven, in m: the trapezoid rule of v over t (exact for the intervals)."""
        with np.errstate(over="ignore"):  # absurd samples: inf, reported where it matters
            return float(np.trapezoid(self.v, self.t))


@dataclass(frozen=True, eq=False)
class Intervals:
    """The cycle as N-1 intervals: start time ``t0`` (s), length ``dt`` (s), mean speed
    ``v_mean`` (m/s), constant acceleration ``accel`` (m/s²) and ``grade`` (mean of the two
    endpoint grades)."""

    t0: np.ndarray
    dt: np.ndarray
    v_mean: np.ndarray
    accel: np.ndarray
    grade: np.ndarray

    @property
    def n(self) -> int:
        """Number of intervals (samples - 1)."""
        return int(self.dt.size)


def intervals(c: CycleSamples) -> Intervals:
    """Discretise samples into intervals (paper-study §1), vectorised."""
    t, v, g = c.t, c.v, c.grade
    dt = np.diff(t)
    with np.errstate(over="ignore"):  # subnormal steps: inf accelerations, refused downstream
        accel = np.diff(v) / dt
    return Intervals(
        t0=_readonly(t[:-1]),
        dt=_readonly(dt),
        v_mean=_readonly(0.5 * v[:-1] + 0.5 * v[1:]),  # = (v0 + v1)/2, without overflow
        accel=_readonly(accel),
        grade=_readonly(0.5 * g[:-1] + 0.5 * g[1:]),
    )


# --------------------------------------------------------------------------- transforms


def repeat(
    c: CycleSamples,
    n: int,
    *,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    span: Span | None = None,
) -> CycleSamples:
    """Drive ``c`` ``n`` times back to back.

    Copy i (0-based) is shifted in time by i·(t[-1]-t[0]); every copy after the first drops
    its first sample, which falls on the same instant as the last sample before it. So
    5 × WLTC 3b (1801 samples, 1800 s) gives 9001 samples, 9000 intervals and 9000 s.

    If the cycle does not end at the speed it starts with, the copies are still joined:
    the dropped first sample is replaced by the previous copy's last one, so the first
    interval of each later copy runs from v[-1] to v[1] (an acceleration the original
    cycle does not have). Standard cycles start and end at standstill, where this is exact.

    ``span`` locates the repeat count for error messages (e.g. ``repeat = 5`` in a study).
    """
    span = span or Span(c.source)
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise error(span, f"repeat count must be a whole number, got {n!r}")
    n = int(n)
    if n < 1:
        raise error(span, f"repeat count must be at least 1, got {n}")
    if n == 1:
        return c
    total = len(c) + (n - 1) * (len(c) - 1)
    if total > max_samples:
        raise error(
            span,
            f"repeating '{c.name}' {n} times gives {total} samples, more than the limit "
            f"of {max_samples}",
            "use a smaller repeat count",
        )
    period = c.t[-1] - c.t[0]
    shifts = period * np.arange(1, n, dtype=np.float64)[:, None]
    t = np.concatenate([c.t, (c.t[1:][None, :] + shifts).ravel()])
    v = np.concatenate([c.v, np.tile(c.v[1:], n - 1)])
    grade = np.concatenate([c.grade, np.tile(c.grade[1:], n - 1)])
    return CycleSamples(f"{c.name} x{n}", t, v, grade, f"{c.source} (repeated {n}x)")


def scale_time(c: CycleSamples, factor: float, *, span: Span | None = None) -> CycleSamples:
    """Stretch the time axis by ``factor`` (> 0): t = t[0] + (t - t[0])·factor.

    Speeds are kept as they are, so the distance and the duration both scale by
    ``factor`` and the accelerations by 1/factor. (For a cycle starting at t = 0 this is
    simply t *= factor.)
    """
    span = span or Span(c.source)
    factor = float(factor)
    if not np.isfinite(factor) or factor <= 0:
        raise error(span, f"time scale factor must be a finite number > 0, got {factor!r}")
    with np.errstate(over="ignore"):
        t = c.t[0] + (c.t - c.t[0]) * factor
    if not np.all(np.isfinite(t)):
        raise error(span, f"time scale factor {factor:g} makes the sample times overflow")
    if not np.all(np.diff(t) > 0):
        raise error(span, f"time scale factor {factor:g} makes sample times coincide "
                          "(the steps become shorter than floating point resolves)")
    return CycleSamples(c.name, t, c.v, c.grade, f"{c.source} (time x{factor:g})")


def with_grade(c: CycleSamples, grade: float, *, span: Span | None = None) -> CycleSamples:
    """Add a constant road grade (rise/run, dimensionless; 0.05 is 5 % uphill)."""
    span = span or Span(c.source)
    grade = float(grade)
    if not np.isfinite(grade):
        raise error(span, f"grade must be a finite number, got {grade!r}")
    with np.errstate(over="ignore"):
        total = c.grade + grade
    if not np.all(np.isfinite(total)):
        raise error(span, f"grade {grade:g} added to the cycle's grades overflows")
    return CycleSamples(c.name, c.t, c.v, total, f"{c.source} (grade {grade:+g})")


# --------------------------------------------------------------------------- CSV reader


def read_cycle_csv(
    path: str | os.PathLike[str],
    time_column: str = "cycSecs",
    speed_column: str = "cycMps",
    grade_column: str | None = "cycGrade",
    name: str | None = None,
    *,
    grade_required: bool = False,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    named_at: dict[str, Span] | None = None,
    renamed_by: dict[str, str] | None = None,
) -> CycleSamples:
    """Read a drive cycle from a CSV file with a header row (hessdsl/csvtable.py).

    Accepts UTF-8 with or without a byte-order mark, CRLF or LF line ends, extra columns
    (ignored), quoted cells and blank lines (skipped). Time is in s, speed in m/s, grade in
    rise/run. ``grade_column=None``, or a grade column absent from the file while
    ``grade_required`` is false (the default), means grade 0 everywhere.

    Raises :class:`HessError` naming the file and line for: a missing or unreadable file,
    an empty file, a missing header, missing columns (with the columns found and a
    did-you-mean), ragged rows, bytes that are not UTF-8, empty or non-numeric cells,
    NaN/inf, negative speeds, times that are not strictly increasing, fewer than 2 samples
    and more than ``max_samples`` samples. ``named_at``: where a model sets a column's name
    (by role: time, speed, grade); a column the header lacks is an error there, the header
    its note. ``renamed_by``: the setting that would name a column left at its default (a
    hint where the header lacks it).
    """
    if max_samples < 2:
        raise ValueError(f"max_samples must be at least 2, got {max_samples}")
    spath = os.fspath(path)
    example = f"'{time_column},{speed_column}" + (f",{grade_column}'" if grade_column else "'")

    def choose(header: list[str], header_line: int) -> list[tuple[int, str]]:
        missing: list[Diagnostic] = []

        def find(column: str, role: str, required: bool) -> int | None:
            matches = [i for i, h in enumerate(header) if h == column]
            if len(matches) > 1:
                raise error(
                    Span(spath, header_line, matches[1] + 1),
                    f"column '{column}' ({role}) appears {len(matches)} times in the header",
                )
            if matches:
                return matches[0]
            if required:
                found = missing_column(spath, header_line, header, column,
                                       f"column '{column}' ({role}) not found in the header")
                if named_at and role in named_at:  # the user's name of it: the mistake
                    found = replace(found, span=named_at[role], notes=(
                        Note(found.span, f"the header of {Path(spath).name}"),))
                elif renamed_by and role in renamed_by:
                    found = replace(found, hints=(*found.hints, f"or name the file's {role} "
                                    f"column in the cycle: {renamed_by[role]} = \"…\""))
                missing.append(found)
            return None

        i_t = find(time_column, "time", True)
        i_v = find(speed_column, "speed", True)
        i_g = find(grade_column, "grade", grade_required) if grade_column is not None else None
        if missing:
            raise HessError(missing)
        return [(i_t, time_column), (i_v, speed_column)] + (
            [(i_g, grade_column)] if i_g is not None else [])

    table = read_table(
        spath, "drive cycle", choose, max_rows=max_samples,
        empty_hint=f"expected a header row such as '{time_column},{speed_column}' followed by "
                   "one row per sample",
        header_hint=f"add a first line naming the columns, e.g. {example}",
        too_many_hint="resample the cycle, or pass a larger max_samples to read_cycle_csv",
    )
    n = len(table)
    if n < 2:
        where = Span(spath, int(table.lines[-1]) if n else table.header_line, 1)
        got = "no data rows" if n == 0 else "only 1 sample"
        raise error(where, f"{got}: a drive cycle needs at least 2 samples")
    i_t, i_v, *rest = table.values
    t, v = table.values[i_t], table.values[i_v]
    grade = table.values[rest[0]] if rest else np.zeros(n)

    negative = Collector("negative speeds")
    for k in np.flatnonzero(v < 0):
        negative.add(
            table.span(k, i_v),
            f"negative speed {v[k]:g} m/s in column '{speed_column}'",
            "speeds must be >= 0; a drive cycle has no reverse gear",
        )
    problems = negative.diagnostics() + not_increasing(table, i_t)
    if problems:
        raise HessError(problems)
    return CycleSamples(name if name is not None else Path(spath).stem, t, v, grade, spath)


# --------------------------------------------------------------------------- a study's cycles


COLUMN_ROLES = ("time", "speed", "grade")  # each named by the setting <role>_column
CYCLE_SETTINGS = ("file", "time_column", "speed_column", "grade_column", "time_scale",
                  "grade", "repeat")  # the parameters of HESS.Cycles.Cycle the solver reads


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """One distinct cycle of a study, as driven (after repeat, time scale and grade)."""

    name: str
    repeat: int
    samples: CycleSamples
    intervals: Intervals

    def info(self) -> dict:
        return {"name": self.name, "repeat": self.repeat,
                "distance_km": self.samples.distance_m / 1e3,
                "duration_s": self.samples.duration_s, "steps": self.intervals.n}


def cycle_settings(flat: FlatModel, params: dict, roles: dict, n: int) -> list[tuple]:
    """The cycle of each of the n designs of a class combination (its elaborated model,
    parameters over the designs and roles): (class, folder of the .hess file that names the
    CSV, where it names it, settings...).

    Settings may be swept (e.g. ``sweep cycle.grade in {0, 0.02};``), so they are read per
    design; designs with equal settings share one loaded cycle."""
    c = roles["cycle"]
    var = flat.variables[f"{c}.file"]
    if var.value is None:
        raise HessError(Diagnostic(var.span, f"cycle '{c}' has no file",
                                   ("set file = \"my_cycle.csv\" or use a shipped cycle",)))
    columns = []
    for name in CYCLE_SETTINGS:
        value = params[f"{c}.{name}"]
        columns.append([value] * n if isinstance(value, str) else
                       np.broadcast_to(np.asarray(value, dtype=float), (n,)).tolist())
    head = (flat.components[c].rsplit(".", 1)[-1], str(Path(var.value_file).parent),
            _value_span(var))
    return [head + row for row in zip(*columns, strict=True)]


@dataclass(frozen=True)
class SettingSpans:
    """Where each cycle setting gets its value (the study's sweep of it, else the modifier
    or declaration that sets it): what an error in a setting points at. ``given``: the
    settings a model or a sweep sets, not left at their declaration's default."""

    at: dict[str, Span]
    given: frozenset[str]


def setting_spans(flat: FlatModel, roles: dict, sweeps) -> SettingSpans:
    """The :class:`SettingSpans` of the cycle of a class combination."""
    c = roles["cycle"]
    swept = {s.path: s.span for s in sweeps}
    at, given = {}, set()
    for name in CYCLE_SETTINGS:
        var = flat.variables[f"{c}.{name}"]
        at[name] = swept.get(var.name) or _value_span(var)
        if var.name in swept or not _within(at[name], var.span):
            given.add(name)
    return SettingSpans(at, frozenset(given))


def _value_span(var) -> Span:
    return getattr(var.value, "span", None) or var.span


def _within(span: Span, outer: Span) -> bool:
    end = (outer.end_line, outer.end_column) if outer.end_line else (outer.line, 10**9)
    return span.path == outer.path and (outer.line, outer.column) <= (span.line, span.column) \
        <= end


def load_cycle(settings: tuple, spans: SettingSpans) -> DriveCycle:
    """Read and prepare the cycle one :func:`cycle_settings` row describes: from the cache
    folder while the file's bytes, the settings and hessdsl's code are unchanged (the CSV
    reader checks every cell: 9 ms of a warm run for the paper study's cycle). ``spans``:
    where each setting is given (:func:`setting_spans`), which its errors point at."""
    folder, file = settings[1], settings[3]
    try:  # where the study names the cycle (settings[2]) only words errors
        key = diskcache.digest(diskcache.package_digest(), repr(settings[:2] + settings[3:]),
                               (Path(folder) / file).read_bytes())
    except OSError:  # the reader words what is wrong with the file
        return _read_cycle(settings, spans)
    cycle = diskcache.load_pickle("cycles", key)
    if not isinstance(cycle, DriveCycle):
        cycle = _read_cycle(settings, spans)
        diskcache.store_pickle("cycles", key, cycle)
    return cycle


def _read_cycle(settings: tuple, spans: SettingSpans) -> DriveCycle:
    name, folder, named_at, file, time_col, speed_col, grade_col, scale, grade, n = settings
    path = Path(folder) / file
    try:
        samples = read_cycle_csv(path, time_col, speed_col, grade_col or None, name=name,
                                 named_at={role: spans.at[f"{role}_column"] for role in
                                           COLUMN_ROLES if f"{role}_column" in spans.given},
                                 renamed_by={role: f"{role}_column" for role in COLUMN_ROLES})
    except HessError as err:
        if any(d.span.line for d in err.diagnostics):
            raise  # a problem inside the CSV: its own line and column say where
        # the file itself (missing, empty, unreadable): point at where the study names it
        raise HessError([Diagnostic(named_at, f"{d.message}: {path}", (
            *d.hints, f"the path is relative to the folder of {Path(named_at.path).name}"))
            for d in err.diagnostics]) from None
    if scale != 1:
        samples = scale_time(samples, scale, span=spans.at["time_scale"])
    if grade:
        samples = with_grade(samples, grade, span=spans.at["grade"])
    if n != int(n):
        raise HessError(Diagnostic(spans.at["repeat"],
                                   f"repeat must be a whole number, found {n:g}"))
    if n != 1:
        samples = repeat(samples, int(n), span=spans.at["repeat"])
    return DriveCycle(name, int(n), samples, intervals(samples))
