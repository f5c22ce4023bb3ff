"""Writing results: JSON (the results-json contract), CSV tables, per-design trace files.

Every file is written to a temporary name in the target folder and renamed when complete,
so an interrupted run never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from hessdsl.results.store import Results, efficiencies, metric_names, pair_label


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file beside ``path`` for the block to write; renamed to ``path`` when the
    block completes, removed when it fails (or is interrupted). It has the permissions of an
    ordinary new file (mkstemp would keep it private)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)


def json_text(results: Results, version: str) -> str:
    return json.dumps(results.to_json(version), indent=1, allow_nan=False) + "\n"


def csv_text(results: Results) -> str:
    """One row per design point: the combination (cells, other swept values, cycle), every
    metric of the JSON contract and the efficiencies."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    stores = list(dict.fromkeys(s for p in results.points for s in p.store_names))
    metrics = metric_names(stores)
    eff_names = [*[f"eff_{s}" for s in stores], "eff_dc", "eff_em",
                 *[f"eff_through_{s}" for s in stores]]
    several = len({p.topology for p in results.points}) > 1
    w.writerow([*(["topology"] if several else []), *stores, "sweep", "cycle", "gamma",
                "feasible", "reason", *metrics, *eff_names])
    for p in results.points:
        eff = efficiencies(p) if p.feasible else {}
        cycle = results.cycle_of(p)
        cells = dict(zip(p.store_names, p.cells, strict=True))
        w.writerow([*([p.topology] if several else []), *[cells.get(s, "") for s in stores],
                    "; ".join(p.pair[len(p.stores):]),
                    f"{cycle['name']} x{cycle['repeat']}",
                    "" if p.gamma is None else repr(p.gamma), int(p.feasible), p.reason or "",
                    *[repr(p.metrics[m]) if p.feasible and m in p.metrics else ""
                      for m in metrics],
                    *["" if eff.get(e) is None else repr(eff[e]) for e in eff_names]])
    return out.getvalue()


def write_traces(results: Results, folder: str | Path) -> list[Path]:
    """CSV per design point: t, v, the demand, the control, the power of each store, then
    I, V, SoC, T, δ per store (empty cells for the V, SoC, T, δ of a store that does not
    exist)."""
    folder = Path(folder)
    written = []
    units = {"P": "W", "I": "A", "V": "V", "S": "1", "T": "K", "d": "1"}
    for p in results.points:
        tr = results.trace(p)
        names = [k for k in tr if k != "v" and not k.endswith(("_min", "_max"))]
        power = [f"P_{s}" for s in p.store_names]
        rest = [f"{q}_{s}" for s in p.store_names for q in ("I", "V", "SoC", "T", "delta")]
        columns = [names[-1], *[k for k in names[:-1] if k not in power + rest], *power, *rest]
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(["t_s", "v_mps", *[f"{c}_{units[c[0]]}" for c in columns]])
        time = results.time_of(p)
        for k in range(len(time)):
            w.writerow([f"{time[k]:.6g}", f"{tr['v'][k]:.6g}",
                        *[f"{tr[c][k]:.7g}" if math.isfinite(tr[c][k]) else ""
                          for c in columns]])
        gamma = "" if p.gamma is None else f"_gamma_{p.gamma:.4f}"
        name = f"{pair_label(p.pair, len(p.stores))}{gamma}_{p.index}.csv" \
            if p.gamma is None else f"{pair_label(p.pair, len(p.stores))}{gamma}.csv"
        write_atomic(folder / name, out.getvalue())
        written.append(folder / name)
    return written
