"""A corpus of realistic one-line mistakes, each tried as a user would make it: on a copy of
the paper study, or on a copy of the standard library beside it (a `HESS` folder next to the
study shadows the shipped one), checked with `hess check`.

Every case asserts the exit status, the file and line the first matching error names (the
user's own line, not the library's, where the user made the slip) and the words that name
the mistake. Cases are data, not code: one line each, so adding a mistake is one line.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from hessdsl.resources import stdlib_root

REPO = Path(__file__).resolve().parent.parent
STUDY = "paper_study.hess"


@dataclass(frozen=True)
class Mistake:
    id: str
    file: str  # the file edited: the study, or a library file under HESS/
    old: str  # the text replaced (on one line)
    new: str
    words: str  # part of the message of the error that must be reported
    at: str | None = None  # the error's file when not the edited one
    line_of: str | None = None  # text on the error's line when not the edited line
    hint: str | None = None  # part of a hint of that error
    only: bool = False  # the only error reported


CELL = "HESS/Cells/GenericCell.hess"
LUMPED = "HESS/Cells/LumpedCell.hess"
NCA = "HESS/Cells/NCA_M35A.hess"
PACK = "HESS/Packs/Pack.hess"
SEMI = "HESS/Topologies/SemiActiveHESS.hess"
DCDC = "HESS/Converters/DCDC.hess"
CAR = "HESS/Vehicles/Model3Glider.hess"

MISTAKES = [
    # ---- the study: names -------------------------------------------------------------
    Mistake("import-typo", STUDY, "import HESS.*;", "import HES.*;", "no class or package 'HES'"),
    Mistake("vehicle-typo", STUDY, "Vehicles.Model3Glider car", "Vehicles.Model3Glidr car",
            "has no class 'Model3Glidr'", hint="did you mean 'Model3Glider'?"),
    Mistake("cycle-typo", STUDY, "Cycles.WLTC3b cycle", "Cycles.WLTC3 cycle",
            "has no class 'WLTC3'"),
    Mistake("cycle-modifier-typo", STUDY, "cycle(repeat = 5)", "cycle(repat = 5)",
            "has no element 'repat' to modify", hint="did you mean 'repeat'?"),
    Mistake("topology-typo", STUDY, "Topologies.SemiActiveHESS hess",
            "Topologies.SemiActiveHES hess", "has no class 'SemiActiveHES'"),
    Mistake("cell-typo", STUDY, "he.cell = Cells.NCA_M35A", "he.cell = Cells.NCA_M53A",
            "has no class 'NCA_M53A'", hint="did you mean 'NCA_M35A'"),
    Mistake("component-path-typo", STUDY, "he.cell = Cells.NCA_M35A",
            "he.cel = Cells.NCA_M35A", "has no element 'cel' to modify"),
    Mistake("cell-not-a-cell", STUDY, "he.cell = Cells.NCA_M35A", "he.cell = Packs.Pack",
            "cannot replace 'cell'"),
    Mistake("forgot-he-cell", STUDY, "he.cell = Cells.NCA_M35A, ", "",
            "'hess.he.cell' is still the partial class", hint="replace it, e.g. hess(he.cell =",
            line_of="Topologies.SemiActiveHESS hess(", only=True),
    Mistake("binding-typo", STUDY, "P_design = car.motor.P_max", "P_design = car.motor.Pmax",
            "'Pmax' is not an element of", hint="did you mean 'P_max'?"),
    Mistake("sweep-path-typo", STUDY, "sweep hess.gamma in", "sweep hess.gama in",
            "sweep: no parameter 'hess.gama'", hint="did you mean 'gamma'?"),
    Mistake("sweep-class-typo", STUDY, "Cells.LTO32140}", "Cells.LTO3214}",
            "has no class 'LTO3214'", hint="did you mean 'LTO32140'?"),
    Mistake("sweep-class-twice", STUDY, "Cells.LFP_ANR26650M1B, Cells.LTO32140",
            "Cells.NMC_VTC4, Cells.LTO32140", "'NMC_VTC4' is in the sweep twice"),
    Mistake("objective-typo", STUDY, "objective energy;", "objective energi;",
            "unknown objective 'energi'", hint="did you mean 'energy'"),
    Mistake("objective-sum-of-units", STUDY, "objective energy;",
            "objective hess.energy + hess.tco;", "the terms of an objective need one unit",
            hint="weigh it by a factor in W/(USD/s)"),
    Mistake("objective-name-typo", STUDY, "objective energy;", "objective hess.energi;",
            "unknown name 'hess.energi'", hint="did you mean 'energy'?"),
    Mistake("sustain-a-converter", STUDY, "objective energy;",
            "objective energy; sustain hess.dcdc;", "'hess.dcdc' is not a store",
            hint="did you mean 'hess.hp'"),
    Mistake("no-objective", STUDY, "  objective energy;\n", "",
            "study 'PaperStudy' names no objective", line_of="study PaperStudy",
            hint="add e.g. 'objective energy;'"),
    Mistake("end-name", STUDY, "end PaperStudy;", "end Paper;", "'end Paper;' closes study"),
    Mistake("duplicate-component", STUDY, 'Vehicles.Model3Glider car "the vehicle";',
            'Vehicles.Model3Glider car "the vehicle"; Vehicles.Model3Glider car;',
            "'car' is declared twice"),
    # ---- the study: values and units -----------------------------------------------------
    Mistake("unit-case", STUDY, "60 [kW*h]", "60 [KWh]", "unknown unit 'KWh'",
            hint="did you mean 'kW*h'?"),
    Mistake("unit-dimension", STUDY, "60 [kW*h]", "60 [kW]", "has unit W"),
    Mistake("unit-missing", STUDY, "V_design = 400 [V]", "V_design = 400", "has unit 1",
            hint="write 400 [V]"),
    Mistake("unit-unclosed", STUDY, "V_design = 400 [V]", "V_design = 400 [V",
            "unexpected character '['", hint="must close with ']'"),
    Mistake("negative-energy", STUDY, "E_tot = 60 [kW*h]", "E_tot = -60 [kW*h]",
            "'hess.E_tot' = -60 kW*h is below its minimum 0 kW*h"),
    Mistake("zero-voltage", STUDY, "V_design = 400 [V]", "V_design = 0 [V]",
            "it follows from 'hess.V_design' = 0 V"),
    Mistake("repeat-with-unit", STUDY, "repeat = 5)", "repeat = 5 [s])", "has unit s"),
    Mistake("repeat-not-whole", STUDY, "repeat = 5)", "repeat = 2.5)",
            "'cycle.repeat' is an Integer, but its value is 2.5", hint="write a whole number"),
    Mistake("repeat-zero", STUDY, "repeat = 5)", "repeat = 0)",
            "'cycle.repeat' = 0 is below its minimum 1"),
    # ---- the study: the cycle's file and settings, read as `hess run` reads them --------
    Mistake("repeat-past-the-limit", STUDY, "repeat = 5)", "repeat = 5000)",
            "repeating 'WLTC3b' 5000 times gives 9000001 samples, more than the limit",
            hint="use a smaller repeat count"),
    Mistake("time-scale-zero", STUDY, "repeat = 5)", "repeat = 5, time_scale = 0)",
            "time scale factor must be a finite number > 0, got 0.0"),
    Mistake("time-scale-swept-to-zero", STUDY, "sweep hess.gamma in 0:0.01:1;",
            "sweep hess.gamma in 0:0.01:1; sweep cycle.time_scale in {1, 0};",
            "time scale factor must be a finite number > 0, got 0.0"),
    Mistake("speed-column-typo", STUDY, "repeat = 5)", 'repeat = 5, speed_column = "cycMpz")',
            "column 'cycMpz' (speed) not found in the header", hint="did you mean 'cycMps'?"),
    Mistake("cycle-file-missing", STUDY, "Cycles.WLTC3b cycle(repeat = 5)",
            'Cycles.Cycle cycle(file = "wltc3b.csv")', "drive cycle file not found",
            hint="the path is relative to the folder of paper_study.hess"),
    Mistake("gamma-past-one", STUDY, "0:0.01:1;", "0:0.1:1.5;",
            "the sweep of 'hess.gamma' goes above its maximum 1"),
    Mistake("gamma-negative", STUDY, "0:0.01:1;", "{-0.1, 0.5};",
            "the sweep of 'hess.gamma' goes below its minimum 0: -0.1"),
    Mistake("range-backwards", STUDY, "0:0.01:1;", "1:0.01:0;", "needs step > 0"),
    Mistake("range-zero-step", STUDY, "0:0.01:1;", "0:0:1;", "needs step > 0"),
    Mistake("sweep-unit-each", STUDY, "sweep hess.gamma in 0:0.01:1;",
            "sweep hess.E_tot in {50 [kW*h], 60};", "write the unit once"),
    Mistake("sweep-unit-missing", STUDY, "sweep hess.gamma in 0:0.01:1;",
            "sweep hess.E_tot in {50, 60};", "sweep values have unit 1"),
    Mistake("sweep-a-variable", STUDY, "sweep hess.gamma in 0:0.01:1;",
            "sweep hess.P_ec in {1, 2} [W];", "only parameters can be swept"),
    Mistake("sweep-strings", STUDY, "sweep hess.gamma in 0:0.01:1;",
            'sweep hess.hp.cell.chemistry in {"NMC", "LFP"};', "is swept over strings",
            hint="sweep the class of hess.hp.cell"),
    Mistake("sweep-mixed", STUDY, "Cells.LTO32140}", "3}", "sweep values must be numbers"),
    # ---- the study: syntax and habits ------------------------------------------------------
    Mistake("missing-semicolon", STUDY, "sweep hess.gamma in 0:0.01:1;",
            "sweep hess.gamma in 0:0.01:1", "expected ';'"),
    Mistake("unclosed-string", STUDY, '"the vehicle";', '"the vehicle;',
            "unexpected character '\"'", hint="strings must close on the same line"),
    Mistake("single-quoted-description", STUDY, '"the vehicle"', "'the vehicle'",
            "unexpected character \"'\""),
    Mistake("assignment", STUDY, "E_tot = 60 [kW*h]", "E_tot := 60 [kW*h]",
            "':=' assigns in algorithm sections"),
    Mistake("annotation", STUDY, '"the vehicle";', '"the vehicle" annotation(Dialog);',
            "annotations are not supported yet"),
    Mistake("end-without-name", STUDY, "end PaperStudy;", "end;",
            "'end' needs the name of the class it closes"),
    Mistake("semicolon-after-name", STUDY, "study PaperStudy ", "study PaperStudy; ",
            "no ';' after a class name"),
    Mistake("hash-comment", STUDY, "import HESS.*;", "# uses the library\nimport HESS.*;",
            "comments start with '//'"),
    Mistake("double-semicolon", STUDY, "objective energy;", "objective energy;;",
            "an empty statement"),
    # ---- the library: equations --------------------------------------------------------------
    Mistake("equation-double-equals", LUMPED, "SoC = 1 - It/Q;", "SoC == 1 - It/Q;",
            "an equation is written with '='"),
    Mistake("equation-assignment", LUMPED, "der(It) = I ", "der(It) := I ",
            "':=' assigns in algorithm sections"),
    Mistake("python-power", CELL, "P_loss = R*I^2 ", "P_loss = R*I**2 ",
            "powers are written with '^'"),
    Mistake("unit-inconsistent", CELL, "V = Voc - R*I;", "V = Voc - R*I*I;",
            "'-' needs operands with the same unit, found V"),
    Mistake("exp-of-temperature", CELL, "exp(alphaR*(1/T - 1/Tref))",
            "exp(alphaR*(T - Tref))", "must be dimensionless"),
    Mistake("unknown-name", CELL, "alphaQ*(T - Tref))", "alphaQ*(T - Trf))",
            "unknown name 'Trf'", hint="did you mean 'Tref'?"),
    Mistake("unknown-function", CELL, "A*exp(-B*It)", "A*eps(-B*It)",
            "unknown function 'eps'", hint="did you mean 'exp'?"),
    Mistake("attribute-typo", LUMPED, "It(start = 0.1*Q)", "It(strat = 0.1*Q)",
            "'strat' is not an attribute", hint="did you mean 'start'?"),
    Mistake("start-wrong-unit", LUMPED, "It(start = 0.1*Q)", "It(start = 0.1)",
            "start of 'hess.hp.cell.It' has unit 1 (dimensionless)", hint="write 0.1 [A*h]"),
    Mistake("dimensionless-with-unit", CELL, "m = 1.05 ", "m = 1.05 [V] ", "has unit V"),
    Mistake("if-without-else", DCDC, "then P_bus/eta else P_bus*eta;", "then P_bus/eta;",
            "an if-expression needs an 'else' branch"),
    Mistake("if-equation", DCDC, "P_bat = if P_bus >= 0 then P_bus/eta else P_bus*eta;",
            "if P_bus >= 0 then P_bat = P_bus/eta; else P_bat = P_bus*eta; end if;",
            "if-equations are not supported"),
    Mistake("duplicate-equation", PACK, "  V = Ns*cell.V;", "  V = Ns*cell.V;\n  V = Ns*cell.V;",
            "this equation repeats the one at line", line_of="  V = Ns*cell.V;\n  V = Ns*cell.V;"),
    Mistake("missing-equation", PACK, "  R = Ns/Np*cell.R;\n", "", "under-determined",
            line_of="  Resistance R \"internal resistance"),
    Mistake("converter-if-on-its-output", DCDC, "P_bat = if P_bus >= 0 then",
            "P_bat = if P_bat >= 0 then",
            "an `if` on the control 'P_dc' that is not a converter's sign test",
            hint="the minimiser handles the kink where a converter's P_bus changes sign"),
    Mistake("converter-dead-band", DCDC, "P_bat = if P_bus >= 0 then",
            "P_bat = if P_bus >= 100 [W] then",
            "an `if` on the control 'P_dc' that is not a converter's sign test"),
    Mistake("topology-unit-slip", SEMI, "hp.P = P_em - P_dc;", "hp.P = P_em - P_dc + 1;",
            "'+' needs operands with the same unit, found W"),
    Mistake("rate-unit-slip", "HESS/Topologies/TwoPacks.hess", "he.Voc*he.I;", "he.Voc;",
            "'+' needs operands with the same unit, found W"),
    # ---- the library: values ------------------------------------------------------------------
    Mistake("efficiency-above-one", SEMI, "dcdc(eta = 0.98)", "dcdc(eta = 1.98)",
            "'hess.dcdc.eta' = 1.98 is above its maximum 1"),
    Mistake("cell-window-inverted", NCA, "V_max = 4.2 [V]", "V_max = 2.0 [V]",
            "the charge cut-off V_max of a cell must lie above its discharge cut-off V_min"),
    Mistake("cell-zero-capacity", NCA, "Q = 3.5 [A*h]", "Q = 0 [A*h]",
            "the rated capacity Q of a cell must be positive"),
    Mistake("cell-unit-typo", NCA, "Q = 3.5 [A*h]", "Q = 3.5 [Ahh]", "unknown unit 'Ahh'"),
    Mistake("cell-unit-dimension", NCA, "R25 = 0.040 [Ohm]", "R25 = 0.040 [V]", "has unit V"),
    Mistake("cell-extends-typo", NCA, "extends GenericCell(", "extends GenricCell(",
            "unknown class 'GenricCell'", hint="did you mean 'GenericCell'"),
    Mistake("cell-within-typo", NCA, "within HESS.Cells;", "within HESS.Cell;", "within"),
    Mistake("cell-string-unquoted", NCA, 'chemistry = "NCA"', "chemistry = NCA",
            "is a String"),
    Mistake("vehicle-unit-typo", CAR, "1380 [kg]", "1380 [kgg]", "unknown unit 'kgg'"),
]


@pytest.fixture(scope="module")
def library_copy(tmp_path_factory) -> Path:
    """The standard library, copied once; each library case copies this copy."""
    root = tmp_path_factory.mktemp("library")
    shutil.copytree(stdlib_root() / "HESS", root / "HESS")
    return root


def make_case(folder: Path, library_copy: Path, m: Mistake) -> tuple[Path, Path, str]:
    """The user's folder: the study, and the library beside it when a library file is edited.
    Returns (study, edited file, edited text)."""
    study = folder / STUDY
    shutil.copy(REPO / "models" / STUDY, study)
    if m.file != STUDY:
        shutil.copytree(library_copy / "HESS", folder / "HESS")
    edited = folder / m.file
    text = edited.read_text(encoding="utf-8")
    assert text.count(m.old) == 1, f"{m.id}: '{m.old}' must occur once in {m.file}"
    text = text.replace(m.old, m.new)
    edited.write_text(text, encoding="utf-8")
    return study, edited, text


def error_blocks(err: str) -> list[list[str]]:
    blocks: list[list[str]] = []
    for line in err.splitlines():
        if ": error: " in line and not line.startswith(" "):
            blocks.append([line])
        elif blocks:
            blocks[-1].append(line)
    return blocks


def test_the_corpus_is_large_and_distinct():
    assert len(MISTAKES) >= 60
    assert len({m.id for m in MISTAKES}) == len(MISTAKES)


@pytest.mark.parametrize("m", MISTAKES, ids=lambda m: m.id)
def test_a_mistake_is_an_error_at_the_users_line(tmp_path, library_copy, run_cli, m):
    study, edited, text = make_case(tmp_path, library_copy, m)
    code, _, err = run_cli("check", study)
    assert code == 1, err
    where = tmp_path / m.at if m.at else edited
    marker = m.line_of or m.new
    shown = (where.read_text(encoding="utf-8") if m.at else text)
    first = shown[: shown.index(marker)].count("\n") + 1  # the lines the edit (or marker) spans
    last = first + marker.count("\n")
    blocks = error_blocks(err)
    if m.only:
        assert len(blocks) == 1, err
    matching = [b for b in blocks if m.words in b[0]]
    assert matching, f"no error says {m.words!r}:\n{err}"
    header = matching[0][0]
    assert header.startswith(f"{where}:"), header
    line = int(header[len(f"{where}:"):].split(":", 1)[0])
    assert first <= line <= last, f"{header} (expected line {first}..{last})"
    if m.hint:
        assert any(m.hint in h for h in matching[0][1:] if h.startswith("  hint: ")), \
            "\n".join(matching[0])


# ---- the catalogue in docs/errors.md is this corpus -----------------------------------------

CATALOGUE = REPO / "docs" / "errors.md"


def catalogue() -> str:
    """docs/errors.md: every mistake of the corpus with the message it gets, grouped by the file
    the user edits. Written from the corpus, so the examples are exactly the tested ones."""
    out = [
        "# Error catalogue: a one-line mistake and what `hess check` says",
        "",
        "Each row is a realistic slip made on a copy of `models/paper_study.hess` or of the",
        "standard library beside it; the message is what `hess check` prints, at the user's own",
        "line (the file and line the test asserts). The table is generated from",
        "`tests/test_mistakes.py`, which runs every row in CI: regenerate it with",
        "`HESS_UPDATE_CATALOGUE=1 pytest tests/test_mistakes.py -k catalogue`.",
        "More messages, by construct, are listed in",
        "[the language reference](language.md#error-messages).",
    ]
    for file in dict.fromkeys(m.file for m in MISTAKES):
        out += ["", f"## `{file}`", "", "| mistake | written | the message says (and a hint) |",
                "|---|---|---|"]
        for m in (m for m in MISTAKES if m.file == file):
            written = f"`{_cell(m.old)}` → `{_cell(m.new)}`" if m.new else \
                f"`{_cell(m.old)}` deleted"
            said = f"{_cell(m.words)}" + (f" (hint: {_cell(m.hint)})" if m.hint else "")
            out.append(f"| {m.id} | {written} | {said} |")
    return "\n".join(out) + "\n"


def _cell(text: str) -> str:
    return text.strip().replace("\n", " ⏎ ").replace("|", "\\|").replace("`", "'")


def test_the_error_catalogue_is_the_corpus():
    if os.environ.get("HESS_UPDATE_CATALOGUE"):
        CATALOGUE.write_text(catalogue(), encoding="utf-8")
    assert CATALOGUE.read_text(encoding="utf-8") == catalogue(), \
        "docs/errors.md is out of date: HESS_UPDATE_CATALOGUE=1 pytest tests/test_mistakes.py"
