"""Solve a study's design chunks on a Dask cluster (``hess run --executor dask``).

The in-process path (``Study.points(executor=None)``) solves the chunks one after the other.
:class:`DaskExecutor` cuts each of those chunks into smaller array chunks, submits them all
to a ``distributed`` cluster (a local one with a worker per core, or an existing scheduler),
and yields them back as the futures complete, so the result store, the progress callback and
every caller of ``Study.points``/``Study.run`` work unchanged.

A :class:`~hessdsl.compile.study.Group` holds exec'd functions and cannot be pickled, so a
worker gets plain data and rebuilds the group (:func:`solve_chunk`):

- the generated sources and their metadata (the ``vehicle`` and ``split`` payloads, the same
  JSON the on-disk code cache holds), the roles and labels;
- a slim flat model: only the variables ``simulate`` reads (the states' start values, the
  limited variables' min/max, the parameters with min/max, i.e. the design constraints);
- the chunk's parameter arrays and swept values;
- the cycle's intervals (the motor power is computed in the worker, not sent);
- the objective and whether to keep traces, and the client's code-cache folder.

The worker loads the functions with ``load_functions`` and the numba kernel from its on-disk
cache (``HESS_CACHE_DIR`` set to the client's folder when the worker can write there).

Bit-for-bit equality with the in-process path: every design is solved independently, and the
only quantities whose rounding depends on a chunk's width are numpy's column sums of the
motor power (``sum(axis=0)`` adds the rows in order for two or more columns, pairwise for a
single column). Chunks are therefore cut from the in-process ones, never leaving a single
design alone unless the in-process chunk was one already.
"""

from __future__ import annotations

import hashlib
import math
import os
import resource
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from hessdsl.compile import cache
from hessdsl.compile.codegen import load_functions
from hessdsl.compile.study import Group
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.model.flat import FlatModel
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import Drive, drive_for
from hessdsl.solve.sustaining import solve_group

CONNECT_TIMEOUT_S = 10.0  # waiting for an existing scheduler
TASKS_PER_WORKER = 4  # at least this many chunks per worker: balance the load
TASK_ELEMENTS = 2_500_000  # at most steps x designs per chunk (each array 20 MB in a worker)
INSTALL_HINT = "install the optional extra: pip install 'hessdsl[dask]'"


def _distributed():
    """The ``distributed`` package, imported only when a Dask executor is asked for."""
    try:
        import distributed  # the optional `dask` extra, heavy: only for --executor dask
    except ImportError as err:
        raise HessError(Diagnostic(
            Span("--executor dask"),
            f"the Dask executor needs dask.distributed, which is not installed ({err})",
            (INSTALL_HINT, "or run without --executor dask (in process)"))) from None
    return distributed


# -- what a worker gets, and what it does with it


def slim_flat(group: Group) -> FlatModel:
    """The flat model cut down to the variables the solver reads (picklable, a few kB)."""
    flat = group.flat
    names = set(group.split["states"]) | {c["variable"] for c in group.split["constraints"]}
    names |= set(group.vehicle["outputs"])  # their min/max, see pmp.vehicle_limit_failures
    names |= {v.name for v in flat.variables.values()
              if v.is_parameter and (v.min is not None or v.max is not None)}
    return FlatModel(flat.name, flat.kind, {k: v for k, v in flat.variables.items()
                                            if k in names}, span=flat.span,
                     assertions=flat.assertions)  # checked per design, see pmp


def group_spec(group: Group) -> dict:
    """Everything of a group but its designs' parameters and its functions."""
    return {"labels": group.labels, "flat": slim_flat(group), "roles": group.roles,
            "vehicle": group.vehicle, "split": group.split, "contract": group.contract,
            "objectives": group.objectives}


_FUNCTIONS: dict[str, dict] = {}  # per worker process: generated functions by source digest


def _functions(spec: dict) -> dict:
    source = spec["split"]["array_source"]
    digest = hashlib.sha256(source.encode()).hexdigest()
    if digest not in _FUNCTIONS:
        _FUNCTIONS[digest] = load_functions(source)
    return _FUNCTIONS[digest]


def _use_cache_dir(folder: str | None) -> None:
    """Use the client's code cache where this worker can write to it (same machine, shared
    disk); otherwise the worker keeps its own and compiles the kernel once."""
    if not folder or os.environ.get("HESS_CACHE_DIR") == folder:
        return
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    if os.access(folder, os.W_OK):
        os.environ["HESS_CACHE_DIR"] = folder


def solve_chunk(spec: dict, params: dict, kernel_params: dict, value_points: list, intervals,
                distance_m: float, objective, keep_traces: bool,
                cache_folder: str | None = None):
    """Worker side: rebuild the group, compute the motor power, solve as ``Study._solve``.

    Returns ``(simulation, lam)``, or ``("error", diagnostics)`` for a user error (a
    HessError does not survive pickling with its diagnostics)."""
    _use_cache_dir(cache_folder)
    os.environ.setdefault("HESS_THREADS", "1")  # the cluster already runs a worker per core
    group = Group(spec["labels"], spec["flat"], params, value_points, spec["roles"],
                  spec["vehicle"], spec["split"], spec["contract"], kernel_params,
                  _functions(spec), spec["objectives"])
    try:
        return solve_group(group, drive_for(group, intervals, distance_m), objective,
                           keep_traces)
    except HessError as err:
        return "error", err.diagnostics


def peak_rss_bytes() -> int:
    """Peak resident memory of this process (Linux reports ru_maxrss in kB, macOS in B)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if os.uname().sysname == "Darwin" else int(peak) * 1024


# -- the client side


def split_chunk(n: int, size: int) -> list[np.ndarray]:
    """Positions 0..n-1 in consecutive pieces of about ``size``, none of a single design
    (unless n == 1): see the module docstring on bit-for-bit equality."""
    pieces = max(1, min(math.ceil(n / max(size, 1)), n // 2))
    return [p for p in np.array_split(np.arange(n), pieces) if len(p)]


class DaskExecutor:
    """Solve chunks on a Dask cluster: ``scheduler`` an address (``tcp://host:8786``), or
    None for a local cluster of ``n_workers`` single-threaded worker processes (default:
    one per core). ``chunk`` is the number of designs per task (default: at least
    ``TASKS_PER_WORKER`` tasks per worker and at most ``TASK_ELEMENTS`` steps x designs
    per task: small tasks balance the load and stay in cache). Use as a context manager,
    or call :meth:`start` / :meth:`close`."""

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None,
                 chunk: int | None = None, connect_timeout: float | None = None):
        self.scheduler = scheduler
        self.n_workers = n_workers
        self.chunk = chunk
        self.connect_timeout = CONNECT_TIMEOUT_S if connect_timeout is None else \
            connect_timeout
        self.client = None
        self.cluster = None
        self.tasks = 0  # submitted by the last solve

    # lifecycle
    def start(self) -> DaskExecutor:
        if self.client is not None:
            return self
        distributed = _distributed()
        if self.scheduler:
            try:
                self.client = distributed.Client(self.scheduler,
                                                 timeout=f"{self.connect_timeout}s")
            except Exception as err:  # noqa: BLE001 - OSError, TimeoutError, bad address …
                raise HessError(Diagnostic(
                    Span("--scheduler"),
                    f"cannot reach the Dask scheduler at '{self.scheduler}': "
                    f"{str(err) or type(err).__name__}",
                    ("start one with 'dask scheduler' and workers with 'dask worker ADDRESS'",
                     "or leave out --scheduler for a local cluster"))) from None
        else:
            self.cluster = distributed.LocalCluster(
                n_workers=self.n_workers or os.cpu_count() or 1, threads_per_worker=1,
                processes=True, dashboard_address=None)
            self.client = distributed.Client(self.cluster)
        return self

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def __enter__(self) -> DaskExecutor:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def workers(self) -> int:
        return max(1, len(self.start().client.scheduler_info(n_workers=-1)["workers"]))

    def worker_peak_memory(self) -> dict[str, int]:
        """Peak resident memory (bytes) of every worker process, by worker address."""
        return self.start().client.run(peak_rss_bytes)

    # the executor protocol of Study.points
    def solve(self, study, chunks: Iterable, objective, keep_traces: bool) -> Iterator:
        """Submit every chunk ``(part, where, cycle)`` (cut smaller), yield ``(part, where,
        cycle, drive, sim, lam)`` as the futures complete. ``drive`` carries only the cycle's
        arrays and distance (the motor power stays in the workers)."""
        distributed = _distributed()
        client = self.start().client
        per_task = math.ceil(study.total_points / (TASKS_PER_WORKER * self.workers()))
        drives = {}  # per cycle: its arrays and distance, no motor power
        folder = str(cache.cache_dir())
        specs: dict[int, dict] = {}  # one spec per batch (parts of a batch share the split)
        pending = {}
        self.tasks = 0
        try:
            for part, where, c in chunks:
                if id(part.split) not in specs:
                    specs[id(part.split)] = group_spec(part)
                spec = specs[id(part.split)]
                cyc = study.cycles[c]
                iv, distance = cyc.intervals, cyc.samples.distance_m
                drives.setdefault(c, Drive(iv.dt, iv.t0, iv.v_mean, None, None, None, distance))
                size = self.chunk or max(2, min(per_task, TASK_ELEMENTS // max(iv.n, 1)))
                for pos in split_chunk(part.n, size):
                    sub = subset(part, pos) if len(pos) != part.n else part
                    fut = client.submit(solve_chunk, spec, sub.params, sub.kernel_params,
                                        sub.value_points, iv,
                                        distance, objective, keep_traces, folder, pure=False)
                    pending[fut] = (sub, where[pos], c)
                    self.tasks += 1
            for fut in distributed.as_completed(list(pending)):
                sub, where, c = pending.pop(fut)
                out = fut.result()
                fut.release()
                if isinstance(out[0], str) and out[0] == "error":
                    raise HessError(out[1])
                sim, lam = out
                yield sub, where, c, drives[c], sim, lam
        finally:  # the caller stopped early (or failed): drop the work still queued
            if pending:
                client.cancel(list(pending))
