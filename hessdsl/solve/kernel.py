"""Running the generated kernel (hessdsl.compile.kernel_source): its modules imported from
the cache folder (numba caches its machine code there), the designs in chunks on threads."""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba.core.registry import cpu_target

from hessdsl.compile import cache
from hessdsl.compile.kernel_source import module_name

_LOADED: dict[str, object] = {}


def _start_numba() -> None:
    """Build numba's target context before the first generated module is used. Building it
    imports numba's numpy registries, which import scipy.linalg only to learn whether
    np.correlate may use BLAS (0.2 s of every warm run); the generated code never calls it,
    so that import is refused meanwhile: np.correlate then uses numba's own inner product,
    and np.dot and numba's linear algebra still import scipy.linalg when they are used."""
    if "scipy.linalg" in sys.modules:
        cpu_target.target_context.refresh()
        return
    sys.modules["scipy.linalg"] = None  # an import of it raises ImportError meanwhile
    try:
        cpu_target.target_context.refresh()
    finally:
        del sys.modules["scipy.linalg"]


def run_kernel(module, arrays: dict, n: int, workers: int | None = None) -> None:
    """Run the kernel on chunks of designs in threads (it releases the GIL).

    Every array is passed C-contiguous so that one compiled specialisation serves all."""
    # HESS_THREADS caps the threads, e.g. at 1 in a Dask worker that is itself one of many
    cap = int(os.environ.get("HESS_THREADS") or os.cpu_count() or 1)
    workers = workers or min(cap, max(1, n // 8))
    edges = np.linspace(0, n, workers + 1).astype(int)

    keep = bool(arrays["KEEP"])
    traces = arrays["TR"]

    def part(a, b):
        sl = slice(a, b)
        tr = np.zeros((traces.shape[0], traces.shape[1], b - a)) if keep else traces.copy()
        s0 = np.ascontiguousarray(arrays["S"][sl])
        tot = np.ascontiguousarray(arrays["TOT"][sl])
        fail = np.ascontiguousarray(arrays["FAIL"][sl])
        module.kernel(np.ascontiguousarray(arrays["PAR"][sl]), s0,
                      np.ascontiguousarray(arrays["EX"][sl]),
                      np.ascontiguousarray(arrays["LIM"][:, :, sl]),
                      np.ascontiguousarray(arrays["PEM"][:, sl]), arrays["DT"],
                      np.ascontiguousarray(arrays["LAM"][sl]), keep, tot, tr, fail)
        arrays["S"][sl] = s0
        arrays["TOT"][sl] = tot
        arrays["FAIL"][sl] = fail
        if keep:
            traces[:, :, sl] = tr

    if workers == 1:
        part(0, n)
        return
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(lambda ab: part(*ab), zip(edges[:-1], edges[1:], strict=True)))


def load_kernel(*sources: str):
    """Import generated modules from the cache folder (numba caches their machine code
    there), in order (a kernel's topology module before the kernel that imports it); returns
    the last."""
    module = None
    for source in sources:
        module = _load(source)
    return module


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
