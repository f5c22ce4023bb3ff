"""On-disk cache of generated code, keyed by the structure it is generated from
(compile/structure); the few choices nominal values made are judged again at load.

A hit returns the generated source and its metadata without importing SymPy.

The package ships the entries of its own studies (``seed/``: models/ and examples/, every
objective they declare), read where the cache folder has none: a new machine's first run of
a shipped study, or of a user's study with the same structure, derives nothing (the paper
study's SymPy stage, about 5 s). They are entries like any other, keyed by this generator, so
an edit of the generator makes them misses until they are written again
(``python tests/seed.py``; tests/test_seed.py fails meanwhile). HESS_NO_SEED turns them off.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from pathlib import Path

from hessdsl import __version__
from hessdsl.diskcache import cache_dir

FORMAT = 1


# The modules whose code decides what is generated.
_GENERATORS = ("causal.py", "codegen.py", "contract.py", "convexity.py", "implicit.py",
               "kernel_admissible.py", "kernel_parts.py", "kernel_source.py", "kernel_steps.py",
               "names.py", "nominal.py", "objective_code.py", "objectives.py", "power_split.py",
               "reached.py", "solve.py", "structure.py", "study.py", "symbolic.py", "system.py",
               "wiring.py")
_FOLDER = Path(__file__).parent
SEED = _FOLDER / "seed"


def _generator_sources() -> dict[str, bytes]:
    return {name: (_FOLDER / name).read_bytes() for name in _GENERATORS}


# The generator as this process runs it, read once when the compiler is imported (with
# hessdsl.compile.study): an edit on disk later does not change the key of what this process
# generates (see store for the modules it imports only on a miss).
_LOADED = _generator_sources()


@functools.cache
def _compiler_digest() -> str:
    """The compiler's own source: changing how code is generated invalidates the cache."""
    h = hashlib.sha256()
    for name in _GENERATORS:
        h.update(_LOADED[name])
    return h.hexdigest()


def key(*parts: str) -> str:
    h = hashlib.sha256()
    for p in (f"hessdsl {__version__} format {FORMAT}", _compiler_digest(), *parts):
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()[:40]


def seeds() -> Path | None:
    """The folder of what the package ships (``SEED``), or None where HESS_NO_SEED is set."""
    return None if os.environ.get("HESS_NO_SEED") else SEED


def load(k: str, kind: str = "") -> dict | None:
    """The entry ``k`` (of the subfolder ``kind``: e.g. each objective's functions apart from
    the topologies' code) from the cache folder, else from the shipped ``SEED``, or None."""
    if os.environ.get("HESS_NO_CACHE"):
        return None
    for folder in (cache_dir(), seeds()):
        if folder is None:
            continue
        try:
            return json.loads((folder / kind / f"{k}.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
    return None


def store(k: str, payload: dict, kind: str = "") -> None:
    """Write atomically (temp file + rename); a read-only cache folder is not an error.

    Nothing is written once the generator's files differ from what this process read: the
    modules imported only on a miss (SymPy's) may then run code the key does not describe."""
    if os.environ.get("HESS_NO_CACHE") or _generator_sources() != _LOADED:
        return
    folder = cache_dir() / kind
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(payload, f)
        os.replace(tmp, folder / f"{k}.json")
    except OSError:
        pass
