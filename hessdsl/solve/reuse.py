"""Designs solved before, read back instead of solved again.

A design's kernel outputs (its totals, end states and first failure) are kept under a digest
of the kernel's code (and hessdsl's, numba's and llvmlite's) and of every input the kernel
reads for that design: its parameters, start states, which stores exist, its limits,
co-states, its column of the motor's demand and the steps. The kernel computes each design
from those alone, so an entry is found only for the same computation and gives the same
bits. A value edit of one cell of a three-pair study
therefore solves that pair's designs again, and a rerun of an unchanged study none.

The entries are rows of one SQLite file in the cache folder, shared by every process that
uses the folder (a `hess run`, the TUI, Dask workers); the MAX_ROWS written last are kept.
HESS_NO_CACHE (every cache) or HESS_NO_RESULT_CACHE (this one) turns the store off, and a
file that cannot be read or written is a miss; designs of one call with the same inputs are
solved once all the same. A run that keeps time traces solves every design (the traces are
not kept)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import sqlite3
from pathlib import Path

import numpy as np

from hessdsl import diskcache

MAX_ROWS = 100_000  # about 420 bytes each with the key's index: at most ~42 MB
FILE = "solved.sqlite3"
# the kernel's outputs per design that a design read back gets (its traces are not kept)
OUTPUTS = ("TOT", "S", "FAIL")
_BATCH = 500  # keys per query (older SQLite builds allow 999 parameters)


def enabled() -> bool:
    return diskcache.enabled() and not os.environ.get("HESS_NO_RESULT_CACHE")


def database_path() -> Path:
    return diskcache.cache_dir() / FILE


def row_keys(common: tuple, rows: np.ndarray) -> tuple[bytes, ...]:
    """A digest per row of ``rows`` (one per design) with the ``common`` parts (text or
    arrays: their kind, shape and bytes) that every row shares."""
    h = hashlib.sha256()
    for part in common:
        if isinstance(part, str):
            h.update(part.encode() + b"\0")
        else:
            part = np.ascontiguousarray(part)
            h.update(f"{part.dtype.str}{part.shape}\0".encode())
            h.update(part)
    rows = np.ascontiguousarray(rows)
    h.update(f"{rows.dtype.str}{rows.shape[1:]}\0".encode())
    keys = []
    for row in rows:
        one = h.copy()
        one.update(row)
        keys.append(one.digest())
    return tuple(keys)


def design_keys(kernel: str, arrays: dict, demand: tuple[bytes, ...] | None = None
                ) -> tuple[bytes, ...]:
    """A digest per design of ``arrays`` (pmp.kernel_arrays, before the kernel runs: the
    start states are inputs) for the kernel named ``kernel``. hessdsl's own code (which
    builds and calls the kernel's library) and numba's and llvmlite's installed code (which
    compile it) are part of it: another version of any of them solves again. ``demand``: a
    digest per design of what its column of the motor's demand was computed from
    (pmp.Drive); None digests the column itself."""
    n = arrays["PAR"].shape[0]
    d0 = int(arrays["D0"])
    if demand is None:
        demand = row_keys((), arrays["PEM"][:, d0:d0 + n].T)  # a design's column
    inputs = [np.ascontiguousarray(arrays["PAR"]).view(np.uint8),
              np.ascontiguousarray(arrays["S"]).view(np.uint8),
              np.ascontiguousarray(arrays["EX"]).view(np.uint8),
              np.ascontiguousarray(np.moveaxis(arrays["LIM"], 2, 0)).reshape(n, -1)
              .view(np.uint8),  # (designs, limits x 2)
              np.ascontiguousarray(arrays["LAM"]).view(np.uint8),
              np.frombuffer(b"".join(demand), dtype=np.uint8).reshape(n, -1)]
    # each array's kind and its shape per design (not the number of designs of this call)
    layout = " ".join(f"{arrays[a].dtype.str}{np.delete(arrays[a].shape, axis)}" for a, axis in
                      (("PAR", 0), ("S", 0), ("EX", 0), ("LIM", 2), ("LAM", 0)))
    return row_keys((kernel, diskcache.package_digest(), diskcache.installed("numba"),
                     diskcache.installed("llvmlite"), layout, arrays["DT"]), np.hstack(inputs))


class SolvedDesigns:
    """The designs of one kernel call whose inputs were solved before (:meth:`restore`),
    and those solved now (:meth:`keep`). Designs of one call with the same inputs (a sweep's
    neighbouring shares that round to the same cell counts) are solved once."""

    def __init__(self, kernel: str, arrays: dict, demand: tuple[bytes, ...] | None = None,
                 stored: bool = True):
        self.keys = design_keys(kernel, arrays, demand)
        self.stored = stored  # read from and written to the store (else only the same
        # inputs within this call are solved once)
        self.widths = [arrays[a].shape[1] for a in OUTPUTS]
        self.same: dict[bytes, list[int]] = {}

    def restore(self, arrays: dict, todo: np.ndarray) -> np.ndarray:
        """Fill the outputs of the designs in ``todo`` (a mask) whose inputs were solved
        before; the mask of those to solve: one design per other inputs."""
        self.same = {}
        for d in np.flatnonzero(todo):
            self.same.setdefault(self.keys[d], []).append(int(d))
        found = {}
        with _database() if self.stored else contextlib.nullcontext() as db:
            if db is not None:
                keys = list(self.same)
                for i in range(0, len(keys), _BATCH):
                    batch = keys[i:i + _BATCH]
                    found.update(db.execute(
                        f"SELECT key, value FROM solved WHERE key IN "
                        f"({', '.join('?' * len(batch))})", batch).fetchall())
        left = np.zeros_like(todo)
        for key, designs in self.same.items():
            row = np.frombuffer(found[key], dtype=float) if key in found else None
            if row is not None and row.size == sum(self.widths):
                self._fill(arrays, designs, row)
            else:  # not solved before (or not by this kernel: a miss)
                left[designs[0]] = True
        return left

    def keep(self, arrays: dict, solved: np.ndarray) -> None:
        """Write the outputs of the designs ``solved`` (the mask :meth:`restore` gave, after
        the kernel ran) and give them to the designs with the same inputs, dropping the
        oldest rows past MAX_ROWS."""
        rows = []
        for d in np.flatnonzero(solved):
            row = np.concatenate([arrays[a][d] for a in OUTPUTS])
            self._fill(arrays, self.same[self.keys[d]][1:], row)
            rows.append((self.keys[d], row.tobytes()))
        if not rows or not self.stored:
            return
        with _database() as db:
            if db is not None:
                with db:  # one transaction
                    db.executemany("INSERT OR REPLACE INTO solved (key, value) VALUES (?, ?)",
                                   rows)
                    db.execute("DELETE FROM solved WHERE rowid <= "
                               "(SELECT MAX(rowid) FROM solved) - ?", (MAX_ROWS,))

    def _fill(self, arrays: dict, designs: list[int], row: np.ndarray) -> None:
        for a, part in zip(OUTPUTS, np.split(row, np.cumsum(self.widths)[:-1]), strict=True):
            arrays[a][designs] = part


@contextlib.contextmanager
def _database():
    """The open database, or None where it cannot be opened (no cache, a folder that cannot
    be written, a database locked past the timeout). A file that is not a database (cut
    short, overwritten) is replaced by an empty one."""
    db = None
    try:
        path = database_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            db = _open(path)
        except sqlite3.DatabaseError as exc:
            if isinstance(exc, sqlite3.OperationalError):
                raise
            path.unlink()
            db = _open(path)
    except (OSError, sqlite3.Error):
        db = None
    try:
        yield db
    except sqlite3.Error:
        pass  # a read or write that fails is a miss
    finally:
        if db is not None:
            db.close()


def _open(path) -> sqlite3.Connection:
    db = sqlite3.connect(path, timeout=10)
    try:
        db.execute("PRAGMA journal_mode=WAL")  # readers do not wait for a writer
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("CREATE TABLE IF NOT EXISTS solved (key BLOB PRIMARY KEY, value BLOB)")
    except sqlite3.Error:
        db.close()
        raise
    return db
