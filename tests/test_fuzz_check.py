"""Fuzzing `hess check`: random text, token soups, generated programs and mutations of every
shipped .hess file. Every case must pass, or exit 1 with located diagnostics
(`path:line:col: error: …`, or `path: error: …` for a file that cannot be read); never a
traceback, never an internal error (exit 70), never more than 2 s.

The generated cases are reproducible (derandomized, no example database); failures found
while writing this suite are kept as explicit regression cases under tests/data/fuzz/check/.
"""

from __future__ import annotations

import functools
import gc
import io
import os
import re
import shutil
import string
import time
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hessdsl import cli
from hessdsl.diagnostics import source_lines
from hessdsl.lang.builtins import KEYWORDS

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
SHIPPED = sorted(MODELS.rglob("*.hess")) + sorted((REPO / "examples").glob("*.hess"))
REGRESSIONS = REPO / "tests" / "data" / "fuzz" / "check"
TIME_LIMIT_S = 2.0


# HESS_FUZZ_SCALE=10 HESS_FUZZ_RANDOM=1 pytest tests/test_fuzz_check.py: a longer, random
# exploration run (CI uses the fixed, derandomized default).
SCALE = float(os.environ.get("HESS_FUZZ_SCALE", "1"))
RANDOM = bool(os.environ.get("HESS_FUZZ_RANDOM"))


def fuzz_settings(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=not RANDOM,
                    database=None, suppress_health_check=list(HealthCheck))


# ---- the oracle --------------------------------------------------------------------------

LOCATED = re.compile(r"^(?P<path>.+?):(?P<line>\d+):(?P<col>\d+): (error|warning): \S")
FILE_LEVEL = re.compile(r"^(?P<path>.+?): (error|warning): \S")


@dataclass
class Outcome:
    rc: int
    out: str
    err: str
    seconds: float

    def headers(self) -> list[str]:
        return [ln for ln in self.err.splitlines() if ln and not ln.startswith("  ")]


def _run_check(argv: list[str]) -> tuple[int, str, str, float, float]:
    out, err = io.StringIO(), io.StringIO()
    t0, cpu0 = time.perf_counter(), time.process_time()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            rc = cli.main(argv)
    except BaseException as exc:  # noqa: B036 - SystemExit and friends must not escape either
        pytest.fail(f"hess {' '.join(argv)} raised {exc!r}\nstderr:\n{err.getvalue()}")
    return rc, out.getvalue(), err.getvalue(), time.perf_counter() - t0, \
        time.process_time() - cpu0


def hess_check(path: Path, libs=()) -> Outcome:
    """`hess check path` in-process, with every property of a good answer asserted."""
    argv = ["check", str(path), *[f"--lib={lib}" for lib in libs]]
    # the budget grows with the text to read: a shipped data table (NCA_M35A_Table, 43 kB of
    # points) takes a second or more where a model takes milliseconds
    limit = TIME_LIMIT_S * max(1.0, Path(path).stat().st_size / 10_000)
    rc, out, err, seconds, cpu = _run_check(argv)
    if cpu >= limit or seconds >= 3 * limit:
        # over the limit: once more after a garbage collection, so that a collector pause
        # of the test process (hypothesis keeps its examples) or a busy machine is not
        # blamed on the input; a slow input is slow again
        gc.collect()
        rc, out, err, seconds, cpu = _run_check(argv)
    o = Outcome(rc, out, err, seconds)
    text = o.out + o.err
    assert "Traceback" not in text, text
    assert "internal error" not in o.err, o.err
    assert rc in (0, 1), (rc, o.err)
    # CPU time, so that a loaded CI machine does not fail a fast case; a wall-clock bound
    # (3x) still catches a case that waits instead of computing
    assert cpu < limit, f"{cpu:.2f} s CPU for {path}"
    assert seconds < 3 * limit, f"{seconds:.2f} s for {path}"
    if rc == 0:
        assert o.err == "", o.err
        return o
    headers = o.headers()
    assert headers, "exit 1 without a diagnostic"
    for h in headers:
        m = LOCATED.match(h)
        if m is None:
            m = FILE_LEVEL.match(h)
            assert m is not None, f"not a diagnostic header: {h!r}\n{o.err}"
            assert _is_file_problem(path, h), f"a readable file needs line:col: {h!r}"
            continue
        where, line, col = Path(m["path"]), int(m["line"]), int(m["col"])
        assert where.is_file(), h
        if where == path:  # located inside the checked text
            lines = source_lines(path.read_bytes().decode("utf-8-sig", "replace"))
            assert 1 <= line <= max(len(lines), 1), h
            assert 1 <= col <= len(lines[line - 1] if lines else "") + 1, h
    return o


def _is_file_problem(path: Path, header: str) -> bool:
    """A file-level error is fine for a file that cannot be read as text at all."""
    return header.startswith(f"{path}: error: ") and any(
        s in header for s in ("cannot read file", "MiB"))


def test_a_10_mb_file_and_an_endless_device_are_refused_at_once(tmp_path):
    big = tmp_path / "big.hess"
    big.write_bytes(b"model M\n" + b"  Real x;\n" * (2**20) + b"end M;\n")
    o = hess_check(big)
    assert (o.rc, o.err.splitlines()[0]) == (
        1, f"{big}: error: file is 10.0 MiB; .hess files are limited to 1 MiB")
    if Path("/dev/zero").exists():  # no size to look at: read no more than the limit
        o = hess_check(Path("/dev/zero"))
        assert o.err.startswith("/dev/zero: error: file is larger than 1 MiB"), o.err


# ---- 1. random text and token soups -----------------------------------------------------


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz") / "fuzz.hess"


def write_and_check(path: Path, data: str | bytes, libs=()) -> Outcome:
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    return hess_check(path, libs)


@fuzz_settings(250)
@given(text=st.text(alphabet=st.sampled_from(string.printable), max_size=400))
def test_random_printable_text(scratch, text):
    write_and_check(scratch, text)


@fuzz_settings(150)
@given(text=st.text(alphabet=st.characters(min_codepoint=1, exclude_categories=("Cs",)),
                    max_size=200))
def test_random_unicode_text(scratch, text):
    write_and_check(scratch, text)


@fuzz_settings(100)
@given(data=st.binary(max_size=300))
def test_random_bytes(scratch, data):
    write_and_check(scratch, data)


def _identifiers() -> list[str]:
    names = set()
    for p in SHIPPED:
        names.update(re.findall(r"[A-Za-z_]\w*", p.read_text(encoding="utf-8")))
    return sorted(names - set(KEYWORDS))


NAMES = _identifiers()
SHIPPED_UNITS = sorted({u for p in SHIPPED for u in
                        re.findall(r"\[[^\]\n]*\]", p.read_text(encoding="utf-8"))})
NASTY_UNITS = ["[Vx]", "[]", "[ ]", "[m^1e999]", "[10^10^10]", "[9^9^9]", "[m^-]", "[1/0]",
               "[(((]", "[m^m]", "[m^(1/3)]", "[1e308*1e308]", "[kg^-1.5e3]", "[__import__]",
               "[%]", "[m**0.5e-999]", "[degC/degF]", "[1]", "[m^99999999999999999999]"]
NUMBERS = ["0", "1", "2", "0.5", ".5", "1.", "3e2", "1e999", "1e-320", "1e-999", "0.0",
           "99999999999999999999", "007"]
STRINGS = ['"a"', '"V"', '""', '"\\q"', '"\\ud800"', '"\\U00110000"', '"\\x41"',
           '"data/wltc_3b.csv"', '"nope.csv"', '"/"', '"NMC"', '"m/s"', '"\\n"']
PUNCT = [";", ",", "(", ")", "{", "}", "=", ".", ":", "^", "+", "-", "*", "/", "<", "<=",
         ">", ">=", "==", "<>", ".*", "[", "]", '"', "'", "$", "//c\n", "/* c */", "/*", "\\"]
SPACES = st.sampled_from([" ", " ", " ", "\n", "\t", "", "\r\n", "\r", "\f", "  "])

TOKEN = st.one_of(
    st.sampled_from(KEYWORDS), st.sampled_from(NAMES), st.sampled_from(PUNCT),
    st.sampled_from(NUMBERS), st.sampled_from(SHIPPED_UNITS + NASTY_UNITS),
    st.sampled_from(STRINGS),
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True),
)


@st.composite
def token_soup(draw) -> str:
    tokens = draw(st.lists(TOKEN, max_size=80))
    out = []
    for t in tokens:
        out.append(t)
        out.append(draw(SPACES))
    return "".join(out)


@fuzz_settings(300)
@given(text=token_soup())
def test_token_soup(scratch, text):
    write_and_check(scratch, text)


# ---- generated programs: syntactically plausible, so the elaborator and checker run ------

TYPES = ["Real", "Real", "Integer", "Boolean", "String", "Voltage", "Current", "Power",
         "Energy", "Resistance", "Mass", "Time", "Cells.NCA_M35A", "Cells.GenericCell",
         "Packs.Pack", "Converters.DCDC", "Vehicles.Model3Glider", "Cycles.WLTC3bLow",
         "Topologies.SemiActiveHESS", "HESS.Units.Voltage", "Interfaces.Cell",
         "Interfaces.Motor", "Vehicles.Motor", "Interfaces.Pin", "Interfaces.TwoPin", "A", "B",
         "P.K", "Nowhere"]
LOCAL = ["x", "y", "z", "k", "p", "s", "c", "hess", "car", "cycle", "gamma", "E_tot",
         "hess.gamma", "hess.hp.cell", "car.motor.P_max", "p.E", "c.Q", "time", "P.g"]
FUNCS = ["der", "sqrt", "exp", "log", "sin", "abs", "min", "max", "ceil", "floor", "sign",
         "eps", "Cells.NCA_M35A", "sum", "size", "fill", "zeros", "ones", "A", "B", "M"]
ATTRS = ["start", "min", "max", "unit", "fixed", "nominal", "strat", "E", "Q", "cell",
         "hp.cell", "V_design", "P_design", "repeat", "file", "he.cell"]


@functools.cache
def _expr(depth: int = 0) -> st.SearchStrategy[str]:
    leaf = st.one_of(
        st.sampled_from(NUMBERS),
        st.builds(lambda n, u: f"{n} {u}", st.sampled_from(NUMBERS),
                  st.sampled_from(SHIPPED_UNITS + NASTY_UNITS)),
        st.sampled_from(LOCAL), st.sampled_from(STRINGS), st.sampled_from(["true", "false"]),
        st.sampled_from(["Cells.NMC_VTC4", "Cells.LTO32140", "{1, 2}", "{Cells.NMC_VTC4}",
                         "Cycles.WLTC3b(repeat = 2)", "x", "y", "k", "der(x)", "time",
                         "x[1]", "x[k]", "x[:]", "z[1, 2]", "z[:, 1]", "p[2].E", "{{1, 2}, {3}}",
                         "{{1, 2}, {3, 4}}", "sum(x)", "size(x, 1)", "fill(1, 3)", "zeros(2)",
                         "x[0]", "x[1.5]", "p.E",
                         'interpolate({0, 1}, {2, 3}, x, extrapolation = "hold")',
                         'interpolate({0, 1}, {0, 1}, {{1, 2}, {3, 4}}, x, y, '
                         'extrapolation = "refuse")',
                         'interpolate({1, 0}, {2, 3}, x, extrapolation = "hold")',
                         "interpolate({0, 1}, {2, 3}, x)", 'readColumn("drive.csv", "cycMps")',
                         'readColumn("nowhere.csv", "x")', "0:0.5:2 [V]"]),
    )
    if depth >= 3:
        return leaf
    sub = st.deferred(lambda: _expr(depth + 1))
    return st.one_of(  # operands in parentheses: the program parses, the checker decides
        leaf,
        st.builds(lambda a, op, b: f"({a}) {op} ({b})", sub,
                  st.sampled_from(["+", "-", "*", "/", "^", "<", "==", "and", "or"]), sub),
        st.builds(lambda f, args: f"{f}({', '.join(args)})", st.sampled_from(FUNCS),
                  st.lists(sub, max_size=3)),
        st.builds(lambda c, a, b: f"if {c} then {a} else {b}", sub, sub, sub),
        st.builds(lambda a: f"-({a})", sub),
        st.builds(lambda a: f"not ({a})", sub),
    )


EXPR = _expr()


@st.composite
def modifiers(draw) -> str:
    items = draw(st.lists(st.one_of(
        st.builds(lambda a, e: f"{a} = {e}", st.sampled_from(ATTRS), EXPR),
        st.builds(lambda a, t: f"redeclare {t} {a}", st.sampled_from(["cell", "car", "x"]),
                  st.sampled_from(TYPES))), max_size=3))
    return f"({', '.join(items)})" if items or draw(st.booleans()) else ""


@st.composite
def element(draw, classes: list[str]) -> str:
    kind = draw(st.sampled_from(["decl", "decl", "decl", "extends", "sweep", "objective",
                                 "import"]))
    if kind == "extends":
        base = draw(st.sampled_from(classes + TYPES))
        return f"  extends {base}{draw(modifiers())};"
    if kind == "sweep":
        target = draw(st.sampled_from(LOCAL))
        values = draw(st.sampled_from(["{0, 0.5, 1}", "0:0.25:1", "{Cells.NMC_VTC4}",
                                       "{60, 75} [kW*h]", "{}", "1:-1:0", "0:1e-320:1",
                                       "{1e999}", "{1 [V], 2}", "{x}", "0:0:1"]))
        return f"  sweep {target} in {values};"
    if kind == "objective":
        return f"  objective {draw(st.sampled_from(['energy', 'tco', 'energy_cs', 'cost']))};"
    if kind == "import":
        return f"  import {draw(st.sampled_from(['HESS.*', 'HESS.Units.*', 'HESS.Cells', 'X']))};"
    prefix = draw(st.sampled_from(["", "", "parameter ", "constant ", "input ", "output ",
                                   "replaceable ", "flow ", "parameter input "]))
    typ = draw(st.sampled_from(TYPES + classes))
    name = draw(st.sampled_from(["x", "y", "z", "k", "p", "s", "c", "hess", "car", "cycle"]))
    name += draw(st.sampled_from(["", "", "", "[2]", "[k]", "[:]", "[2, 3]", "[x]", "[-1]",
                                  "[1e9]"]))
    value = f" = {draw(EXPR)}" if draw(st.booleans()) else ""
    constraint = draw(st.sampled_from(["", "", "", " constrainedby Interfaces.Cell",
                                       " constrainedby Interfaces.Motor(P_max = 1 [W])",
                                       *(f" constrainedby {c}" for c in classes + TYPES)]))
    return f"  {prefix}{typ} {name}{draw(modifiers())}{value}{constraint};"


@st.composite
def program(draw) -> str:
    names = draw(st.lists(st.sampled_from(["A", "B", "M", "S", "P"]), min_size=1, max_size=3,
                          unique=True))
    lines = ["import HESS.*;", "import HESS.Units.*;"] if draw(st.booleans()) else []
    for name in names:
        kind = draw(st.sampled_from(["model", "model", "study", "record", "connector",
                                     "package", "partial model", "function"]))
        lines.append(f"{kind} {name}")
        if kind == "package" and draw(st.booleans()):
            lines += ["  constant Real g = " + draw(EXPR) + ";", "  model K", "    Real q;",
                      "  equation", "    q = g;", "  end K;"]
        lines += draw(st.lists(element(names), max_size=6))
        eqs = draw(st.lists(st.one_of(
            st.builds(lambda a, b: f"  {a} = {b};", EXPR, EXPR),
            st.builds(lambda r, a, b: f"  for i in {r} loop\n    {a} = {b};\n  end for;",
                      st.sampled_from(["1:3", "1:k", "{1, 2}", "x", "1:0.5:2", "3:1"]),
                      st.sampled_from(["x[i]", "z[i, i]", "y", "p[i].E"]), EXPR),
            st.sampled_from(["  connect(x, y);", "  connect(p.p, c.n);", "  connect(p[1], x);",
                             "  connect(x, x);", "  connect(c, hess);"])),
            max_size=4))
        if eqs or draw(st.booleans()):
            lines.append("equation")
            lines += eqs
        if draw(st.booleans()):
            lines += ["initial equation", f"  x = {draw(EXPR)};"]
        if draw(st.booleans()):
            lines += ["algorithm", f"  {draw(st.sampled_from(['y', 'x', 'z[1]', 'p.E']))} := "
                                   f"{draw(EXPR)};"]
        lines.append(f"end {name};")
    return "\n".join(lines) + "\n"


@fuzz_settings(300)
@given(text=program())
def test_generated_programs(scratch, text):
    write_and_check(scratch, text)


# ---- 2. mutations of every shipped file, in a copy of the library ------------------------


@pytest.fixture(scope="module")
def library_copy(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lib")
    shutil.copytree(MODELS, root / "models")
    shutil.copytree(REPO / "examples", root / "examples")
    return root


def copy_of(root: Path, shipped: Path) -> Path:
    return root / shipped.relative_to(REPO)


def qualified_name(path: Path) -> str:
    """HESS.Cells.NCA_M35A for models/HESS/Cells/NCA_M35A.hess (a package: its folder)."""
    rel = path.relative_to(MODELS) if MODELS in path.parents else Path(path.name)
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "package":
        parts.pop()
    return ".".join(parts)


IDENT = re.compile(r"\b[A-Za-z_]\w*\b")
UNIT = re.compile(rb"\[[^\]\n]*\]|unit\s*=\s*\"[^\"\n]*\"")
END = re.compile(rb"^\s*end \w+;\s*$", re.M)
CLASS_HEAD = re.compile(rb"^\s*(?:partial\s+)?(?:model|record|connector|package|study)\s+(\w+)"
                        rb"[^\n]*\n", re.M)
BAD_BYTES = [b"\xff", b"\xfe", b"\xc3", b"\xc3(", b"\xa0\xa1", b"\xed\xa0\x80", b"\xf8\x88",
             b"\xe2\x82", b"\xf0\x9f\x98", b"\x80", b"\x00", b"\xef\xbb\xbf"]
NONSENSE_UNITS = [b"[Vx]", b"[]", b"[m^1e999]", b"[10^10^10]", b"[m^-]", b"[1/0]", b"[kg kg]",
                  b"[USD/(kW*h]", b'unit = "Vx"', b'unit = ""', b"[m^m]", b"[(((]"]
MUTATIONS = ("delete_line", "duplicate_line", "swap_lines", "truncate", "flip_char",
             "misspell", "nonsense_unit", "remove_end", "extends_self", "unbalance_parens",
             "bad_bytes", "stack")


def mutate(data: bytes, kind: str, draw) -> bytes:
    """One mutation of a file's bytes; ``draw`` is hypothesis' data.draw."""
    def pick(n: int, label: str) -> int:
        return draw(st.integers(0, max(n - 1, 0)), label=label)

    lines = data.split(b"\n")
    if kind == "delete_line":
        i = pick(len(lines), "line")
        return b"\n".join(lines[:i] + lines[i + 1:])
    if kind == "duplicate_line":
        i = pick(len(lines), "line")
        return b"\n".join(lines[:i + 1] + lines[i:])
    if kind == "swap_lines":
        i, j = pick(len(lines), "line"), pick(len(lines), "other line")
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines)
    if kind == "truncate":
        return data[:pick(len(data) + 1, "cut")]
    if kind == "flip_char":
        k = pick(len(data), "at")
        new = draw(st.sampled_from([bytes([c]) for c in string.printable.encode()]
                                   + BAD_BYTES), label="char")
        return data[:k] + new + data[k + 1:]
    if kind == "misspell":
        text = data.decode("utf-8")
        found = list(IDENT.finditer(text))
        if not found:
            return data
        m = found[pick(len(found), "identifier")]
        word = m.group(0)
        i = pick(len(word), "letter")
        how = draw(st.sampled_from(["drop", "double", "swap", "replace", "case"]), label="how")
        if how == "drop":
            word = word[:i] + word[i + 1:]
        elif how == "double":
            word = word[:i] + word[i] + word[i:]
        elif how == "swap" and i + 1 < len(word):
            word = word[:i] + word[i + 1] + word[i] + word[i + 2:]
        elif how == "case":
            word = word.swapcase()
        else:
            word = word[:i] + draw(st.sampled_from("xqz_9Q"), label="letter") + word[i + 1:]
        return (text[:m.start()] + word + text[m.end():]).encode("utf-8")
    if kind == "nonsense_unit":
        found = list(UNIT.finditer(data))
        if not found:
            return data + b"\n[Vx]"
        m = found[pick(len(found), "unit")]
        new = draw(st.sampled_from(NONSENSE_UNITS + [m.group(0)[:-1] + b"x]"]), label="unit")
        return data[:m.start()] + new + data[m.end():]
    if kind == "remove_end":
        found = list(END.finditer(data))
        if not found:
            return data
        m = found[pick(len(found), "end")]
        return data[:m.start()] + data[m.end():]
    if kind == "extends_self":
        found = list(CLASS_HEAD.finditer(data))
        if not found:
            return data
        m = found[pick(len(found), "class")]
        name = m.group(1)
        if draw(st.booleans(), label="qualified"):
            within = re.search(rb"^within ([\w.]+);", data, re.M)
            name = (within.group(1) + b"." if within else b"") + name
        return data[:m.end()] + b"  extends " + name + b";\n" + data[m.end():]
    if kind == "unbalance_parens":
        parens = [i for i, c in enumerate(data) if c in b"()"]
        if parens and draw(st.booleans(), label="delete"):
            k = parens[pick(len(parens), "paren")]
            return data[:k] + data[k + 1:]
        k = pick(len(data) + 1, "at")
        return data[:k] + draw(st.sampled_from([b"(", b")", b"((", b"))"]), label="p") + data[k:]
    if kind == "bad_bytes":
        k = pick(len(data) + 1, "at")
        return data[:k] + draw(st.sampled_from(BAD_BYTES), label="bytes") + data[k:]
    assert kind == "stack"
    for _ in range(draw(st.integers(2, 4), label="depth")):
        sub = draw(st.sampled_from(MUTATIONS[:-1]), label="mutation")
        try:
            data = mutate(data, sub, draw)
        except UnicodeDecodeError:  # misspelling after a byte mutation: skip it
            continue
    return data


def check_mutated(root: Path, files: dict[Path, bytes], check: list[Path]) -> list[Outcome]:
    """Write the mutated copies, check, restore the originals."""
    originals = {p: p.read_bytes() for p in files}
    try:
        for p, data in files.items():
            p.write_bytes(data)
        return [hess_check(p, [root / "models"]) for p in check]
    finally:
        for p, data in originals.items():
            p.write_bytes(data)


def test_the_copied_library_checks_clean(library_copy):
    for shipped in SHIPPED:
        assert hess_check(copy_of(library_copy, shipped), [library_copy / "models"]).rc == 0


@pytest.mark.parametrize("shipped", SHIPPED, ids=[str(p.relative_to(REPO)) for p in SHIPPED])
@fuzz_settings(20)
@given(data=st.data())
def test_mutated_shipped_file(library_copy, shipped, data):
    target = copy_of(library_copy, shipped)
    original = shipped.read_bytes()
    kind = data.draw(st.sampled_from(MUTATIONS), label="mutation")
    mutated = mutate(original, kind, data.draw)
    check_mutated(library_copy, {target: mutated}, [target])


LIBRARY_CLASSES = [p for p in SHIPPED if MODELS / "HESS" in p.parents and
                   p.name not in ("package.hess", "Units.hess")]


@fuzz_settings(30)
@given(data=st.data())
def test_extends_cycle_between_two_library_classes(library_copy, data):
    """Rewrite a pair of classes (in two files) to extend each other; check both."""
    a, b = data.draw(st.lists(st.sampled_from(LIBRARY_CLASSES), min_size=2, max_size=2,
                              unique=True), label="pair")
    files = {}
    for this, other in ((a, b), (b, a)):
        text = this.read_bytes()
        head = CLASS_HEAD.search(text)
        files[copy_of(library_copy, this)] = (
            text[:head.end()] + b"  extends " + qualified_name(other).encode() + b";\n"
            + text[head.end():])
    outcomes = check_mutated(library_copy, files, list(files))
    assert all(o.rc == 1 for o in outcomes)
    assert any("extends cycle" in o.err for o in outcomes), outcomes[0].err


@fuzz_settings(40)
@given(data=st.data())
def test_mutated_library_seen_through_the_paper_study(library_copy, data):
    """A broken library file must give located errors in the study that uses it."""
    shipped = data.draw(st.sampled_from(LIBRARY_CLASSES), label="file")
    kind = data.draw(st.sampled_from(MUTATIONS), label="mutation")
    mutated = mutate(shipped.read_bytes(), kind, data.draw)
    study = copy_of(library_copy, MODELS / "paper_study.hess")
    check_mutated(library_copy, {copy_of(library_copy, shipped): mutated}, [study])


# ---- 3. regression cases: shrunk failures found while fuzzing ----------------------------


@dataclass
class Regression:
    file: str  # under tests/data/fuzz/check/
    line: int
    column: int
    message: str  # part of the first diagnostic's message


REGRESSION_CASES = [
    # RecursionError (exit 70) in the parser: deep parse trees
    Regression("long_sum.hess", 5, 63, "nested more than 150 levels deep"),
    Regression("deep_negation.hess", 5, 153, "nested more than 150 levels deep"),
    Regression("deep_packages.hess", 150, 1, "nested more than 150 levels deep"),
    Regression("deep_modifiers.hess", 2, 155, "nested more than 150 levels deep"),
    # RecursionError in the elaborator: a package constant defined through itself
    Regression("constant_cycle.hess", 2, 17, "constant 'P.g' is defined in terms of itself"),
    Regression("constant_self.hess", 2, 17, "constant 'P.g' is defined in terms of itself"),
    # RecursionError in the elaborator: 200 classes extending each other in a chain
    Regression("extends_chain.hess", 65, 1, "classes extend each other more than 64 deep"),
    # OverflowError / ValueError: Fraction() of an infinite or NaN exponent
    Regression("infinite_exponent.hess", 5, 9, "exponent of a quantity with a unit must be"),
    Regression("nan_exponent.hess", 5, 10, "exponent of a quantity with a unit must be"),
    # unit texts pint cannot take: OverflowError, AssertionError, a hang (10^10^10)
    Regression("unit_infinite_power.hess", 2, 22, "cannot read unit 'm^1e999'"),
    Regression("unit_dangling_power.hess", 2, 22, "cannot read unit 'm^-'"),
    Regression("unit_power_tower.hess", 2, 22, "cannot read unit '10^10^10'"),
    # OverflowError / ValueError: ranges with a step below 1e-308 or infinite ends
    Regression("range_tiny_step.hess", 7, 23, "the range has more than 1 000 000 points"),
    Regression("range_infinite.hess", 7, 23, "sweep values must be finite numbers"),
    # a lone surrogate escape made strings that cannot be printed or opened
    Regression("surrogate_escape.hess", 1, 10, "unknown escape '\\ud800'"),
    # old Mac line ends (CR only): the error named line 1 for the whole file
    Regression("cr_line_ends.hess", 2, 9, "expected ';' at the end of the statement"),
    # a form feed is no line break: the caret must sit under the line the error names
    Regression("form_feed.hess", 3, 7, "unknown name 'y'"),
    # a hang: two components of a class that extends their owner (2^64 instances before
    # the depth limit); and the same growth through distinct classes
    Regression("contains_itself.hess", 2, 5, "'b1' is a 'B' inside a 'B': a model cannot"),
    Regression("component_bomb.hess", 2, 1, "'C0' has more than 5000 component instances"),
    # 28 such classes: each one built up to the budget before it was refused (13 s)
    Regression("component_bomb_deep.hess", 3, 1, "'D0' has more than 5000 component "
                                                 "instances"),
    # OverflowError (exit 70): int() of an infinite array size
    Regression("infinite_array_size.hess", 3, 10, "the size of 'x' must be a whole number >= "
                                                  "0, found inf"),
    # ValueError (exit 70): units.describe() of the 'dims' of a string in an if branch
    Regression("if_string_branch.hess", 3, 27, "found 1 (dimensionless) and a string"),
    # a chain of 40 type definitions is not a cycle
    Regression("type_chain.hess", 43, 6, "type definitions form a cycle or nest more than 32"),
    # RecursionError: the constraining class contains the component (its plug check recursed)
    Regression("constraint_contains_itself.hess", 2, 19, "'b' is constrained by 'A', which "
                                                         "contains it"),
]


def test_every_regression_file_is_in_the_table():
    assert sorted(p.name for p in REGRESSIONS.glob("*.hess")) == sorted(
        c.file for c in REGRESSION_CASES)


@pytest.mark.parametrize("case", REGRESSION_CASES, ids=[c.file for c in REGRESSION_CASES])
def test_regression(case):
    path = REGRESSIONS / case.file
    o = hess_check(path)
    assert o.rc == 1
    first = o.headers()[0]
    assert first.startswith(f"{path}:{case.line}:{case.column}: error: "), o.err
    assert case.message in first, first
    # the line shown under the header is the line the header names
    shown = o.err.splitlines()[1]
    expected = source_lines(path.read_text(encoding="utf-8"))[case.line - 1]
    assert shown == "  " + expected.expandtabs(1)
