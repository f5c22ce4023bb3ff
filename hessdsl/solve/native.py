"""A generated module's entry functions as machine code loaded with ctypes, without numba.

Importing numba and building its target context costs about 0.5 s of every run, as much as
the paper study's whole power split. So an entry function (the kernel's time loop, the
vehicle's loop) is compiled once by numba as a C-callable function (``numba.cfunc``: each
array a pointer, their shapes one array of int64), emitted as an object file for this
machine and linked by the system's C compiler into a shared library in the cache folder.
Later runs load that library with ctypes, which releases the GIL while it runs (the threads
of hessdsl.solve.kernel.run_kernel run in parallel), and never import numba.

The library is the same optimised code numba would run: the object is emitted from the
LLVM module numba optimised. Where no C compiler is found, where the code needs numba's
runtime (an array allocated inside the loop) or where the arguments are not what a library
was built for (an array not C-contiguous, writeable and aligned), the call goes to numba;
a library that cannot be built is remembered with its reason, so a later run does not try
again.

The package ships libraries built for any processor of its platform (``PORTABLE``, written
by tests/seed.py into hessdsl/compile/seed/native) for the kernels of its own studies: a new
machine's first run copies those into its cache folder instead of compiling them.
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from hessdsl import diskcache
from hessdsl.compile import cache

# Libraries for any processor of this operating system and architecture, not this machine's:
# what tests/seed.py builds the package's seed with (compile/seed/native).
PORTABLE = bool(os.environ.get("HESS_NATIVE_PORTABLE"))
_PORTABLE_CPU = {"x86_64": "x86-64", "AMD64": "x86-64", "aarch64": "generic", "arm64": "generic"}

# What numba's runtime offers the code only on paths a kernel never takes (an exception
# raised inside it, an array freed that it allocated): a library whose code reaches one of
# them is a bug, and says so instead of crashing where the symbol is missing.
_STUBS = r"""
#include <stdio.h>
#include <stdlib.h>
static void reached(const char *what) {
    fprintf(stderr, "hessdsl: a native kernel reached numba's runtime (%s)\n", what);
    abort();
}
void *numba_gil_ensure(void) { reached("numba_gil_ensure"); return 0; }
void numba_gil_release(void *state) { reached("numba_gil_release"); }
int numba_do_raise(void *exc) { reached("numba_do_raise"); return 0; }
void *numba_runtime_build_excinfo_struct(void *a, void *b) { reached("excinfo"); return 0; }
void *numba_unpickle(const char *d, int n, const char *h) { reached("numba_unpickle"); return 0; }
void NRT_Free(void *p) { reached("NRT_Free"); }
void NRT_MemInfo_call_dtor(void *m) { reached("NRT_MemInfo_call_dtor"); }
"""
_SCALARS = {bool: ("bool", ctypes.c_bool), int: ("int64", ctypes.c_int64),
            float: ("float64", ctypes.c_double)}
_BUILD = threading.Lock()


@functools.cache
def processor() -> dict[str, str]:
    """The lines of /proc/cpuinfo that describe the first processor (every processor's
    description), by field ("model name", "flags", ...); none where there is no such file."""
    lines: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if not line.strip():
                    break
                lines.setdefault(line.split(":", 1)[0].strip(), line)
    except OSError:
        pass
    return lines


@functools.cache
def machine() -> str:
    """What a library's machine code depends on besides its source: this processor (its
    model and instruction sets: a cache folder shared by two machines keeps one library per
    processor), Python's version (the library refers to its C API on error paths only) and
    the installed numba and llvmlite that compiled it."""
    cpu = platform.processor() + "".join(processor().get(k, "") for k in ("model name", "flags"))
    return diskcache.digest(platform.machine(), cpu, sys.version,
                            diskcache.installed("numba"), diskcache.installed("llvmlite"))


@functools.cache
def portable(cpu: str | None = None) -> str:
    """The stamp of a library built for any processor (``PORTABLE``), or for any of the
    processor level ``cpu`` (e.g. x86-64-v3): the operating system, the architecture,
    Python's minor version and the numba and llvmlite versions."""
    from importlib.metadata import version  # on a first run only: 10 ms

    return diskcache.digest("portable", platform.system(), platform.machine(),
                            f"{sys.version_info[0]}.{sys.version_info[1]}",
                            version("numba"), version("llvmlite"), *([cpu] if cpu else []))


def argument_kinds(args) -> tuple | None:
    """Per argument ("array", dtype, ndim) or ("scalar", type); None where an argument is
    neither a C-contiguous, writeable, aligned array nor a bool, int or float (numba then
    runs the call)."""
    kinds = []
    for a in args:
        if isinstance(a, np.ndarray):
            f = a.flags
            if not (f.c_contiguous and f.writeable and f.aligned) or a.dtype.hasobject:
                return None
            kinds.append(("array", a.dtype.str, a.ndim))
        elif type(a) in _SCALARS:
            kinds.append(("scalar", _SCALARS[type(a)][0]))
        else:
            return None
    return tuple(kinds)


class NativeFunction:
    """One entry function of a generated module: the shared library built for the kinds of
    arguments it is called with, else the numba function ``compiled()`` returns. A library
    the package ships is built for any processor of the platform, or of the processor level
    ``portable_cpu`` where the code needs more (the vectorised kernel: x86-64-v3)."""

    def __init__(self, module_name: str, entry: str, compiled, portable_cpu: str | None = None):
        self.module_name, self.entry, self.compiled = module_name, entry, compiled
        self.portable_cpu = portable_cpu
        self._loaded: dict[tuple, object] = {}  # argument kinds -> ctypes function or None

    def __call__(self, *args):
        kinds = argument_kinds(args)
        function = self._function(kinds) if kinds is not None else None
        if function is None:
            return getattr(self.compiled(), self.entry)(*args)
        shapes = np.array([n for a in args if isinstance(a, np.ndarray) for n in a.shape] or [0],
                          dtype=np.int64)
        function(*(ctypes.c_void_p(a.ctypes.data) if isinstance(a, np.ndarray) else
                   _SCALARS[type(a)][1](a) for a in args), ctypes.c_void_p(shapes.ctypes.data))
        return None

    def loads(self, kinds: tuple) -> bool:
        """Whether a library for ``kinds`` loads here (built now where there is none)."""
        return self._function(kinds) is not None

    def _function(self, kinds: tuple):
        if kinds in self._loaded:
            return self._loaded[kinds]
        with _BUILD:
            if kinds not in self._loaded:
                self._loaded[kinds] = self._load_or_build(kinds)
        return self._loaded[kinds]

    def _stem(self, kinds: tuple, stamp: str) -> str:
        return f"{self.module_name}_{self.entry}_" + diskcache.digest(repr(kinds), stamp)

    def _place(self, kinds: tuple) -> tuple[Path, str]:
        """The cache folder's library folder and the name of the record for ``kinds``."""
        stamp = portable(self.portable_cpu) if PORTABLE else machine()
        return diskcache.cache_dir() / "kernels" / "native", self._stem(kinds, stamp)

    def built(self, kinds: tuple) -> bool | None:
        """Whether a library for ``kinds`` is there to load, in the cache folder or in the
        package (False: a build found that there can be none), without building one; None
        where none was built yet."""
        if not diskcache.enabled():
            return False
        meta = _current(*self._place(kinds)) or self._shipped(kinds)
        return None if meta is None else meta["symbol"] is not None

    def _load_or_build(self, kinds: tuple):
        if not diskcache.enabled():
            return None
        folder, stem = self._place(kinds)
        meta = _current(folder, stem)
        if meta is None:
            meta = self._seeded(kinds, folder, stem) or self._build(kinds, folder, stem)
        function = _entry_point(folder, meta)
        if function is None and meta.get("seeded") and meta["symbol"] is not None:
            # the package's library does not load here (an older C library): build one
            (folder / meta["library"]).unlink(missing_ok=True)
            function = _entry_point(folder, self._build(kinds, folder, stem))
        return function

    def _build(self, kinds: tuple, folder: Path, stem: str) -> dict:
        return build(getattr(self.compiled(), self.entry), kinds, folder, stem,
                     self.portable_cpu)

    def _shipped(self, kinds: tuple) -> dict | None:
        """The package's record of its library for ``kinds`` (built for any processor, or
        any of the level ``portable_cpu``); None where the package has none."""
        shipped = cache.seeds()
        return None if shipped is None else \
            _record(shipped / "native", self._stem(kinds, portable(self.portable_cpu)))

    def _seeded(self, kinds: tuple, folder: Path, stem: str) -> dict | None:
        """The package's library for ``kinds``, copied into the cache folder as the library
        of ``stem``; None where the package has none."""
        meta = self._shipped(kinds)
        if meta is None:
            return None
        seed = cache.seeds() / "native"
        meta["seeded"] = meta.get("library") or True  # the package's file, for the record
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if meta["symbol"] is not None:
                fd, name = tempfile.mkstemp(dir=folder, prefix=f"{stem}.", suffix=".so")
                os.close(fd)
                shutil.copyfile(seed / meta["library"], name)
                meta["library"] = Path(name).name
            _write(folder / f"{stem}.json", json.dumps(meta).encode())
        except OSError:
            return None
        return meta


def _record(folder: Path, stem: str) -> dict | None:
    """What ``stem``.json says of a library (its ``symbol``: null where none could be
    built); None where there is no readable record."""
    try:
        meta = json.loads((folder / f"{stem}.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and "symbol" in meta else None


def _current(folder: Path, stem: str) -> dict | None:
    """The record of ``stem`` where it still holds: no library possible, or its library's
    file is there (a record whose file was removed is none)."""
    meta = _record(folder, stem)
    if meta is None or (meta["symbol"] is not None and
                        not (folder / meta.get("library", "")).is_file()):
        return None
    return meta


def _entry_point(folder: Path, meta: dict):
    """The library's entry function, loaded; None where there is none or it does not load."""
    if meta.get("symbol") is None:
        return None
    try:
        function = getattr(ctypes.CDLL(str(folder / meta["library"])), meta["symbol"])
    except (OSError, AttributeError):
        return None
    function.restype = None
    return function


def build(dispatcher, kinds: tuple, folder: Path, stem: str,
          portable_cpu: str | None = None) -> dict:
    """Compile ``dispatcher`` (a numba function) for argument ``kinds`` into a library in
    ``folder`` and write ``stem``.json: the library's file and symbol, or why there is no
    library (``symbol`` null and ``reason``); ``PORTABLE``, for any processor of the level
    ``portable_cpu`` (None: of the platform). Each build's library has a file name of its
    own: a process that loaded an earlier one (since removed) would be given that one again
    under its old name."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=folder, prefix=f"{stem}.", suffix=".so")
    except OSError as e:  # a cache folder that cannot be written: numba runs the calls
        return {"symbol": None, "reason": str(e)}
    os.close(fd)
    library = Path(name)
    try:
        meta = {"symbol": _compile(dispatcher, kinds, library, portable_cpu),
                "library": library.name}
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        library.unlink(missing_ok=True)
        meta = {"symbol": None, "reason": str(e)}
    try:
        _write(folder / f"{stem}.json", json.dumps(meta).encode())
    except OSError:
        pass  # this process uses the library all the same; a later one builds it again
    return meta


def wrapper_source(kinds: tuple) -> str:
    """The C-callable wrapper: pointers become arrays of the shapes read from ``shapes``,
    in the order of the arguments."""
    params, call, at = [], [], 0
    for i, kind in enumerate(kinds):
        params.append(f"a{i}")
        if kind[0] == "array":
            dims = "".join(f"shapes[{at + j}], " for j in range(kind[2]))
            at += kind[2]
            call.append(f"carray(a{i}, ({dims}))")
        else:
            call.append(f"a{i}")
    return (f"def native({', '.join(params)}, shapes):\n"
            f"    entry({', '.join(call)})\n")


def _compile(dispatcher, kinds: tuple, library: Path, portable_cpu: str | None) -> str:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("no C compiler (cc) to link a native kernel with")
    # only a build compiles: a run that loads its libraries never imports numba
    import llvmlite.binding as ll
    import numba
    from numba import types

    def numba_type(kind):
        if kind[0] == "array":
            return types.CPointer(numba.from_dtype(np.dtype(kind[1])))
        return getattr(types, "boolean" if kind[1] == "bool" else kind[1])

    namespace = {"carray": numba.carray, "entry": dispatcher}
    exec(wrapper_source(kinds), namespace)  # noqa: S102 - our own generated wrapper
    signature = types.void(*map(numba_type, kinds), types.CPointer(types.int64))
    function = numba.cfunc(signature, nogil=True, error_model="numpy")(namespace["native"])
    if "NRT_MemInfo_alloc" in (ir := function.inspect_llvm()):
        raise RuntimeError("the code allocates arrays with numba's runtime")
    cpu, features = (portable_cpu or _PORTABLE_CPU.get(platform.machine(), "generic"), "") \
        if PORTABLE else \
        (ll.get_host_cpu_name(), ll.get_host_cpu_features().flatten())
    machine = ll.Target.from_default_triple().create_target_machine(
        cpu=cpu, features=features, reloc="pic", codemodel="default", opt=3)
    with tempfile.TemporaryDirectory(dir=library.parent) as work:
        obj, stubs, out = (Path(work) / n for n in ("kernel.o", "stubs.c", "kernel.so"))
        obj.write_bytes(machine.emit_object(ll.parse_assembly(ir)))
        stubs.write_text(_STUBS, encoding="utf-8")
        done = subprocess.run([compiler, "-shared", "-fPIC", "-o", str(out), str(obj),
                               str(stubs), "-lm"], capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{compiler} could not link a native kernel: "
                               f"{done.stderr.strip()[:500]}")
        ctypes.CDLL(str(out))  # every symbol it needs resolves (OSError where not)
        os.replace(out, library)
    return function.native_name


def _write(path: Path, data: bytes) -> None:
    """Written under a temporary name and renamed: two processes may build one library."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
