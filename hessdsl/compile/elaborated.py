"""Elaborated studies kept on disk: (library, study definition, flat models) of one study file.

Elaborating the paper study's three combinations takes 0.15 s (0.8 s with pint and the parser
loaded). An entry is used only while everything the elaboration read is unchanged: the text
of every .hess file, the bytes of every CSV it read, and every file or folder the class
lookups looked for (present or not, so a new file that would shadow a class is seen). The key
holds the study file, the study's name, the library roots and hessdsl's code.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from hessdsl import diskcache
from hessdsl.lang.source import read_source
from hessdsl.model.library import Library


def _key(path: str, study_name: str | None, lib: Library) -> str:
    return diskcache.digest(diskcache.package_digest(), str(Path(path)), repr(study_name),
                            repr([str(r) for r in lib.roots]))


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _inputs(lib: Library, columns) -> dict:
    """What an elaboration read, as digests and lookup answers."""
    return {"texts": {p: _sha(t.encode()) for p, t in lib.texts.items()},
            "columns": {str(p): _sha(Path(p).read_bytes()) for p in columns},
            "probes": dict(lib.probes)}


def _unchanged(inputs: dict) -> bool:
    try:
        return all(_sha(read_source(p).encode()) == d for p, d in inputs["texts"].items()) \
            and all(_sha(Path(p).read_bytes()) == d for p, d in inputs["columns"].items()) \
            and all((Path(p).is_file() if kind == "file" else Path(p).is_dir()) == found
                    for (p, kind), found in inputs["probes"].items())
    except Exception:  # noqa: BLE001 - unreadable now: elaborate again, which reports it
        return False


def load(path: str, study_name: str | None, lib: Library):
    """The cached (library, study, flats) for ``lib``'s roots, or None."""
    entry = diskcache.load_pickle("elaborated", _key(path, study_name, lib))
    if not isinstance(entry, tuple) or len(entry) != 2 or not _unchanged(entry[0]):
        return None
    return entry[1]


def store(path: str, study_name: str | None, result, columns) -> None:
    """Keep ``result`` = (library, study, flats); ``columns``: the CSV files it read."""
    lib = result[0]
    diskcache.store_pickle("elaborated", _key(path, study_name, lib),
                           (_inputs(lib, columns), result))
