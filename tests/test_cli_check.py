"""`hess check`: the shipped library checks clean with one summary line per class, and every
user mistake gets `path:line:col: error: …`, the source line, a caret, and hints; never a
Python traceback."""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from hessdsl import cli
from hessdsl.lang.parser import parse

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
SHIPPED = sorted(MODELS.rglob("*.hess"))


def hess_check(capsys, *paths) -> tuple[int, str, str]:
    rc = cli.main(["check", *map(str, paths)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "internal error" not in err, err
    return rc, out, err


# ---- the shipped library -----------------------------------------------------------------


def test_every_shipped_file_checks_clean_with_one_line_per_class():
    proc = subprocess.run([sys.executable, "-m", "hessdsl.cli", "check", *map(str, SHIPPED)],
                          cwd="/", capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    lines = proc.stdout.splitlines()
    for path in SHIPPED:
        tree = parse(path.read_text(encoding="utf-8"), str(path))
        for cls in tree.classes:
            line = re.compile(rf"{re.escape(str(path))}: (partial )?{cls.kind} "
                              rf"([A-Za-z_.]+\.)?{cls.name}( \[[^]]*\])?: \S")
            assert [ln for ln in lines if line.match(ln)], (path, cls.name)
    assert len(lines) == sum(len(parse(p.read_text(encoding="utf-8")).classes)
                             for p in SHIPPED) + 2  # the paper study: one line per cell pair
    summary = {ln.split(": ")[1]: ln.split(": ", 2)[2] for ln in lines}
    assert summary["model HESS.Cells.NCA_M35A"] == (
        "9 equations, 9 unknowns, 3 states, 1 inputs, 31 parameters")
    assert summary["partial model HESS.Cells.GenericCell"].startswith("9 equations, 9 unknowns")
    assert summary["model HESS.Converters.DCDC"] == (
        "2 equations, 2 unknowns, 0 states, 1 inputs, 1 parameters")
    cells = [p for p in (MODELS / "HESS" / "Cells").glob("*.hess") if p.name != "package.hess"]
    assert summary["package HESS.Cells"] == f"{len(cells)} classes"
    studies = [ln for ln in lines if ": study PaperStudy [" in ln]
    assert [s.split("[")[1].split("]")[0] for s in studies] == [
        "hess.hp.cell = NMC_VTC4", "hess.hp.cell = LFP_ANR26650M1B", "hess.hp.cell = LTO32140"]
    assert all(s.endswith("; 101 design points, objective energy") for s in studies)


def test_the_short_test_study_checks_clean(capsys):
    rc, out, err = hess_check(capsys, REPO / "tests" / "data" / "short_study.hess")
    assert rc == 0 and err == ""
    assert out.count("study ShortStudy [") == 2
    assert "5 design points, objective energy" in out


# ---- bad inputs --------------------------------------------------------------------------

STUDY = """import HESS.*;

study S "test"
  Vehicles.Model3Glider car;
  Cycles.WLTC3bLow cycle;
  Topologies.SemiActiveHESS hess(he.cell = Cells.NCA_M35A, hp.cell = Cells.NMC_VTC4, P_design = car.motor.P_max);
  {}
  objective energy;
end S;
"""  # noqa: E501


@dataclass
class Case:
    id: str
    text: str
    line: int
    column: int
    width: int  # of the caret underline
    phrase: str  # part of the message
    hints: tuple[str, ...] = ()


CASES = [
    # -- syntax
    Case("missing-semicolon",
         "model M\n  parameter Real a = 1\n  parameter Real b = 2;\nend M;\n", 2, 23, 1,
         "expected ';' at the end of the statement",
         ("the next line starts with 'parameter', so this statement is unfinished",)),
    Case("unbalanced-open-paren", "model M\n  Real x;\nequation\n  x = (1 + 2;\nend M;\n",
         4, 13, 1, "unexpected ';'", ("expected ')'",)),
    Case("unbalanced-close-paren", "model M\n  Real x;\nequation\n  x = 1 + 2);\nend M;\n",
         4, 12, 1, "unexpected ')'", ("expected ';', a string",)),
    Case("unterminated-string", 'model M "oops\n  Real x;\nend M;\n', 1, 9, 1,
         "unexpected character '\"'", ("strings must close on the same line",)),
    Case("unclosed-unit-bracket", "model M\n  parameter Real a = 3 [V;\nend M;\n", 2, 24, 1,
         "unexpected character '['", ("a unit like [V] must close with ']' on the same line",)),
    Case("wrong-end-name", "model Motor\n  Real x;\nequation\n  x = 1;\nend Motr;\n", 5, 5, 4,
         "'end Motr;' closes model 'Motor'", ("write 'end Motor;'",)),
    Case("keyword-as-component-name", "model M\n  parameter Real model = 1;\nend M;\n", 2, 18,
         5, "'model' is a keyword and cannot be used as a name", ("choose another name",)),
    Case("keyword-as-variable", "model M\n  Real x;\nequation\n  x = sweep + 1;\nend M;\n",
         4, 7, 5, "'sweep' is a keyword and cannot be used as a name"),
    Case("unexpected-eof", "model M\n  Real x;\nequation\n  x = 1;\n", 4, 9, 1,
         "unexpected end of file"),
    Case("eof-inside-expression", "model M\n  Real x;\nequation\n  x = \n", 4, 7, 1,
         "unexpected end of file"),
    Case("stray-character", "model M\n  Real x;\nequation\n  x = 2 $ 3;\nend M;\n", 4, 9, 1,
         "unexpected character '$'"),
    Case("bad-escape", 'model M "a \\q b"\nend M;\n', 1, 12, 2,
         "unknown escape '\\q' in a string"),
    Case("keyword-misspelt", "model M\n  paramter Real a = 1;\nend M;\n", 2, 17, 1,
         "unexpected 'a'", ("'paramter' is not a keyword: did you mean 'parameter'?",)),
    Case("end-misspelt", "model M\n  Real x;\nequation\n  x = 1;\nedn M;\n", 5, 5, 1,
         "unexpected 'M'", ("'edn' is not a keyword: did you mean 'end'?",)),
    Case("class-keyword-misspelt", "modle M\nend M;\n", 1, 1, 5, "unexpected 'modle'",
         ("did you mean 'model'?",)),
    Case("section-keyword-misspelt",
         "model M\n  Real x(start = 0);\nequaton\n  der(x) = 1;\nend M;\n", 3, 1, 7,
         "unknown class 'equaton'", ("'equaton' is not a keyword: did you mean 'equation'?",)),
    # -- names
    Case("unknown-class", "model M\n  Rael x;\nend M;\n", 2, 3, 4, "unknown class 'Rael'",
         ("did you mean 'Real'?",)),
    Case("unknown-class-in-package", "import HESS.*;\nmodel M\n  Cells.NCA_M53A c;\nend M;\n",
         3, 3, 14, "'Cells' has no class 'NCA_M53A'",
         ("did you mean 'NCA_M35A' or 'NCA_M35A_Table'?",)),
    Case("unknown-variable", "model M\n  Real speed;\nequation\n  speed = sped + 1;\nend M;\n",
         4, 11, 4, "unknown name 'sped'", ("did you mean 'speed'?",)),
    Case("unknown-component-variable",
         "import HESS.*;\nmodel M\n  Converters.DCDC dc;\n  Real y;\nequation\n"
         "  y = dc.P_los;\nend M;\n", 6, 7, 8, "unknown name 'dc.P_los' in 'dc'",
         ("did you mean 'P_loss' or 'P_bus'?",)),
    Case("unknown-function", "model M\n  Real x;\nequation\n  x = eps(1);\nend M;\n", 4, 7, 6,
         "unknown function 'eps'", ("did you mean 'exp'?",)),
    Case("unknown-import", "import HESS.Cels;\nmodel M\n  Cels.NCA_M35A c;\nend M;\n", 1, 1,
         17, "import: no class or package 'HESS.Cels'", ("did you mean 'Cells' or 'Cycles'?",)),
    Case("unused-unknown-import", "import HESS.Unit.*;\nmodel M\n  Real x;\nequation\n"
         "  x = 1;\nend M;\n", 1, 1, 19, "import: no class or package 'HESS.Unit'",
         ("did you mean 'Units'?",)),
    Case("within-nowhere", "within Nowhere.Pkg;\nmodel M\nend M;\n", 1, 1, 1,
         "'within Nowhere.Pkg': no such package"),
    Case("unknown-attribute", "model M\n  Real x(strat = 0);\nequation\n  x = 1;\nend M;\n",
         2, 10, 9, "'strat' is not an attribute of a Real", ("did you mean 'start'?",)),
    Case("unknown-modifier-target",
         "model Base\n  parameter Real capacity = 1;\nend Base;\n"
         "model M\n  extends Base(capacty = 2);\nend M;\n", 5, 16, 11,
         "'M' has no element 'capacty' to modify", ("did you mean 'capacity'?",)),
    Case("duplicate-declaration", "model M\n  Real x;\n  Real x;\nequation\n  x = 1;\nend M;\n",
         3, 8, 1, "'x' is declared twice in 'M'"),
    Case("extends-cycle", "model A\n  extends B;\nend A;\nmodel B\n  extends A;\nend B;\n",
         1, 1, 1, "extends cycle: A -> B -> A",
         ("a class cannot extend itself, directly or indirectly",)),
    Case("not-replaceable",
         "import HESS.*;\nmodel M\n  Cells.GenericCell c = Cells.NCA_M35A;\nend M;\n", 3, 21, 18,
         "'c' is not replaceable, so its class cannot be changed",
         ("declare it 'replaceable Cells.GenericCell c'",)),
    Case("not-a-subclass",
         "import HESS.*;\nmodel M\n  Packs.Pack p(cell = Converters.DCDC, E = 1 [J], "
         "V_design = 1 [V]);\nend M;\n", 3, 16, 22,
         "'HESS.Converters.DCDC' does not extend 'HESS.Interfaces.Cell' and cannot replace "
         "'cell': it has no 'chemistry'"),
    Case("partial-instance", "import HESS.*;\nmodel M\n  Cells.GenericCell c;\nend M;\n",
         3, 3, 17, "'HESS.Cells.GenericCell' is partial and cannot be instantiated",
         ("use one of its subclasses",)),
    # -- units
    Case("joule-loss-as-voltage",
         "import HESS.Units.*;\nmodel M\n  parameter Resistance R = 1 [Ohm];\n  input Current I;\n"
         "  Voltage V;\nequation\n  V = R*I^2;\nend M;\n", 7, 3, 10,
         "equation is not unit-consistent: left side has unit V = m^2*kg/(A*s^3), right side "
         "has unit W = m^2*kg/s^3"),
    Case("exp-of-voltage",
         "import HESS.Units.*;\nmodel M\n  input Voltage U;\n  Real y;\nequation\n"
         "  y = exp(U);\nend M;\n", 6, 11, 1,
         "the argument of exp() must be dimensionless, found V = m^2*kg/(A*s^3)"),
    Case("plain-number-for-charge",
         "import HESS.Units.*;\nmodel M\n  parameter Charge Q = 3.5;\nend M;\n", 3, 24, 3,
         "value of 'Q' has unit 1 (dimensionless), but 'Q' is declared in A*h",
         ("write 3.5 [A*h]",)),
    Case("unknown-unit", "model M\n  parameter Real R = 40 [mOhmm];\nend M;\n", 2, 22, 10,
         "unknown unit 'mOhmm'", ("did you mean 'mOhm' (0.001 Ohm) or 'Ohm' (1 Ohm) "
         "or 'kOhm' (1000 Ohm)?",)),
    Case("sum-of-volts-and-amperes",
         "import HESS.Units.*;\nmodel M\n  input Voltage U;\n  input Current I;\n  Real y;\n"
         "equation\n  y = U + I;\nend M;\n", 7, 7, 5, "'+' needs operands with the same unit"),
    Case("der-of-parameter",
         "model M\n  parameter Real k = 1;\n  Real x;\nequation\n  x = der(k);\nend M;\n", 5, 11,
         1, "der() of parameter 'k' is always 0", ("a state must be a plain variable",)),
    Case("der-of-expression",
         "model M\n  Real x(start = 0);\nequation\n  der(2*x) = 1;\nend M;\n", 4, 7, 3,
         "der() takes a variable"),
    Case("wrong-arity", "model M\n  Real x;\nequation\n  x = max(1);\nend M;\n", 4, 7, 6,
         "max() of one argument takes an array"),
    Case("if-without-condition",
         "model M\n  Real x;\nequation\n  x = if 1 then 2 else 3;\nend M;\n", 4, 10, 1,
         "an if needs a condition, like x > 0"),
    Case("string-parameter-number", "model M\n  parameter String s = 3;\nend M;\n", 2, 24, 1,
         "'s' is a String; write a quoted string"),
    # -- structure
    Case("under-determined", "model M\n  Real x, y;\nequation\n  x = 1;\nend M;\n", 2, 11, 1,
         "'M' is under-determined: 1 equations for 2 unknowns; nothing determines 'y'"),
    Case("over-determined",
         "model M\n  parameter Real p = 1;\n  Real x;\nequation\n  x = p;\n  p = 2;\nend M;\n",
         6, 3, 6, "'M' is over-determined: equation at line 6 has no unknown left to solve for"),
    Case("parameter-cycle", "model M\n  parameter Real a = b;\n  parameter Real b = a;\nend M;\n",
         2, 18, 5, "parameters depend on each other in a cycle: a -> b -> a"),
    Case("parameter-uses-variable",
         "model M\n  Real x;\n  parameter Real k = x;\nequation\n  x = 1;\nend M;\n", 3, 22, 1,
         "the value of parameter 'k' uses 'x', which is a variable",
         ("parameters can only depend on parameters",)),
    Case("chained-comparison",
         "model M\n  Real x;\nequation\n  x = if 1 < 2 < 3 then 1 else 0;\nend M;\n", 4, 16, 1,
         "unexpected '<'"),
    # -- studies
    Case("sweep-unknown-parameter", STUDY.format("sweep hess.gama in 0:0.25:1;"), 7, 3, 28,
         "sweep: no parameter 'hess.gama'", ("did you mean 'gamma'?",)),
    Case("sweep-wrong-unit", STUDY.format("sweep hess.E_tot in {50, 60} [V];"), 7, 3, 33,
         "sweep values have unit V = m^2*kg/(A*s^3) but 'hess.E_tot' is in J",
         ("write the unit after the values, e.g. {…} [J]",)),
    Case("sweep-missing-unit", STUDY.format("sweep hess.E_tot in {50, 60};"), 7, 3, 29,
         "sweep values have unit 1 (dimensionless) but 'hess.E_tot' is in J"),
    Case("sweep-bad-range", STUDY.format("sweep hess.gamma in 1:0.25:0;"), 7, 23, 8,
         "a range start:step:stop needs step > 0 and stop >= start"),
    Case("sweep-unknown-class",
         STUDY.format("sweep hess.hp.cell in {Cells.NMC_VTC4, Cells.LTO3214};"), 7, 42, 13,
         "'Cells' has no class 'LTO3214'", ("did you mean 'LTO32140'?",)),
    Case("sweep-of-strings",
         STUDY.format('sweep hess.hp.cell.chemistry in {"NMC", "LFP"};'), 7, 36, 5,
         "'hess.hp.cell.chemistry' is swept over strings: sweep values are numbers or classes",
         ("a String parameter such as a chemistry label belongs to its class: sweep the class "
          "of hess.hp.cell instead: sweep hess.hp.cell in {ClassA, ClassB};",)),
    Case("sweep-a-variable", STUDY.format("sweep hess.P_ec in {1, 2} [W];"), 7, 3, 30,
         "sweep: 'hess.P_ec' is a variable, only parameters can be swept"),
    Case("unknown-objective",
         STUDY.format("").replace("objective energy", "objective energi"), 8, 3, 17,
         "unknown objective 'energi'",
         ("did you mean 'energy' or 'energy_cs'?", "objectives: energy, tco, energy_cs")),
    Case("sweep-unit-on-each-value", STUDY.format("sweep hess.E_tot in {50 [kW*h], 60};"), 7,
         24, 9, "write the unit once, after the set or range", ("e.g. {50, 60, 75} [kW*h]",)),
    Case("two-objectives", STUDY.format("objective tco;"), 8, 3, 17,
         "a study has one objective"),
    Case("study-without-roles", "study S\n  Real x;\nend S;\n", 1, 1, 1,
         "the study has no vehicle: declare a component whose class extends "
         "HESS.Vehicles.Vehicle"),
]


def caret(column: int, width: int) -> str:
    return "  " + " " * (column - 1) + "^" + "~" * (width - 1)


def blocks(err: str) -> list[list[str]]:
    """The rendered diagnostics: each starts with its `path:line:col: error:` header."""
    out: list[list[str]] = []
    for line in err.splitlines():
        if line.startswith("  ") and out:
            out[-1].append(line)
        else:
            out.append([line])
    return out


def test_there_are_enough_cases():
    assert len(CASES) >= 30
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(tmp_path, capsys, case):
    path = tmp_path / f"{case.id}.hess"
    path.write_text(case.text, encoding="utf-8")
    rc, out, err = hess_check(capsys, path)
    assert rc == 1
    prefix = f"{path}:{case.line}:{case.column}: error: "
    mine = [b for b in blocks(err) if b[0].startswith(prefix)]
    assert mine, err
    header, *rest = mine[0]
    assert case.phrase in header[len(prefix):], header
    source = case.text.splitlines()[case.line - 1]
    assert rest[0] == "  " + source.expandtabs(1)
    assert rest[1] == caret(case.column, case.width)
    hints = [h[len("  hint: "):] for h in rest[2:]]
    for hint in case.hints:
        assert hint in hints, rest
    assert "" not in hints  # no empty hint lines


def test_a_study_without_roles_names_each_missing_role(tmp_path, capsys):
    path = tmp_path / "s.hess"
    path.write_text("study S\n  Real x;\nend S;\n", encoding="utf-8")
    rc, _, err = hess_check(capsys, path)
    assert rc == 1
    assert [b[0] for b in blocks(err)] == [
        f"{path}:1:1: error: the study has no vehicle: declare a component whose class extends "
        "HESS.Vehicles.Vehicle",
        f"{path}:1:1: error: the study has no cycle: declare a component whose class extends "
        "HESS.Cycles.Cycle",
        f"{path}:1:1: error: the study has no topology: declare a component whose class extends "
        "HESS.Topologies.Topology",
    ]


def test_a_cycle_file_of_ones_own_is_read_by_check_and_its_columns_named(tmp_path, capsys):
    """A user's own CSV whose header lacks a column: at the header where the cycle leaves the
    column's name at its default (with the setting that names it), at the user's setting
    where the study names it; a well-named file checks clean."""
    (tmp_path / "mine.csv").write_text("t,v\n0,0\n1,2\n2,0\n", encoding="utf-8")
    path = tmp_path / "s.hess"

    def check(cycle: str):
        path.write_text(STUDY.format("").replace("Cycles.WLTC3bLow cycle;", cycle),
                        encoding="utf-8")
        return hess_check(capsys, path)

    rc, _, err = check('HESS.Cycles.Cycle cycle(file = "mine.csv", time_column = "t");')
    (block,) = blocks(err)
    assert rc == 1 and block[0] == (f"{tmp_path / 'mine.csv'}:1:1: error: column 'cycMps' "
                                    "(speed) not found in the header")
    assert "  hint: or name the file's speed column in the cycle: speed_column = \"…\"" in block
    rc, _, err = check('HESS.Cycles.Cycle cycle(file = "mine.csv", time_column = "t",\n'
                       '                          speed_column = "V");')
    (block,) = blocks(err)
    line, column = next((n, ln.index('"V"') + 1) for n, ln in
                        enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if '"V"' in ln)
    assert rc == 1 and block[0] == (f"{path}:{line}:{column}: error: column 'V' (speed) not "
                                    "found in the header")
    assert f"  note: {tmp_path / 'mine.csv'}:1:1: the header of mine.csv" in block
    rc, out, err = check('HESS.Cycles.Cycle cycle(file = "mine.csv", time_column = "t", '
                         'speed_column = "v");')
    assert (rc, err) == (0, "") and "study S" in out


def test_missing_parameter_in_a_study_points_at_the_library_and_says_how(tmp_path, capsys):
    path = tmp_path / "s.hess"
    path.write_text(STUDY.format("").replace(", P_design = car.motor.P_max", ""),
                    encoding="utf-8")
    rc, _, err = hess_check(capsys, path)
    topology = MODELS / "HESS" / "Topologies" / "Topology.hess"
    assert rc == 1
    (block,) = blocks(err)
    assert block[0] == f"{topology}:21:19: error: parameter 'hess.P_design' has no value"
    assert block[1].startswith("    parameter Power P_design")
    assert block[2].startswith(caret(19, 2))
    assert block[3] == "  hint: set it with a modifier, e.g. hess(P_design = …)"


def test_several_independent_errors_are_all_reported(tmp_path, capsys):
    path = tmp_path / "several.hess"
    path.write_text(
        "import HESS.Units.*;\n"
        "model M\n"
        "  parameter Resistance R = 1 [Ohm];\n"
        "  input Current I;\n"
        "  Voltage V;\n"
        "  Power P;\n"
        "  Rael bad;\n"
        "equation\n"
        "  V = R*I^2;\n"
        "  P = R*I;\n"
        "end M;\n"
        "model N\n"
        "  Real z;\n"
        "equation\n"
        "  z = zz;\n"
        "end N;\n"
        "model Fine\n"
        "  Real w;\n"
        "equation\n"
        "  w = 1;\n"
        "end Fine;\n", encoding="utf-8")
    rc, out, err = hess_check(capsys, path)
    assert rc == 1
    headers = [b[0] for b in blocks(err)]
    assert headers == [
        f"{path}:7:3: error: unknown class 'Rael'",
        f"{path}:9:3: error: equation is not unit-consistent: left side has unit "
        "V = m^2*kg/(A*s^3), right side has unit W = m^2*kg/s^3",
        f"{path}:10:3: error: equation is not unit-consistent: left side has unit "
        "W = m^2*kg/s^3, right side has unit V = m^2*kg/(A*s^3)",
        f"{path}:15:7: error: unknown name 'zz'",
    ]
    assert out == f"{path}: model Fine: 1 equations, 1 unknowns, 0 states, 0 inputs, " \
                  "0 parameters\n"


def test_several_files_one_bad(tmp_path, capsys):
    good, bad = tmp_path / "good.hess", tmp_path / "bad.hess"
    good.write_text("model G\n  Real x;\nequation\n  x = 1;\nend G;\n", encoding="utf-8")
    bad.write_text("model B\n  Real x;\nequation\n  x = y;\nend B;\n", encoding="utf-8")
    rc, out, err = hess_check(capsys, good, bad)
    assert rc == 1
    assert out.startswith(f"{good}: model G: 1 equations")
    assert err.startswith(f"{bad}:4:7: error: unknown name 'y'")


def test_non_utf8_file(tmp_path, capsys):
    path = tmp_path / "latin1.hess"
    path.write_bytes('model M\n  parameter Real a = 1 "caf\u00e9";\nend M;\n'.encode("latin-1"))
    rc, _, err = hess_check(capsys, path)
    assert rc == 1
    lines = err.splitlines()
    assert lines[0] == f"{path}:2:28: error: file is not valid UTF-8 (byte 0xe9)"
    assert lines[2] == caret(28, 1)
    assert lines[3] == "  hint: save the file as UTF-8"


def test_missing_file(tmp_path, capsys):
    path = tmp_path / "nope.hess"
    rc, out, err = hess_check(capsys, path)
    assert (rc, out) == (1, "")
    assert err == f"{path}: error: cannot read file: No such file or directory\n"


def test_a_directory_is_not_a_file(tmp_path, capsys):
    rc, _, err = hess_check(capsys, tmp_path)
    assert rc == 1
    assert err == f"{tmp_path}: error: cannot read file: Is a directory\n"


def test_tabs_and_crlf_keep_the_caret_aligned(tmp_path, capsys):
    path = tmp_path / "tabs.hess"
    path.write_bytes(b"model M\r\n\tReal x;\r\nequation\r\n\tx = y;\r\nend M;\r\n")
    rc, _, err = hess_check(capsys, path)
    lines = err.splitlines()
    assert lines[0] == f"{path}:4:6: error: unknown name 'y'"
    assert lines[1] == "   x = y;"
    assert lines[2] == caret(6, 1)


def test_subprocess_error_has_no_traceback(tmp_path):
    path = tmp_path / "bad.hess"
    path.write_text("model M\n  Real x\nend M;\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "hessdsl.cli", "check", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr.startswith(f"{path}:2:9: error: expected ';' at the end of the statement")
    assert "Traceback" not in proc.stderr


# ---- internal errors ---------------------------------------------------------------------


@pytest.fixture
def broken_check(tmp_path, monkeypatch):
    """A valid file and a `hess check` whose checker has a bug (raises RuntimeError)."""
    from hessdsl.compile import check

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(check, "check_file", broken)
    path = tmp_path / "ok.hess"
    path.write_text("model M\nend M;\n", encoding="utf-8")
    return path


def test_an_internal_error_exits_70_with_one_line(broken_check, capsys):
    rc = cli.main(["check", str(broken_check)])
    out, err = capsys.readouterr()
    assert rc == 70
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("hess: internal error: RuntimeError: boom.")
    assert "--debug" in lines[0]
    assert "Traceback" not in err


def test_debug_shows_the_traceback(broken_check, capsys):
    rc = cli.main(["--debug", "check", str(broken_check)])
    _, err = capsys.readouterr()
    assert rc == 70
    assert "Traceback" in err and "RuntimeError: boom" in err
