"""Running the generated kernel (hessdsl.compile.kernel_source): its modules imported from
the cache folder (numba caches its machine code there), the designs in chunks on threads;
the loops over a whole cycle run as native libraries (hessdsl.solve.native) where they can,
so that a run whose code is built imports no numba."""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hessdsl.compile import cache
from hessdsl.compile.kernel_source import module_name
from hessdsl.solve import lanes
from hessdsl.solve.native import NativeFunction

# The generated functions that loop over a whole cycle (compile/kernel_source's kernel, the
# vehicle's loop of compile/vehicle_source): each call runs long enough to be worth a library.
NATIVE_ENTRIES = ("kernel", "vehicle_grid")

_CONSTANT = re.compile(r"^([A-Za-z_]\w*) = ([\[(\'\"\d-].*|True|False|None)$", re.M)
_ENTRY = re.compile(r"^def (\w+)\(", re.M)
_LOADED: dict[str, object] = {}
_GENERATED: dict[str, Generated] = {}
_IMPORT = threading.Lock()


def _start_numba() -> None:
    """Build numba's target context before the first generated module is used. Building it
    imports numba's numpy registries, which import scipy.linalg only to learn whether
    np.correlate may use BLAS (0.2 s of every warm run); the generated code never calls it,
    so that import is refused meanwhile: np.correlate then uses numba's own inner product,
    and np.dot and numba's linear algebra still import scipy.linalg when they are used."""
    # numba only where its modules run: a run of native libraries never imports it
    from numba.core.registry import cpu_target

    if "scipy.linalg" in sys.modules:
        cpu_target.target_context.refresh()
        return
    sys.modules["scipy.linalg"] = None  # an import of it raises ImportError meanwhile
    try:
        cpu_target.target_context.refresh()
    finally:
        del sys.modules["scipy.linalg"]


@dataclass(frozen=True)
class KernelUse:
    """Which kernel solved a call's designs, and why not the vectorised one where the scalar
    one did: what a run reports (the scalar kernel may be 3x slower)."""

    kernel: str  # "vectorised (x86-64-v4)", "scalar"
    designs: int  # the call's designs (a shooting objective runs a design once per trial)
    why: str | None = None


def run_kernel(module, arrays: dict, n: int, workers: int | None = None,
               active: np.ndarray | None = None) -> KernelUse | None:
    """Run the kernel on chunks of designs in threads (it releases the GIL); ``active``
    (a mask of the n designs, None: all) leaves the others' arrays as they are. A batch of
    many designs without traces runs in the kernel with the design loop innermost where this
    processor has the vector units for it (hessdsl.solve.lanes), the same results. Returns
    which kernel ran (None: no design to run).

    Every array is passed C-contiguous so that one compiled specialisation serves all; the
    demand (steps x designs) is shared, each chunk reading its columns from D0 on (a copy
    of them per thread cost the paper study 7-29 ms of fresh memory)."""
    chosen = np.arange(n) if active is None else np.flatnonzero(active)
    if not len(chosen):
        return None
    # HESS_THREADS caps the threads, e.g. at 1 in a Dask worker that is itself one of many
    cap = int(os.environ.get("HESS_THREADS") or os.cpu_count() or 1)
    workers = workers or min(cap, max(1, len(chosen) // 8))
    keep = bool(arrays["KEEP"])
    traces = arrays["TR"]
    picked = lanes.choose(module, arrays, len(chosen))  # the vectorised kernel, or why not
    if not isinstance(picked, str):
        picked.run(arrays, chosen, workers)  # the design loop innermost
        return KernelUse(f"vectorised ({lanes.level()})", len(chosen))

    def part(a, b):
        sl = slice(a, b)
        tr = np.zeros((traces.shape[0], traces.shape[1], b - a)) if keep else traces.copy()
        s0 = np.ascontiguousarray(arrays["S"][sl])
        tot = np.ascontiguousarray(arrays["TOT"][sl])
        fail = np.ascontiguousarray(arrays["FAIL"][sl])
        module.kernel(np.ascontiguousarray(arrays["PAR"][sl]), s0,
                      np.ascontiguousarray(arrays["EX"][sl]),
                      np.ascontiguousarray(arrays["LIM"][:, :, sl]),
                      arrays["PEM"], int(arrays["D0"]) + int(a), arrays["DT"],
                      np.ascontiguousarray(arrays["LAM"][sl]), keep, tot, tr, fail)
        arrays["S"][sl] = s0
        arrays["TOT"][sl] = tot
        arrays["FAIL"][sl] = fail
        if keep:
            traces[:, :, sl] = tr

    def runs(share: np.ndarray) -> None:
        """The designs ``share`` (ascending), a kernel call per run of consecutive ones."""
        breaks = np.flatnonzero(np.diff(share) != 1) + 1
        for r in np.split(share, breaks):
            if r.size:
                part(int(r[0]), int(r[-1]) + 1)

    shares = np.array_split(chosen, workers)
    if workers == 1:
        runs(shares[0])
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(runs, shares))
    return KernelUse("scalar", len(chosen), picked)


class Generated:
    """The last of a kernel's generated modules as its callers use it: the constants its
    source assigns (read from the source), its entry functions as native libraries, and
    every other name from the modules numba compiles, imported (in order: a kernel's
    topology module before the kernel that imports it) on first use."""

    def __init__(self, sources: tuple[str, ...]):
        self._sources, self._module = sources, None
        name = module_name(sources[-1])
        # the generator writes each constant on one line at the top level (parsing the
        # whole source took 35-55 ms of every warm run)
        for found in _CONSTANT.finditer(sources[-1]):
            try:
                value = ast.literal_eval(found.group(2))
            except (ValueError, SyntaxError):  # not a literal: e.g. a table's numpy.array
                continue
            setattr(self, found.group(1), value)
        for found in _ENTRY.finditer(sources[-1]):
            if found.group(1) in NATIVE_ENTRIES:
                setattr(self, found.group(1),
                        NativeFunction(name, found.group(1), self.compiled))

    @property
    def sources(self) -> tuple[str, ...]:
        """The modules' sources, in the order they load."""
        return self._sources

    def compiled(self):
        """The module numba compiles (imported from the cache folder on first use)."""
        with _IMPORT:
            if self._module is None:
                for source in self._sources:
                    self._module = _load(source)
        return self._module

    def __getattr__(self, attr: str):
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self.compiled(), attr)


def load_kernel(*sources: str) -> Generated:
    """The generated modules of ``sources`` (a kernel's topology module, then the kernel that
    imports it), as the last one's ``Generated``: nothing is compiled or imported before a
    name of it is used."""
    key = module_name(sources[-1])
    if key not in _GENERATED:
        _GENERATED[key] = Generated(sources)
    return _GENERATED[key]


def _load(source: str):
    name = module_name(source)
    if name in _LOADED:
        return _LOADED[name]
    if not _LOADED:
        _start_numba()
    folder = cache.cache_dir() / "kernels"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.py"
    if not path.exists() or path.read_text(encoding="utf-8") != source:
        # a unique temporary name: two processes (Dask workers, test workers) may write the
        # same kernel at once, and each rename is atomic
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=path.stem, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(source)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _LOADED[name] = module
    return module
