"""The grammar and the printer: every construct parses to the expected AST, and
parse → unparse → parse gives the same AST (spans aside), for hand-written texts, every
shipped model, and random expressions."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hessdsl.diagnostics import HessError
from hessdsl.lang import ast
from hessdsl.lang.ast import (
    Binary,
    Bool,
    Call,
    ClassDef,
    Connect,
    Declaration,
    Equation,
    Extends,
    If,
    Import,
    Modification,
    Num,
    Range,
    Redeclaration,
    Ref,
    SetLit,
    Str,
    Unary,
)
from hessdsl.lang.builtins import KEYWORDS
from hessdsl.lang.parser import parse
from hessdsl.lang.printer import quote, unparse

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted(MODELS.rglob("*.hess"))


def roundtrip(text: str, path: str = "<test>") -> tuple[ast.File, str]:
    """Parse, print, parse again: the trees must be equal and printing a fixed point."""
    tree = parse(text, path)
    out = unparse(tree)
    again = parse(out, path)
    assert again == tree, out
    assert unparse(again) == out
    return tree, out


def expr_of(text: str) -> ast.Expr:
    return parse(f"model M\nequation\n  y = {text};\nend M;\n").classes[0].equations[0].rhs


def r(*parts: str) -> Ref:
    return Ref(tuple(parts))


def n(text: str, unit: str | None = None) -> Num:
    return Num(float(text), text, unit)


def only_class(text: str) -> ClassDef:
    tree, _ = roundtrip(text)
    (cls,) = tree.classes
    return cls


# ---- files, imports, classes -------------------------------------------------------------


def test_within_and_the_three_import_forms():
    tree, out = roundtrip(
        "within Lib.Sub;\n"
        "import HESS.Cells;\n"
        "import HESS.Units.*;\n"
        "import C = HESS.Cells.NCA_M35A;\n"
        "model M\n  import HESS.Packs;\n  import P = HESS.Packs.Pack;\nend M;\n")
    assert tree.within == ("Lib", "Sub")
    assert tree.imports == (
        Import(("HESS", "Cells")),
        Import(("HESS", "Units"), wildcard=True),
        Import(("HESS", "Cells", "NCA_M35A"), alias="C"),
    )
    assert tree.classes[0].imports == (Import(("HESS", "Packs")),
                                       Import(("HESS", "Packs", "Pack"), alias="P"))
    assert out.startswith("within Lib.Sub;\n\nimport HESS.Cells;\nimport HESS.Units.*;\n"
                          "import C = HESS.Cells.NCA_M35A;\n")


def test_type_definitions():
    tree, out = roundtrip(
        'package Units "types"\n'
        '  type Voltage = Real(unit = "V") "electric potential difference";\n'
        '  type Ratio = Real(min = 0, max = 1);\n'
        '  type Count = Integer;\n'
        'end Units;\n'
        'type Top = Units.Voltage(start = 1 [V]);\n')
    units, top = tree.classes
    voltage, ratio, count = units.classes
    assert (voltage.kind, voltage.name, voltage.type_base) == ("type", "Voltage", ("Real",))
    assert voltage.type_mods == (Modification(("unit",), Str("V")),)
    assert voltage.description == "electric potential difference"
    assert ratio.type_mods == (Modification(("min",), n("0")), Modification(("max",), n("1")))
    assert count.type_base == ("Integer",) and count.type_mods == ()
    assert top.type_base == ("Units", "Voltage")
    assert top.type_mods == (Modification(("start",), n("1", "V")),)
    assert 'type Voltage = Real(unit = "V") "electric potential difference";' in out


@pytest.mark.parametrize("kind", ["model", "record", "connector", "package", "study"])
@pytest.mark.parametrize("partial", [False, True])
def test_class_kinds_and_partial(kind, partial):
    text = f'{"partial " if partial else ""}{kind} Thing "what it is"\nend Thing;\n'
    cls = only_class(text)
    assert (cls.kind, cls.name, cls.partial, cls.description) == (kind, "Thing", partial,
                                                                 "what it is")
    assert unparse(cls) == text


def test_nested_classes():
    cls = only_class("package P\n  model A\n    Real x;\n  end A;\n"
                     "  package Q\n    record R\n    end R;\n  end Q;\nend P;\n")
    a, q = cls.classes
    assert (a.kind, a.name, a.declarations[0].name) == ("model", "A", "x")
    assert (q.classes[0].kind, q.classes[0].name) == ("record", "R")


def test_extends_with_nested_and_dotted_modifiers():
    cls = only_class(
        "model M\n"
        "  extends HESS.Packs.Pack(E = 10 [kW*h], cell.Q = 3.5 [A*h] \"capacity\",\n"
        "    V(start = 3, min = 0) = 4, cell(T(start = 300 [K])), a.b.c(start = 1));\n"
        "  extends Other;\n"
        "end M;\n")
    first, second = cls.extends
    assert first.base == ("HESS", "Packs", "Pack")
    assert first.mods == (
        Modification(("E",), n("10", "kW*h")),
        Modification(("cell", "Q"), n("3.5", "A*h"), description="capacity"),
        Modification(("V",), n("4"), (Modification(("start",), n("3")),
                                      Modification(("min",), n("0")))),
        Modification(("cell",), None,
                     (Modification(("T",), None, (Modification(("start",), n("300", "K")),)),)),
        Modification(("a", "b", "c"), None, (Modification(("start",), n("1")),)),
    )
    assert second == Extends(("Other",))


def test_redeclare():
    cls = only_class(
        "model M\n"
        "  Packs.Pack hp(redeclare Cells.NMC_VTC4 cell(N_cycles = 600), E = 1 [J]);\n"
        "  extends Base(redeclare Cells.LTO32140 cell);\n"
        "end M;\n")
    assert cls.declarations[0].mods == (
        Redeclaration(("cell",), ("Cells", "NMC_VTC4"), (Modification(("N_cycles",), n("600")),)),
        Modification(("E",), n("1", "J")),
    )
    assert cls.extends[0].mods == (Redeclaration(("cell",), ("Cells", "LTO32140")),)


def test_every_declaration_prefix():
    cls = only_class(
        "connector Pin\n  Voltage v;\n  flow Current i;\nend Pin;\n")
    assert [d.prefixes for d in cls.declarations] == [(), ("flow",)]
    cls = only_class(
        "model M\n"
        "  parameter Real p = 1;\n"
        "  constant Real c = 2;\n"
        "  input Real u;\n"
        "  output Real y;\n"
        "  replaceable Cells.GenericCell cell;\n"
        "  replaceable parameter Real q;\n"
        "  Real plain;\n"
        "end M;\n")
    prefixes = {d.name: d.prefixes for d in cls.declarations}
    assert prefixes == {"p": ("parameter",), "c": ("constant",), "u": ("input",),
                        "y": ("output",), "cell": ("replaceable",),
                        "q": ("replaceable", "parameter"), "plain": ()}
    variability = {d.name: d.variability for d in cls.declarations}
    assert variability == {"p": "parameter", "c": "constant", "u": "input", "y": "variable",
                           "cell": "variable", "q": "parameter", "plain": "variable"}


def test_several_components_in_one_declaration():
    cls = only_class('model M\n  parameter Voltage V0, K = -0.03 [V], A(min = 0) "amplitude";\n'
                     'end M;\n')
    assert cls.declarations == (
        Declaration(("parameter",), ("Voltage",), "V0"),
        Declaration(("parameter",), ("Voltage",), "K", value=Unary("-", n("0.03", "V"))),
        Declaration(("parameter",), ("Voltage",), "A", mods=(Modification(("min",), n("0")),),
                    description="amplitude"),
    )


def test_attributes_start_unit_min_max():
    cls = only_class('model M\n'
                     '  Real It(start = 0.1*Q, unit = "A*h", min = 0, max = Q) "charge";\n'
                     'end M;\n')
    (d,) = cls.declarations
    assert d.mods == (
        Modification(("start",), Binary("*", n("0.1"), r("Q"))),
        Modification(("unit",), Str("A*h")),
        Modification(("min",), n("0")),
        Modification(("max",), r("Q")),
    )
    assert d.description == "charge"


def test_description_strings_with_escapes():
    text = ('model M "say \\"hi\\"\\n\\ttab \\\\ back \\x41 \\u03b3 // not a comment"\n'
            '  Real x "caf\u00e9 \u03b3";\nend M;\n')
    cls = only_class(text)
    assert cls.description == 'say "hi"\n\ttab \\ back A \u03b3 // not a comment'
    assert cls.declarations[0].description == "caf\u00e9 \u03b3"


def test_unknown_escape_is_a_located_error():
    with pytest.raises(HessError) as err:
        parse('model M "ok \\q"\nend M;\n', "f.hess")
    (d,) = err.value.diagnostics
    assert (d.span.line, d.span.column) == (1, 13)
    assert d.message == "unknown escape '\\q' in a string"


@pytest.mark.parametrize("text, value, unit", [
    ("3.5 [A*h]", 3.5, "A*h"),
    ("40 [mOhm]", 40.0, "mOhm"),
    ("2.8571 [1/(A*h)]", 2.8571, "1/(A*h)"),
    ("60 [ kW*h ]", 60.0, "kW*h"),
    ("1e-4 [V/K]", 1e-4, "V/K"),
    (".5", 0.5, None),
    ("7", 7.0, None),
])
def test_unit_literals(text, value, unit):
    e = expr_of(text)
    assert isinstance(e, Num)
    assert (e.value, e.unit) == (value, unit)
    assert unparse(e) == text.replace("[ kW*h ]", "[kW*h]")


def test_sets_ranges_sweeps_objective():
    cls = only_class(
        "study S\n"
        "  sweep hess.hp.cell in {Cells.NMC_VTC4, Cells.LFP_ANR26650M1B, Cells.LTO32140};\n"
        "  sweep hess.gamma in 0:0.01:1;\n"
        "  sweep hess.V_design in 300:50:500 [V];\n"
        "  sweep hess.E_tot in {50, 60, 75} [kW*h];\n"
        "  sweep hess.hp.cell in {Cells.NMC_VTC4(N_cycles = 600)};\n"
        "  objective energy;\n"
        "end S;\n")
    s = cls.sweeps
    assert s[0].path == ("hess", "hp", "cell")
    assert s[0].values == SetLit((r("Cells", "NMC_VTC4"), r("Cells", "LFP_ANR26650M1B"),
                                  r("Cells", "LTO32140")))
    assert s[1].values == Range(n("0"), n("0.01"), n("1"))
    assert s[2].values == Range(n("300"), n("50"), n("500"), "V")
    assert s[3].values == SetLit((n("50"), n("60"), n("75")), "kW*h")
    assert s[4].values.items == (Call(("Cells", "NMC_VTC4"), (), (("N_cycles", n("600")),)),)
    assert [o.expr for o in cls.objectives] == [r("energy")]


def test_equation_and_initial_equation_sections():
    cls = only_class(
        "model M\n  Real x, y;\n"
        "equation\n  der(x) = -x \"decay\";\n  y = 2*x;\n"
        "initial equation\n  x = 1;\n"
        "end M;\n")
    assert cls.equations == (
        Equation(Call(("der",), (r("x"),)), Unary("-", r("x")), "decay"),
        Equation(r("y"), Binary("*", n("2"), r("x"))),
    )
    assert cls.initial_equations == (Equation(r("x"), n("1")),)


def test_functions_and_if_elseif_else():
    e = expr_of("if x > 0 then abs(exp(log(sqrt(x)))) elseif x == 0 then min(a, 1) "
                "else max(der(z), -1)")
    assert e == If(
        ((Binary(">", r("x"), n("0")),
          Call(("abs",), (Call(("exp",), (Call(("log",), (Call(("sqrt",), (r("x"),)),)),)),))),
         (Binary("==", r("x"), n("0")), Call(("min",), (r("a"), n("1"))))),
        Call(("max",), (Call(("der",), (r("z"),)), Unary("-", n("1")))))
    assert unparse(e) == ("if x > 0 then abs(exp(log(sqrt(x)))) elseif x == 0 then min(a, 1) "
                          "else max(der(z), -1)")
    assert expr_of("true and not false") == Binary("and", Bool(True), Unary("not", Bool(False)))
    assert expr_of('"text"') == Str("text")


def test_connect():
    cls = only_class("model M\n  Pin a, b;\nequation\n  connect(a.p, b.n);\nend M;\n")
    assert cls.equations == (Connect(Ref(("a", "p")), Ref(("b", "n"))),)


def test_comments_are_ignored():
    with_comments = (
        "// leading line comment\n"
        "/* a block\n   comment over lines */\n"
        "model M \"desc // kept\" // trailing\n"
        "  Real x /* inline */ = 1 + /* in an expression */ 2;\n"
        "end M; // done\n")
    plain = 'model M "desc // kept"\n  Real x = 1 + 2;\nend M;\n'
    assert parse(with_comments) == parse(plain)
    roundtrip(with_comments)


# ---- precedence and the printer ----------------------------------------------------------


def test_precedence_as_parsed():
    assert expr_of("-x^2") == Unary("-", Binary("^", r("x"), n("2")))
    assert expr_of("a - b - c") == Binary("-", Binary("-", r("a"), r("b")), r("c"))
    assert expr_of("a/b/c") == Binary("/", Binary("/", r("a"), r("b")), r("c"))
    assert expr_of("2^3^2") == Binary("^", n("2"), Binary("^", n("3"), n("2")))
    assert expr_of("a + b*c") == Binary("+", r("a"), Binary("*", r("b"), r("c")))
    assert expr_of("2^-x^2") == Binary("^", n("2"), Unary("-", Binary("^", r("x"), n("2"))))
    assert expr_of("-a*b") == Binary("*", Unary("-", r("a")), r("b"))
    assert expr_of("a < b + 1") == Binary("<", r("a"), Binary("+", r("b"), n("1")))
    assert expr_of("not a and b or c") == Binary(
        "or", Binary("and", Unary("not", r("a")), r("b")), r("c"))
    assert expr_of("a or b and c") == Binary("or", r("a"), Binary("and", r("b"), r("c")))
    assert expr_of("not x < 1") == Unary("not", Binary("<", r("x"), n("1")))


@pytest.mark.parametrize("written, printed", [
    ("((a))", "a"),
    ("(a + b)*c", "(a + b)*c"),
    ("a + (b*c)", "a + b*c"),
    ("(a - b) - c", "a - b - c"),
    ("a - (b - c)", "a - (b - c)"),
    ("a - (b + c)", "a - (b + c)"),
    ("(a/b)*c", "a/b*c"),
    ("a*(b/c)", "a*(b/c)"),
    ("a/(b*c)", "a/(b*c)"),
    ("(2^3)^2", "(2^3)^2"),
    ("2^(3^2)", "2^3^2"),
    ("-(x^2)", "-x^2"),
    ("(-x)^2", "(-x)^2"),
    ("a^(-b)", "a^-b"),
    ("x^(1/2)", "x^(1/2)"),
    ("-(-a)", "- -a"),
    ("-(a*b)", "-(a*b)"),
    ("(-a)*b", "-a*b"),
    ("a*(-b)", "a*-b"),
    ("a + (-b)", "a + -b"),
    ("(a < b) and (c >= d)", "a < b and c >= d"),
    ("(a < b) == c", "(a < b) == c"),
    ("not (a and b)", "not (a and b)"),
    ("(not a) and b", "not a and b"),
    ("a and (b or c)", "a and (b or c)"),
    ("(if c then 1 else 2) + 1", "(if c then 1 else 2) + 1"),
    ("f((a + b), (if c then d else e))", "f(a + b, if c then d else e)"),
    ("(3.5 [A*h])*2", "3.5 [A*h]*2"),
    ("(2 [m])^2", "2 [m]^2"),
    ("x/(1 [h])", "x/1 [h]"),
])
def test_minimal_parentheses(written, printed):
    e = expr_of(written)
    assert unparse(e) == printed
    assert expr_of(printed) == e


def test_printing_a_generated_model():
    """A model built in Python (no parse) prints as valid text that parses back to it."""
    x, v = r("x"), r("v")
    cls = ClassDef(
        "model", "Oscillator", "generated",
        declarations=(
            Declaration(("parameter",), ("Real",), "k", value=n("2.5", "1/s^2")),
            Declaration((), ("Real",), "x", mods=(Modification(("start",), n("1")),)),
            Declaration((), ("Real",), "v", mods=(Modification(("start",), n("0")),)),
        ),
        equations=(
            Equation(Call(("der",), (x,)), v),
            Equation(Call(("der",), (v,)),
                     Unary("-", Binary("*", r("k"), Binary("-", x, Binary("^", x, n("3")))))),
        ))
    text = unparse(ast.File("gen.hess", None, (), (cls,)))
    assert text == (
        'model Oscillator "generated"\n'
        "  parameter Real k = 2.5 [1/s^2];\n"
        "  Real x(start = 1);\n"
        "  Real v(start = 0);\n"
        "equation\n"
        "  der(x) = v;\n"
        "  der(v) = -(k*(x - x^3));\n"
        "end Oscillator;\n")
    assert parse(text, "gen.hess").classes[0] == cls


def test_unparse_rejects_non_nodes():
    with pytest.raises(TypeError):
        unparse(42)


# ---- the shipped library -----------------------------------------------------------------


def test_the_library_is_found():
    assert len(SHIPPED) >= 25
    assert MODELS / "paper_study.hess" in SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(MODELS)))
def test_every_shipped_file_round_trips(path):
    tree, out = roundtrip(path.read_text(encoding="utf-8"), str(path))
    assert tree.classes, "every shipped file defines a class"
    assert f"end {tree.classes[-1].name};" in out


def test_round_trip_keeps_the_generic_cell_equations():
    path = MODELS / "HESS" / "Cells" / "GenericCell.hess"
    tree, out = roundtrip(path.read_text(encoding="utf-8"), str(path))
    cell = tree.classes[0]
    assert cell.partial and len(cell.equations) == 5  # and 4 in LumpedCell
    assert "  V = Voc - R*I;\n" in out
    path = MODELS / "HESS" / "Cells" / "LumpedCell.hess"
    tree, out = roundtrip(path.read_text(encoding="utf-8"), str(path))
    assert "  mass*cp*der(T) = P_loss - kappa*(T - T_amb) \"lumped heat balance\";\n" in out


# ---- random expressions ------------------------------------------------------------------

IDENT = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,4}", fullmatch=True).filter(
    lambda s: s not in KEYWORDS)
NUMBER_TEXT = st.one_of(
    st.integers(0, 10**6).map(str),
    st.floats(0, 1e9, allow_nan=False, allow_infinity=False).map(repr),
    st.sampled_from(["0.5", ".5", "3.", "1e-4", "2.5E+3", "007"]))
UNIT = st.sampled_from([None, None, None, "V", "A*h", "1/(A*h)", "kW*h", "mOhm", "m/s^2"])

LEAF = st.one_of(
    st.builds(lambda t, u: Num(float(t), t, u), NUMBER_TEXT, UNIT),
    st.builds(lambda parts: Ref(tuple(parts)), st.lists(IDENT, min_size=1, max_size=3)),
    st.builds(Bool, st.booleans()),
    st.builds(Str, st.text(max_size=8)),
)


def _compound(children):
    binary_ops = st.sampled_from(["+", "-", "*", "/", "^", "<", "<=", ">", ">=", "==", "<>",
                                  "and", "or"])
    return st.one_of(
        st.builds(Unary, st.sampled_from(["-", "+", "not"]), children),
        st.builds(Binary, binary_ops, children, children),
        st.builds(lambda b, o: If(tuple(b), o),
                  st.lists(st.tuples(children, children), min_size=1, max_size=3), children),
        st.builds(lambda f, a, k: Call(tuple(f), tuple(a), tuple(k)),
                  st.lists(IDENT, min_size=1, max_size=2), st.lists(children, max_size=3),
                  st.lists(st.tuples(IDENT, children), max_size=2)),
        st.builds(lambda items, u: SetLit(tuple(items), u), st.lists(children, max_size=3), UNIT),
    )


EXPRESSIONS = st.recursive(LEAF, _compound, max_leaves=24)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(EXPRESSIONS)
def test_random_expressions_round_trip(e):
    text = unparse(e)
    assert expr_of(text) == e, text


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=30))
def test_random_strings_round_trip(value):
    text = quote(value)
    assert "\n" not in text and "\r" not in text
    assert expr_of(text) == Str(value)
