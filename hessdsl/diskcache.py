"""The user's cache folder, and pickled entries in it for the stages that cache their work
(parsed files, units, flattened models; generated code has its own JSON entries in
compile/cache).

Every entry is keyed by a digest of everything it was made from, so a stale entry is never
found; an unreadable entry is a miss, and a cache folder that cannot be written is not an
error. HESS_NO_CACHE turns every cache off.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import pickle
import tempfile
from pathlib import Path


def cache_dir() -> Path:
    root = os.environ.get("HESS_CACHE_DIR")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hessdsl"


def enabled() -> bool:
    return not os.environ.get("HESS_NO_CACHE")


def digest(*parts: str | bytes) -> str:
    """A hex digest of ``parts`` (each delimited, so ("ab", "c") differs from ("a", "bc"))."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else p.encode())
        h.update(b"\0")
    return h.hexdigest()[:40]


def source_digest(*files: Path) -> str:
    """A digest of the files' bytes: the code an entry was made by."""
    return digest(*(f.read_bytes() for f in files))


@functools.cache
def package_digest() -> str:
    """A digest of hessdsl's own code: what every entry that any of it may shape (an
    elaborated model, a prepared cycle) is made by."""
    return source_digest(*sorted(Path(__file__).resolve().parent.rglob("*.py")))


def installed(package: str) -> str:
    """What identifies an installed package's code, cheaply: its top module's path, size and
    modification time (importlib.metadata searches the installed distributions for a
    version: 8 ms for pint's and lark's on every warm start). Another version installed is
    another stamp: a stale entry is never found."""
    spec = importlib.util.find_spec(package)
    origin = spec.origin if spec is not None and spec.origin else ""
    try:
        stat = os.stat(origin)
    except OSError:
        return f"{package}: not found"
    return f"{origin}:{stat.st_size}:{stat.st_mtime_ns}"


def load_pickle(kind: str, key: str):
    """The entry ``kind/key``, or None."""
    if not enabled():
        return None
    try:
        with open(cache_dir() / kind / f"{key}.pickle", "rb") as f:
            return pickle.load(f)  # noqa: S301 - our own cache folder, keyed by content
    except Exception:  # noqa: BLE001 - missing, truncated or from another version: a miss
        return None


def store_pickle(kind: str, key: str, value) -> None:
    """Write atomically (a unique temporary file, then a rename)."""
    if not enabled():
        return
    folder = cache_dir() / kind
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, folder / f"{key}.pickle")
    except (OSError, pickle.PicklingError, RecursionError):
        pass
