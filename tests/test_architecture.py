"""The house rules of docs/architecture.md, read off the source: imports point down the flow,
no module is over 500 lines, and an import inside a function says why on its line or the
comment line just above it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hessdsl"
MAX_LINES = 500

# What each room may import besides itself and the shared base modules. The order of the flow:
# lang → model → compile → solve → views, with results (the store) below solve, which fills
# it; lsp and fit are applications on lang/model/compile; cli is the top: nothing imports it.
ALLOWED = {
    "lang": set(),
    "model": {"lang"},
    "compile": {"lang", "model"},
    "results": {"model"},
    "solve": {"lang", "model", "compile", "results"},
    "views": {"results", "solve"},
    "lsp": {"lang", "model", "compile"},
    "fit": {"lang", "model", "compile", "results"},
    "cli": {"lang", "model", "compile", "results", "solve", "views", "lsp", "fit"},
}
BASE = {"diagnostics", "diskcache", "resources", "csvtable"}  # no room: every room uses them
ROOT_NAMES = {"__version__"}  # what a room may take from the package root (not `load`)
SHARED = {
    "hessdsl.lang.highlight": "the .hess lexer (Pygments) that colours source text in the "
                              "views; it reads the grammar, never a model",
}

# Modules other branches are rewriting; the lead empties this set after merging them.
NOT_YET: dict[str, str] = {}


def _modules() -> list[tuple[str, ast.Module, list[str]]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        out.append((path.relative_to(PACKAGE).as_posix(), ast.parse(text), text.splitlines()))
    return out


MODULES = _modules()


def _room(name: str) -> str:
    """The room of a dotted module name (hessdsl.model.units → model; hessdsl.cli → cli)."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imported(tree: ast.Module) -> list[tuple[int, str, list[str]]]:
    """(line, module, names) of every hessdsl import, at any depth."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                node.module.split(".")[0] == "hessdsl":
            out.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names
                    if a.name.split(".")[0] == "hessdsl"]
    return out


def _against_the_flow(rel: str, module: str, names: list[str]) -> list[str]:
    room = rel.split("/")[0].removesuffix(".py")
    if room in BASE or module in SHARED:
        return []
    if module == "hessdsl":  # the package root: names of submodules, or the version
        return [n for n in names if n not in ROOT_NAMES | BASE | set(ALLOWED.get(room, ()))
                and n != room]
    target = _room(module)
    if target in BASE or target == room:
        return []
    if room not in ALLOWED:  # the package root's own `load`
        return [] if target == "solve" else [module]
    return [] if target in ALLOWED[room] else [module]


def _function_imports(tree: ast.Module) -> list[int]:
    """Lines of the import statements inside a function (at any depth)."""
    lines = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines += [n.lineno for n in ast.walk(fn) if isinstance(n, (ast.Import,
                                                                        ast.ImportFrom))]
    return sorted(set(lines))


def _says_why(lines: list[str], lineno: int) -> bool:
    """A comment on the import's line, or above the block of imports it belongs to (its
    groups may be parted by blank lines, as isort writes them)."""
    if "#" in lines[lineno - 1]:
        return True
    i = lineno - 2
    while i >= 0 and (not lines[i].strip() or lines[i].strip().startswith(("import ", "from "))):
        if "#" in lines[i]:
            return True
        i -= 1
    return i >= 0 and lines[i].strip().startswith("#")


def test_imports_point_down_the_flow():
    wrong = [f"{rel}:{line} imports {', '.join(bad)}"
             for rel, tree, _ in MODULES if rel not in NOT_YET
             for line, module, names in _imported(tree)
             for bad in [_against_the_flow(rel, module, names)] if bad]
    assert wrong == []


def test_nothing_imports_the_cli():
    users = [f"{rel}:{line}" for rel, tree, _ in MODULES if rel != "cli.py"
             for line, module, names in _imported(tree)
             if module == "hessdsl.cli" or (module == "hessdsl" and "cli" in names)]
    assert users == []


def test_no_module_is_over_500_lines():
    long = {rel: len(lines) for rel, _, lines in MODULES
            if len(lines) > MAX_LINES and rel not in NOT_YET}
    assert long == {}


def test_an_import_inside_a_function_says_why():
    silent = [f"{rel}:{n}: {lines[n - 1].strip()}" for rel, tree, lines in MODULES
              if rel not in NOT_YET for n in _function_imports(tree)
              if not _says_why(lines, n)]
    assert silent == []


def test_not_yet_names_only_modules_that_still_break_a_rule():
    """Each exception is still needed: a module that keeps the rules leaves the set."""
    still = set()
    for rel, tree, lines in MODULES:
        if rel in NOT_YET and (
                len(lines) > MAX_LINES
                or any(_against_the_flow(rel, m, n) for _, m, n in _imported(tree))
                or any(not _says_why(lines, n) for n in _function_imports(tree))):
            still.add(rel)
    assert still == set(NOT_YET)


@pytest.mark.parametrize(("rel", "module", "names", "wrong"), [
    ("views/tables.py", "hessdsl.model.units", [], True),
    ("views/tables.py", "hessdsl.results.store", [], False),
    ("lang/parser.py", "hessdsl.model.library", [], True),
    ("model/library.py", "hessdsl.lang.builtins", [], False),
    ("compile/cache.py", "hessdsl", ["__version__"], False),
    ("results/store.py", "hessdsl", ["load"], True),
    ("views/tui/screens.py", "hessdsl.lang.highlight", [], False),
    ("solve/pmp.py", "hessdsl.views.tables", [], True),
])
def test_the_flow_rule_itself(rel, module, names, wrong):
    assert bool(_against_the_flow(rel, module, names)) is wrong


def test_a_reason_is_read_on_the_line_or_above_the_block():
    lines = ["def f():", "    # heavy: only here", "    import a", "", "    from b import c",
             "def g():", "    x = 1", "    import c", "    import d  # optional extra"]
    assert [_says_why(lines, n) for n in (3, 5, 8, 9)] == [True, True, False, True]
