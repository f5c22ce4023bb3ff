"""Results as data: one row per design point for pandas and Arrow, time traces as frames,
Parquet files.

The columns are what the result store holds, read through its generic accessors: the fields
of the combination and of each point of the JSON contract (`Results.to_json`: the cells and
their chemistries, other swept labels; γ, feasibility, reason and every metric), the cycle, the
swept values by parameter path (`sweep.hess.gamma`, in SI units as in the JSON file), whether
the point is its combination's optimum, and the efficiencies. A metric added to the contract
becomes a column without a change here, and the values are the JSON values exactly. pandas is
optional (the `frames` extra); Arrow and Parquet come with pyarrow, a dependency.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hessdsl import __version__
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.results.export import atomic_path, trace_file_name
from hessdsl.results.store import Point, Results, efficiencies

_NESTED = ("points", "optimum", "no_feasible_design")  # pair fields that are not per point


def design_rows(results: Results) -> list[dict]:
    """One dict per design point, in the order of the results (and of the JSON file)."""
    doc = results.to_json(__version__)
    rows = []
    for entry, pair in zip(doc["pairs"], results.pairs(), strict=True):
        combination = _flat({k: v for k, v in entry.items() if k not in _NESTED})
        best = results.optimum(pair)
        for point, data in zip(results.points_of(pair), entry["points"], strict=True):
            row = {**_flat({"cycle": results.cycle_of(point)}), **combination, **_flat(data)}
            row.update({f"sweep.{path}": v for path, v in point.values.items()})
            row["optimum"] = point is best
            if point.feasible:
                row.update(efficiencies(point))
            rows.append(row)
    return rows


def _flat(data: dict, prefix: str = "") -> dict:
    """Nested dicts as dotted columns (cycle.name, sweep.hess.E_tot); lists of labels joined."""
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        elif isinstance(value, list):
            out[prefix + key] = "; ".join(map(str, value))
        else:
            out[prefix + key] = value
    return out


def to_arrow(results: Results) -> pa.Table:
    rows = design_rows(results)
    columns = list(dict.fromkeys(k for row in rows for k in row))  # every key, first-seen order
    return pa.table({c: pa.array([row.get(c) for row in rows]) for c in columns})


def to_pandas(results: Results):
    """The design table as a pandas DataFrame (missing values as NaN / None)."""
    _pandas()
    return to_arrow(results).to_pandas()


def traces_table(results: Results, point: Point, long: bool = False) -> pa.Table:
    """Time traces of one design: a column per quantity (wide) beside t_s, the start of each
    interval; or rows of (t_s, quantity, value) (long). Needs a run that kept traces."""
    traces = results.trace(point)
    time = np.asarray(results.time_of(point), dtype=float)
    if not long:
        return pa.table({"t_s": time, **traces})
    names = list(traces)
    return pa.table({
        "t_s": np.tile(time, len(names)),
        "quantity": pa.array(np.repeat(names, len(time)).tolist(), pa.string()),
        "value": np.concatenate([traces[n] for n in names]) if names else np.array([]),
    })


def traces_frame(results: Results, point: Point, long: bool = False):
    _pandas()
    return traces_table(results, point, long).to_pandas()


def write_parquet(results: Results, path: str | Path) -> None:

    with atomic_path(path) as tmp:
        pq.write_table(to_arrow(results), tmp)


def write_traces_parquet(results: Results, folder: str | Path) -> list[Path]:
    """A Parquet file of wide traces per design point, named as the CSV traces are."""

    written = []
    for p in results.points:
        target = Path(folder) / trace_file_name(p, ".parquet")
        with atomic_path(target) as tmp:
            pq.write_table(traces_table(results, p), tmp)
        written.append(target)
    return written


def _pandas():
    try:
        import pandas  # the optional `frames` extra, heavy: only for data frames
    except ImportError:
        raise HessError(Diagnostic(Span("pandas"), "data frames need pandas, which is not "
                                                   "installed",
                                   ("pip install 'hessdsl[frames]'; Results.to_arrow() works "
                                    "without it",))) from None
    return pandas
