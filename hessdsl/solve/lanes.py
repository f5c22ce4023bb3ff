"""Running the kernel with the design loop innermost (compile/kernel_lanes) where it pays: a
batch of many designs, no traces kept, a processor whose vector units it was built for.

The designs are packed into the flat workspace the rewritten kernel reads (tiles of WIDTH
designs, one slot per value and lane), the tiles shared out to threads, and the results
unpacked into the scalar kernel's arrays: the scalar kernel's to the bit (tests/test_lanes.py).

Its first compile takes numba 10-20 s, more than the scalar kernel's whole sweep, so a run
never waits for it: where its library is not built yet (in the cache folder, or shipped with
the package for the package's own studies, for any x86-64-v3 or -v4 processor), the run
takes the scalar kernel and a process of its own (``python -m hessdsl.solve.lanes``,
detached) builds the library meanwhile; the runs after it find the library."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from hessdsl import diskcache
from hessdsl.compile.kernel_lanes import ROWS, WIDTH, Refused, lanes_source
from hessdsl.compile.kernel_source import module_name
from hessdsl.solve.native import NativeFunction, processor

# fewer designs than this run in the scalar kernel: a few tiles gain little over the packing,
# and a study that small need not start a build of the rewritten kernel (15-20 s of a core)
LANES_MIN = 64
# the results kept in place of the inputs
RESULTS = ("S", "TOT", "FAIL")
_KERNELS: dict[str, object] = {}  # Lanes, or why there is none
# the rewritten kernel's arguments: the workspace, the demand (flat), each lane's column of
# it, the steps
KINDS = (("array", "<f8", 1), ("array", "<f8", 1), ("array", "<u8", 1), ("array", "<f8", 1))
# a build started longer ago than this (seconds) is taken as failed: another may start
_STALE = 900
_STARTED: set[str] = set()


# what /proc/cpuinfo lists for x86-64-v3 (AVX2, FMA and the rest of that level: abm is LZCNT)
# and x86-64-v4 (AVX-512 besides): the processor levels of the libraries the package ships
V3_FLAGS = ("avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave")
LEVELS = (("x86-64-v4", (*V3_FLAGS, "avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl")),
          ("x86-64-v3", V3_FLAGS))


@functools.cache
def level() -> str | None:
    """The best of LEVELS this processor has, None where it has none (or is no x86-64)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return None
    flags = set(processor().get("flags", ":").split(":", 1)[1].split())
    return next((name for name, needs in LEVELS if flags.issuperset(needs)), None)


@functools.cache
def _code() -> str:
    """The rewrite's own code, which its cached output is keyed by."""
    return diskcache.source_digest(*(Path(__file__).parents[1] / "compile" / name
                                     for name in ("kernel_lanes.py", "lanes_math.py")))


def unusable() -> str | None:
    """Why this process does not run the rewritten kernel, None where it does: it is
    turned off (``HESS_NO_LANES=1``), or the processor is not an x86-64-v3 one at least (with
    FMA, glibc's ``exp`` is the variant with fused operations that lanes_math.hexp
    computes)."""
    if os.environ.get("HESS_NO_LANES"):
        return "turned off by HESS_NO_LANES"
    if level() is None:
        return "the processor is not x86-64-v3 (AVX2 and FMA)"
    return None


def usable() -> bool:
    """Whether this process runs the rewritten kernel (:func:`unusable`: read afresh, as a
    run reads it, so a change of ``HESS_NO_LANES`` holds at once)."""
    return unusable() is None


def sizes(arrays: dict) -> dict:
    """The columns of each per-design kernel array (ROWS and LIM), as the rewrite needs."""
    return {**{k: arrays[k].shape[1] for k in ROWS}, "LIM": 2 * arrays["LIM"].shape[0]}


def choose(module, arrays: dict, designs: int):
    """The rewritten kernel for a call of the kernel ``module`` on ``designs`` designs, or
    why the scalar kernel runs them instead (a run's report says which ran, and why)."""
    if arrays["KEEP"]:
        return "time traces are kept"
    if designs < LANES_MIN:
        return f"fewer than {LANES_MIN} designs in a call"
    return unusable() or attempt(module, arrays)


def lanes_kernel(module, arrays: dict, build: bool = False):
    """The rewritten kernel of ``module`` (hessdsl.solve.kernel.Generated) for the arrays'
    sizes where its library is built (``build``: built now where it is not), else None
    (:func:`attempt` says why)."""
    made = attempt(module, arrays, build)
    return None if isinstance(made, str) else made


def attempt(module, arrays: dict, build: bool = False):
    """:func:`lanes_kernel`'s Lanes, or why there is none: the rewrite refuses the kernel, no
    library can be built (no C compiler), a process of its own is building it. The rewrite
    (0.1-0.4 s) is kept in the cache folder, keyed by the kernel's sources, the sizes and
    the rewrite's own code."""
    if not diskcache.enabled():  # no cache folder for its library: numba on every run
        return "no cache folder to keep its library in"
    columns = sizes(arrays)
    key = diskcache.digest(*module.sources, repr(sorted(columns.items())), _code())
    if key not in _KERNELS:
        made = diskcache.load_pickle("lanes", key)
        if made is None:
            try:
                made = lanes_source(module.sources, columns)
            except Refused as e:
                made = str(e)
            diskcache.store_pickle("lanes", key, made)
        _KERNELS[key] = f"the rewrite does not take this kernel: {made}" \
            if isinstance(made, str) else Lanes((*module.sources, made[0]), made[1])
    lanes = _KERNELS[key]
    if isinstance(lanes, str):
        return lanes
    if build:
        return lanes if lanes.native.loads(KINDS) else "its library could not be built"
    built = lanes.native.built(KINDS)
    if built:
        return lanes
    if built is None:
        _build_apart(lanes.sources)
        return "its library is being built in a process of its own, for the runs after this one"
    return "its library could not be built"


class Lanes:
    """The rewritten kernel (the last of ``sources``), its library, and its workspace's
    layout (``offsets``: each array's first slot, ``slots`` per design)."""

    def __init__(self, sources: tuple[str, ...], offsets: dict):
        self.sources, self.offsets = sources, offsets
        self.native = _library(sources, level())

    def build_every_level(self) -> None:
        """Its library for each of LEVELS (``PORTABLE``: what the package ships)."""
        for name, _ in LEVELS:
            _library(self.sources, name).loads(KINDS)

    def run(self, arrays: dict, chosen: np.ndarray, workers: int) -> None:
        """Solve the designs ``chosen`` in place."""
        off, slots = self.offsets, self.offsets["slots"]
        rows = np.zeros((len(chosen), slots))
        for k in ROWS:
            rows[:, off[k]:off[k] + arrays[k].shape[1]] = arrays[k][chosen]
        lim = arrays["LIM"][:, :, chosen]
        rows[:, off["LIM"]:off["LIM"] + 2 * lim.shape[0]] = \
            lim.transpose(2, 0, 1).reshape(len(chosen), -1)
        ws = tiled(rows)
        tiles = ws.size // (slots * WIDTH)
        # each lane's column of the demand (the last design's again in the last tile's rest)
        col = np.minimum(np.arange(tiles * WIDTH), len(chosen) - 1)
        col = (int(arrays["D0"]) + chosen[col]).astype(np.uint64)
        pem = np.ascontiguousarray(arrays["PEM"]).ravel()
        dt = np.ascontiguousarray(arrays["DT"], dtype=float)
        per = slots * WIDTH
        in_threads(workers, tiles, lambda a, b: self.native(
            ws[a * per:b * per], pem, col[a * WIDTH:b * WIDTH], dt))
        done = untiled(ws, len(chosen))
        for k in RESULTS:
            arrays[k][chosen] = done[:, off[k]:off[k] + arrays[k].shape[1]]


def tiled(rows: np.ndarray) -> np.ndarray:
    """Designs' ``rows`` (design, slot) as the flat workspace (tile, slot, lane), the last
    design repeated to fill the last tile."""
    D, W = rows.shape[0], WIDTH
    tiles = -(-D // W)
    at = np.minimum(np.arange(tiles * W), D - 1)
    return np.ascontiguousarray(rows[at].reshape(tiles, W, -1).transpose(0, 2, 1)).ravel()


def untiled(ws: np.ndarray, D: int) -> np.ndarray:
    """The workspace's rows (design, slot) of its first D designs."""
    slots = ws.size // (-(-D // WIDTH) * WIDTH)
    return ws.reshape(-1, slots, WIDTH).transpose(0, 2, 1).reshape(-1, slots)[:D]


def in_threads(workers: int, n: int, part) -> None:
    """``part(a, b)`` on up to ``workers`` threads, over consecutive shares [a, b) of
    range(n)."""
    edges = np.linspace(0, n, min(workers, n) + 1).astype(int)
    shares = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]
    if len(shares) == 1:
        part(*shares[0])
        return
    with ThreadPoolExecutor(len(shares)) as pool:
        list(pool.map(lambda e: part(*e), shares))


def _build_apart(sources: tuple[str, ...]) -> None:
    """Start a detached process that builds the library of the rewritten kernel ``sources``
    (once: a lock file in the cache folder says a build is running)."""
    key = diskcache.digest(*sources)
    if key in _STARTED:
        return
    _STARTED.add(key)
    folder = diskcache.cache_dir() / "lanes-build"
    lock = folder / f"{key}.lock"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if lock.exists() and time.time() - lock.stat().st_mtime < _STALE:
            return
        lock.unlink(missing_ok=True)
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        diskcache.store_pickle("lanes-build", key, sources)
        subprocess.Popen([sys.executable, "-m", "hessdsl.solve.lanes", key],
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)
    except OSError:  # a cache folder that cannot be written, no process: the scalar kernel
        return


def _library(sources: tuple[str, ...], cpu: str | None) -> NativeFunction:
    """The library of the rewritten kernel ``sources`` (its modules, it last); the package's
    for the processor level ``cpu``."""
    from hessdsl.solve.kernel import load_kernel  # which imports this module

    return NativeFunction(module_name(sources[-1]), "kernel", load_kernel(*sources).compiled,
                          cpu)


def _main(key: str) -> None:
    """The detached build of _build_apart."""
    folder = diskcache.cache_dir() / "lanes-build"
    try:
        sources = diskcache.load_pickle("lanes-build", key)
        if sources is not None:
            _library(sources, level()).loads(KINDS)
    finally:
        (folder / f"{key}.pickle").unlink(missing_ok=True)
        (folder / f"{key}.lock").unlink(missing_ok=True)


if __name__ == "__main__":
    _main(sys.argv[1])
