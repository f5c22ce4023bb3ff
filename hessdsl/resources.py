"""Where the package finds its non-Python files: the grammar and the model library.

The grammar (``grammar/``) and the standard library of models (``models/``) live at the
repository root, because they are language and data, not Python. A wheel carries them as
``hessdsl/_data/grammar`` and ``hessdsl/_data/models`` (see ``force-include`` in
pyproject.toml); an editable install or a plain checkout has them only at the repo root.
Every lookup therefore tries the installed copy first and falls back to the checkout.
"""

from __future__ import annotations

from pathlib import Path

from hessdsl.diagnostics import Span, error

_PACKAGE_DIR = Path(__file__).resolve().parent
_INSTALLED_DATA = _PACKAGE_DIR / "_data"
_REPO_ROOT = _PACKAGE_DIR.parent

GRAMMAR_FILE = "hess.lark"


def _data_dir(name: str) -> Path:
    """The folder ``name`` from the installed package data, else from the repo checkout."""
    candidates = (_INSTALLED_DATA / name, _REPO_ROOT / name)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise error(
        Span(str(candidates[0])),
        f"hessdsl is installed without its '{name}' folder",
        "looked in " + " and ".join(str(c) for c in candidates),
        'reinstall the package (pip install -e ".[test]" from a checkout)',
    )


def grammar_dir() -> Path:
    """The folder holding the Lark grammar files (shipped as package data)."""
    return _data_dir("grammar")


def grammar_path(name: str = GRAMMAR_FILE) -> Path:
    """The grammar file of the language, ``grammar/hess.lark`` by default."""
    return grammar_dir() / name


def stdlib_root() -> Path:
    """The root of the standard model library (the ``models/`` folder, holding ``HESS/``)."""
    return _data_dir("models")


def cycles_dir() -> Path:
    """The shipped drive-cycle CSV files (FASTSim, Apache-2.0; licence file alongside)."""
    return stdlib_root() / "HESS" / "Cycles" / "data"
