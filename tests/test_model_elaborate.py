"""Elaboration: extends chains and modifiers, redeclaration, inheritance cycles, name lookup
across files (within, imports, folder packages), package constants, literals in SI."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from hessdsl.diagnostics import HessError, Span
from hessdsl.lang import ast
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import Library, library_roots
from hessdsl.model.units import unit
from hessdsl.resources import stdlib_root


def write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")


def library(root: Path) -> Library:
    return Library([root, stdlib_root()])


def flatten_class(root: Path, qname: str, check_values: bool = True) -> FlatModel:
    lib = library(root)
    entry = lib.find(tuple(qname.split(".")))
    assert entry is not None, qname
    return Elaborator(lib).flatten(entry, check_values=check_values)


def flatten_text(root: Path, text: str, name: str, check_values: bool = True) -> FlatModel:
    """Elaborate class ``name`` of a single file (no within) written to ``root/main.hess``."""
    write(root, {"main.hess": text})
    lib = library(root)
    entries = {e.qname[-1]: e for e in lib.entries_of_file(lib.load_file(root / "main.hess"))}
    return Elaborator(lib).flatten(entries[name], check_values=check_values)


def errors_of(root: Path, text: str, name: str, check_values: bool = True) -> list:
    with pytest.raises(HessError) as err:
        flatten_text(root, text, name, check_values)
    return err.value.diagnostics


def values(flat: FlatModel) -> dict[str, float]:
    env = evaluate_parameters(flat, {}, 1)
    return {k: (v if isinstance(v, str) else float(v[0])) for k, v in env.items()}


# ---- extends and modifiers ---------------------------------------------------------------

CHAIN = """
model A
  parameter Real x = 1;
  parameter Real y = 2;
  parameter Real z = 3;
  parameter Real w = 4;
  Real s(start = 0.5);
equation
  der(s) = x/(1 [s]);
end A;

model B
  extends A(x = 10, y = 20, z = 30, s(start = 5));
end B;

model C
  extends B(y = 200, z = 300);
  parameter Real own = x + y;
end C;

model D
  C c(z = 3000, s(start = 50));
  C plain;
end D;
"""


def test_extends_chain_of_three_levels_outer_modifier_wins(tmp_path):
    c = flatten_text(tmp_path, CHAIN, "C")
    assert values(c) == {"x": 10.0, "y": 200.0, "z": 300.0, "w": 4.0, "own": 210.0}
    assert c.variables["s"].start == ast.Num(5.0, "5")
    assert [str(e.lhs.args[0].name[0]) for e in c.equations] == ["s"]  # inherited equation
    assert c.states() == [c.variables["s"]]


def test_component_modifier_beats_every_extends_level(tmp_path):
    d = flatten_text(tmp_path, CHAIN, "D")
    v = values(d)
    assert (v["c.x"], v["c.y"], v["c.z"], v["c.w"], v["c.own"]) == (10.0, 200.0, 3000.0, 4.0,
                                                                    210.0)
    assert (v["plain.z"], v["plain.own"]) == (300.0, 210.0)
    assert d.variables["c.s"].start == ast.Num(50.0, "50")
    assert d.variables["plain.s"].start == ast.Num(5.0, "5")
    assert d.components == {"": "D", "c": "C", "plain": "C"}
    assert d.component_bases["c"] == ("C", "B", "A")


DOTTED = """
model Inner
  parameter Real p = 1;
  parameter Real q = 2;
  Real v(start = 0);
equation
  der(v) = p*q/(1 [s]);
end Inner;

model Mid
  Inner i;
  parameter Real m = 5;
end Mid;

model Holder
  Mid s(i.p = 50);
end Holder;

model Top
  extends Holder(s.i.p = 6, s.m = 7);
  Mid t(i.p = 8, i(q = 9), i.v(start = 10));
  Holder h(s.i.q = 11);
end Top;
"""


def test_dotted_modifiers(tmp_path):
    top = flatten_text(tmp_path, DOTTED, "Top")
    v = values(top)
    assert (v["s.i.p"], v["s.i.q"], v["s.m"]) == (6.0, 2.0, 7.0)  # outer s.i.p beats s(i.p = 50)
    assert (v["t.i.p"], v["t.i.q"], v["t.m"]) == (8.0, 9.0, 5.0)
    assert (v["h.s.i.p"], v["h.s.i.q"]) == (50.0, 11.0)
    assert top.variables["t.i.v"].start == ast.Num(10.0, "10")
    assert sorted(e.owner for e in top.equations) == [("h", "s", "i"), ("s", "i"), ("t", "i")]


# ---- redeclaration -----------------------------------------------------------------------

CELLS = """
partial model BaseCell
  parameter Real Q;
  Real x(start = 0);
equation
  der(x) = Q/(1 [s]);
end BaseCell;

model CellA
  extends BaseCell(Q = 1);
end CellA;

model CellB
  extends BaseCell(Q = 2);
  parameter Real extra = 5;
end CellB;

model Other
  parameter Real Q = 3;
end Other;

model Pack
  replaceable BaseCell cell;
  parameter Real N = 2;
  parameter Real Qp = N*cell.Q;
end Pack;

model UseA
  Pack p(cell = CellA);
end UseA;

model UseB
  Pack p(redeclare CellB cell);
end UseB;

model UseB2
  Pack p(redeclare CellB cell(extra = 6), N = 3);
end UseB2;

model ViaExtends
  extends Pack(cell = CellB);
end ViaExtends;

model NotASubclass
  Pack p(cell = Other);
end NotASubclass;

model Fixed
  CellA c;
end Fixed;

model NotReplaceable
  extends Fixed(c = CellB);
end NotReplaceable;
"""


def test_redeclaration_by_a_subclass(tmp_path):
    a = flatten_text(tmp_path, CELLS, "UseA")
    assert a.components["p.cell"] == "CellA"
    assert values(a)["p.Qp"] == 2.0
    b = flatten_text(tmp_path, CELLS, "UseB")
    assert b.components["p.cell"] == "CellB"
    assert (values(b)["p.Qp"], values(b)["p.cell.extra"]) == (4.0, 5.0)
    b2 = flatten_text(tmp_path, CELLS, "UseB2")
    assert (values(b2)["p.Qp"], values(b2)["p.cell.extra"]) == (6.0, 6.0)
    via = flatten_text(tmp_path, CELLS, "ViaExtends")
    assert via.components["cell"] == "CellB" and values(via)["Qp"] == 4.0


def test_redeclaration_by_a_non_subclass_is_an_error(tmp_path):
    (d,) = errors_of(tmp_path, CELLS, "NotASubclass")
    assert d.message == ("'Other' does not extend 'BaseCell' and cannot replace 'cell': it has "
                         "no 'x'")
    assert (d.span.line, d.span.column) == (CELLS.splitlines().index("model NotASubclass") + 2, 10)


def test_redeclaring_a_non_replaceable_component_is_an_error(tmp_path):
    (d,) = errors_of(tmp_path, CELLS, "NotReplaceable")
    assert d.message == "'c' is not replaceable, so its class cannot be changed"
    assert d.hints == ("declare it 'replaceable CellA c'",)


def test_a_partial_class_cannot_be_instantiated(tmp_path):
    text = CELLS + "model UsesPartial\n  BaseCell c;\nend UsesPartial;\n"
    (d,) = errors_of(tmp_path, text, "UsesPartial")
    assert d.message == "'BaseCell' is partial and cannot be instantiated"


# ---- structural errors -------------------------------------------------------------------


def test_extends_cycle_is_reported_with_the_cycle(tmp_path):
    text = "model A\n  extends B;\nend A;\nmodel B\n  extends A;\nend B;\n"
    (d,) = errors_of(tmp_path, text, "A")
    assert d.message == "extends cycle: A -> B -> A"
    assert d.hints == ("a class cannot extend itself, directly or indirectly",)
    text3 = ("model A\n  extends B;\nend A;\nmodel B\n  extends C;\nend B;\n"
             "model C\n  extends A;\nend C;\n")
    (d,) = errors_of(tmp_path, text3, "B")
    assert d.message == "extends cycle: B -> C -> A -> B"
    (d,) = errors_of(tmp_path, "model S\n  extends S;\nend S;\n", "S")
    assert d.message == "extends cycle: S -> S"


def _doubling_classes(levels: int) -> str:
    """L0 holds two L1, each two L2, …: 2**levels - 1 instances below L0, plus a leaf."""
    text = "".join(f"model L{k}\n  L{k + 1} a, b;\nend L{k};\n" for k in range(levels))
    return text + f"model L{levels}\n  Real x;\nequation\n  x = 1;\nend L{levels};\n"


def test_too_many_instances_is_refused_before_any_is_built(tmp_path, monkeypatch):
    # L0 of 20 levels has 2**21 - 1 instances: refused from its declarations alone, the
    # same message as the budget gives while building
    built = []
    real = Elaborator._instantiate
    monkeypatch.setattr(Elaborator, "_instantiate",
                        lambda self, *a: built.append(a[0].name) or real(self, *a))
    (d,) = errors_of(tmp_path, _doubling_classes(20), "L0")
    assert d.message == "'L0' has more than 5000 component instances"
    assert built == []
    # through extends and a literal array size, too
    holder = _doubling_classes(20) + "model H\n  extends L1;\n  L2 more[3];\nend H;\n"
    (d,) = errors_of(tmp_path, holder, "H")
    assert d.message == "'H' has more than 5000 component instances"


def test_what_a_modifier_can_shrink_is_not_counted_ahead(tmp_path):
    # an array sized by a parameter may be empty, and a replaceable component may become a
    # small class: neither is refused from its declaration
    text = _doubling_classes(20) + (
        "model Small\n  Real x;\nequation\n  x = 2;\nend Small;\n"
        "model Empty\n  parameter Integer n = 0;\n  L0 none[n];\n  Real y;\n"
        "equation\n  y = 1;\nend Empty;\n"
        "model Swapped\n  replaceable L0 big constrainedby Small;\nend Swapped;\n"
        "model UsesSmall\n  Swapped s(redeclare Small big);\nend UsesSmall;\n")
    assert "y" in flatten_text(tmp_path, text, "Empty").variables
    assert "s.big.x" in flatten_text(tmp_path, text, "UsesSmall").variables


def test_duplicate_declarations(tmp_path):
    text = "model M\n  Real x;\n  parameter Real x = 1;\nequation\n  x = 2;\nend M;\n"
    (d,) = errors_of(tmp_path, text, "M")
    assert d.message == "'x' is declared twice in 'M'"
    assert (d.span.line, d.span.column) == (3, 18)
    assert d.hints == (f"first declared at {tmp_path / 'main.hess'}:2:8",)
    inherited = "model A\n  Real x;\nend A;\nmodel B\n  extends A;\n  Real x;\nend B;\n"
    (d,) = errors_of(tmp_path, inherited, "B", check_values=False)
    assert d.message == "'x' is declared twice in 'B'"
    assert d.span.line == 6


def test_unknown_modifier_target_with_did_you_mean(tmp_path):
    text = ("model Base\n  parameter Real capacity = 1;\nend Base;\n"
            "model M\n  extends Base(capacty = 2);\nend M;\n"
            "model N\n  Base b(capcity = 3);\nend N;\n")
    (d,) = errors_of(tmp_path, text, "M")
    assert d.message == "'M' has no element 'capacty' to modify"
    assert d.hints == ("did you mean 'capacity'?",)
    assert (d.span.line, d.span.column) == (5, 16)
    (d,) = errors_of(tmp_path, text, "N")
    assert d.message == "'Base' has no element 'capcity' to modify"
    assert d.hints == ("did you mean 'capacity'?",)


def test_unknown_attribute_with_did_you_mean(tmp_path):
    (d,) = errors_of(tmp_path, "model M\n  Real x(strat = 1);\nend M;\n", "M")
    assert d.message == "'strat' is not an attribute of a Real"
    assert d.hints == ("did you mean 'start'?",)


PLANT = """
model Plant
  parameter Real k;
  parameter Real c = 2;
  Real x(start = 0);
equation
  der(x) = (c - k*x)/(1 [s]);
end Plant;

study Incomplete
  Plant p;
end Incomplete;

study Complete
  Plant p(k = 0.5);
end Complete;
"""


def test_a_study_must_give_every_parameter_a_value(tmp_path):
    (d,) = errors_of(tmp_path, PLANT, "Incomplete")
    assert d.message == "parameter 'p.k' has no value"
    assert d.hints == ("set it with a modifier, e.g. p(k = …)",)
    assert (d.span.line, d.span.column) == (3, 18)
    assert values(flatten_text(tmp_path, PLANT, "Complete"))["p.k"] == 0.5
    # a library model may leave parameters to its users
    lib_model = flatten_text(tmp_path, PLANT, "Plant", check_values=False)
    assert lib_model.variables["k"].value is None


def test_independent_errors_are_all_reported(tmp_path):
    text = ("model M\n  Real a(strat = 0);\n  Undefined u;\n  parameter Real b = nothing;\n"
            "end M;\n")
    diags = errors_of(tmp_path, text, "M")
    assert [(d.span.line, d.message) for d in diags] == [
        (2, "'strat' is not an attribute of a Real"),
        (3, "unknown class 'Undefined'"),
        (4, "unknown name 'nothing'"),
    ]


def test_no_cascade_after_a_broken_declaration(tmp_path):
    text = "model M\n  Rael x;\n  Real y;\nequation\n  y = 2*x;\nend M;\n"
    (d,) = errors_of(tmp_path, text, "M")  # not also "unknown name 'x'" in the equation
    assert d.message == "unknown class 'Rael'"
    assert (d.span.line, d.span.column) == (2, 3)
    assert d.hints == ("did you mean 'Real'?",)


# ---- package constants -------------------------------------------------------------------

CONSTANTS = """
package Consts
  constant Real g(unit = "m/s^2") = 9.81 [m/s^2];
  constant Real two = 2;
end Consts;

model Weight
  import K = Consts;
  parameter Real m(unit = "kg") = 1500 [kg];
  parameter Real F(unit = "N") = m*Consts.g;
  parameter Real F2(unit = "N") = K.two*m*K.g;
end Weight;

model BadUnit
  parameter Real h(unit = "m") = Consts.g;
end BadUnit;
"""


def test_package_constants(tmp_path):
    w = flatten_text(tmp_path, CONSTANTS, "Weight")
    v = values(w)
    assert v["F"] == pytest.approx(1500 * 9.81, rel=1e-15)
    assert v["F2"] == pytest.approx(2 * 1500 * 9.81, rel=1e-15)
    # inlined as a number: the flat model has no variable for the constant
    assert w.variables["F"].value == ast.Binary("*", ast.Ref(("m",)), ast.Num(9.81, "9.81"))
    assert "Consts.g" not in w.variables and "g" not in w.variables


def test_package_constant_units_are_checked(tmp_path):
    (d,) = errors_of(tmp_path, CONSTANTS, "BadUnit")
    assert d.message.startswith("value of 'h' has unit m/s^2")
    assert "'h' is declared in m" in d.message


# ---- files, within, imports, roots -------------------------------------------------------

TREE = {
    "Lib/package.hess": 'package Lib "root package"\nend Lib;\n',
    "Lib/Types.hess": (
        "within Lib;\n"
        "package Types\n"
        '  type Voltage = Real(unit = "V");\n'
        '  type Current = Real(unit = "A");\n'
        '  type Resistance = Real(unit = "Ohm");\n'
        "end Types;\n"),
    # a folder package without package.hess
    "Lib/Parts/Resistor.hess": (
        "within Lib.Parts;\n"
        "import Lib.Types.*;\n"
        "model Resistor\n"
        "  parameter Resistance R = 1 [Ohm];\n"
        "  input Current i;\n"
        "  Voltage v;\n"
        "equation\n"
        "  v = R*i;\n"
        "end Resistor;\n"),
    # a package file holding several classes
    "Lib/Parts/Sources.hess": (
        "within Lib.Parts;\n"
        "package Sources\n"
        "  model Battery\n"
        "    import Lib.Types;\n"
        "    parameter Types.Voltage E = 12 [V];\n"
        "  end Battery;\n"
        "end Sources;\n"),
    # relative lookup: siblings through `within`, a parent's child through the parent
    "Lib/Parts/Divider.hess": (
        "within Lib.Parts;\n"
        "model Divider\n"
        "  Resistor top(R = 2 [Ohm]);\n"
        "  Resistor bottom;\n"
        "  Sources.Battery bat;\n"
        "  Types.Voltage ratio_check;\n"
        "equation\n"
        "  ratio_check = bat.E*bottom.R/(top.R + bottom.R);\n"
        "end Divider;\n"),
    # one class per file, with a local helper class in the same file
    "Lib/Parts/Multi.hess": (
        "within Lib.Parts;\n"
        "model Multi\n  Helper h;\nend Multi;\n"
        "model Helper\n  parameter Real p = 7;\nend Helper;\n"),
    "Lib/Parts/Wrong.hess": "within Lib;\nmodel Wrong\nend Wrong;\n",
    "Lib/Parts/Named.hess": "within Lib.Parts;\nmodel Other\nend Other;\n",
    "app/circuit.hess": (
        "import Lib.Parts.Resistor;\n"
        "import Lib.Types.*;\n"
        "import Bat = Lib.Parts.Sources.Battery;\n"
        "model Circuit\n"
        "  Resistor r1(R = 4 [Ohm]);\n"
        "  Bat bat(E = 6 [V]);\n"
        "  Voltage drop;\n"
        "equation\n"
        "  r1.i = bat.E/r1.R;\n"
        "  drop = r1.v;\n"
        "end Circuit;\n"),
}


def test_folder_packages_package_files_and_within(tmp_path):
    write(tmp_path, TREE)
    d = flatten_class(tmp_path, "Lib.Parts.Divider")
    assert d.components == {"": "Lib.Parts.Divider", "top": "Lib.Parts.Resistor",
                            "bottom": "Lib.Parts.Resistor", "bat": "Lib.Parts.Sources.Battery"}
    v = values(d)
    assert (v["top.R"], v["bottom.R"], v["bat.E"]) == (2.0, 1.0, 12.0)
    assert d.variables["ratio_check"].unit == "V"
    assert d.variables["top.i"].variability == "input"
    lib = library(tmp_path)
    assert lib.find(("Lib",)).kind == "package"
    assert lib.find(("Lib", "Parts")).node is None  # a folder without package.hess
    assert lib.find(("Lib", "Parts", "Sources", "Battery")).kind == "model"
    assert lib.find(("Lib", "Parts", "Nothing")) is None


def test_classes_of_one_file_see_each_other(tmp_path):
    write(tmp_path, TREE)
    m = flatten_class(tmp_path, "Lib.Parts.Multi")
    assert m.components["h"] == "Lib.Parts.Helper"
    assert values(m)["h.p"] == 7.0


def test_the_three_import_forms(tmp_path):
    write(tmp_path, TREE)
    path = tmp_path / "app" / "circuit.hess"
    lib = Library(library_roots(path, [tmp_path]))
    (entry,) = lib.entries_of_file(lib.load_file(path))
    flat = Elaborator(lib).flatten(entry)
    assert flat.components == {"": "Circuit", "r1": "Lib.Parts.Resistor",
                               "bat": "Lib.Parts.Sources.Battery"}
    assert flat.variables["drop"].unit == "V"  # through import Lib.Types.*
    assert (values(flat)["r1.R"], values(flat)["bat.E"]) == (4.0, 6.0)


def test_within_must_match_the_folder(tmp_path):
    write(tmp_path, TREE)
    lib = library(tmp_path)
    with pytest.raises(HessError) as err:
        lib.find(("Lib", "Parts", "Wrong"))
    (d,) = err.value.diagnostics
    assert d.message == "this file lies in package 'Lib.Parts' but says within Lib;"
    assert d.hints == ("write within Lib.Parts;",)
    assert (d.span.path, d.span.line) == (str(tmp_path / "Lib/Parts/Wrong.hess"), 1)


def test_a_file_must_define_the_class_it_is_named_after(tmp_path):
    write(tmp_path, TREE)
    with pytest.raises(HessError) as err:
        library(tmp_path).find(("Lib", "Parts", "Named"))
    assert err.value.diagnostics[0].message == "file Named.hess must define class 'Named'"


def test_a_class_in_a_broken_file_is_that_files_error_at_every_use(tmp_path):
    # the second lookup of the class used to find the name marked absent: "unknown class"
    write(tmp_path, {"Broken.hess": "model Broken\n  Real x = ;\nend Broken;\n",
                     "M.hess": "model M\n  Broken a;\n  Broken b;\nend M;\n"})
    for _ in range(2):
        with pytest.raises(HessError) as err:
            flatten_class(tmp_path, "M")
        assert {(d.span.path, d.message) for d in err.value.diagnostics} == {
            (str(tmp_path / "Broken.hess"), "unexpected ';'")}


def test_within_a_missing_package(tmp_path):
    write(tmp_path, {"x.hess": "within Nowhere.Pkg;\nmodel X\nend X;\n"})
    lib = library(tmp_path)
    with pytest.raises(HessError) as err:
        lib.entries_of_file(lib.load_file(tmp_path / "x.hess"))
    assert err.value.diagnostics[0].message == "'within Nowhere.Pkg': no such package"


def test_unknown_import(tmp_path):
    write(tmp_path, TREE)
    text = "import Lib.Parts.Resistr;\nmodel M\n  Resistr r;\nend M;\n"
    (d,) = errors_of(tmp_path, text, "M")
    assert d.message == "import: no class or package 'Lib.Parts.Resistr'"
    assert d.hints == ("did you mean 'Resistor'?",)
    assert (d.span.line, d.span.column) == (1, 1)
    lib = library(tmp_path)
    unused = lib.load_file(tmp_path / "main.hess")
    assert [x.message for x in lib.check_imports(unused)] == [d.message]


def test_library_roots_order(tmp_path, monkeypatch):
    main = tmp_path / "app" / "study.hess"
    extra, env_a, env_b = tmp_path / "extra", tmp_path / "envA", tmp_path / "envB"
    monkeypatch.setenv("HESS_PATH", os.pathsep.join([str(env_a), str(env_b)]))
    roots = library_roots(main, [extra])
    assert roots == [main.parent, extra, env_a, env_b, stdlib_root().resolve()]


def test_an_earlier_root_shadows_a_later_one(tmp_path):
    write(tmp_path, {"first/Pkg/M.hess": "within Pkg;\nmodel M\n  parameter Real a = 1;\nend M;\n",
                     "first/Pkg/package.hess": "package Pkg\nend Pkg;\n",
                     "second/Pkg/M.hess": "within Pkg;\nmodel M\n  parameter Real a = 2;\nend M;\n",
                     "second/Pkg/package.hess": "package Pkg\nend Pkg;\n"})
    lib = Library([tmp_path / "first", tmp_path / "second"])
    flat = Elaborator(lib).flatten(lib.find(("Pkg", "M")))
    assert values(flat)["a"] == 1.0


# ---- literals in SI ----------------------------------------------------------------------


@pytest.mark.parametrize("literal, declared, si", [
    ("3.5 [A*h]", "A*h", 12600.0),
    ("40 [mOhm]", "Ohm", 0.04),
    ("25 [degC]", "K", 298.15),
    ("2.8571 [1/(A*h)]", "1/(A*h)", 2.8571 / 3600),
    ("60 [kW*h]", "J", 2.16e8),
    ("48.5 [g]", "kg", 0.0485),
    ("100 [km/h]", "m/s", 100 / 3.6),
])
def test_unit_literals_convert_to_si(tmp_path, literal, declared, si):
    flat = flatten_text(tmp_path, f'model M\n  parameter Real p(unit = "{declared}") = {literal};\n'
                                  "end M;\n", "M")
    var = flat.variables["p"]
    assert var.value.value == pytest.approx(si, rel=1e-14)
    assert var.unit == declared  # the display unit; the value is SI
    assert var.dims == unit(declared, Span("t")).dims


def test_shipped_cell_parameters_are_si():
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", "NCA_M35A")))
    v = values(flat)
    assert v["Q"] == pytest.approx(12600.0, rel=1e-15)
    assert v["R25"] == pytest.approx(0.04, rel=1e-15)
    assert v["B"] == pytest.approx(2.8571 / 3600, rel=1e-15)
    assert v["mass"] == pytest.approx(0.0485, rel=1e-15)
    assert v["cost"] == pytest.approx(140 / 3.6e6, rel=1e-15)  # USD/(kW*h) -> USD/J
    assert v["b_cy"] == pytest.approx(0.1 / 3.5, rel=1e-14)  # 0.1 [h]/Q in 1/A
    assert v["a_cy"] == pytest.approx(0.2 / (2 * 400 * math.exp(0.1)), rel=1e-14)
    assert v["I_max"] == pytest.approx(521 * 0.0485 / 3.6, rel=1e-14)
    assert v["chemistry"] == "NCA"
    assert flat.variables["It"].start == ast.Binary("*", ast.Num(0.1, "0.1"), ast.Ref(("Q",)))


def test_a_partial_cell_left_unreplaced_is_one_error_at_the_users_line(tmp_path, run_cli):
    """Forgetting `he.cell = …` leaves the pack's replaceable cell at its partial class: one
    error at the study's component, naming the component and the classes that fit, with the
    library's declaration as a note — not an error per cell parameter inside the library."""
    study = tmp_path / "forgot.hess"
    study.write_text(
        "import HESS.*;\n\nstudy Forgot\n  Vehicles.Model3Glider car;\n  Cycles.WLTC3bLow cycle;\n"
        "  Topologies.SemiActiveHESS hess(P_design = car.motor.P_max);\n"
        "  sweep hess.hp.cell in {Cells.NMC_VTC4};\n  objective energy;\nend Forgot;\n",
        encoding="utf-8")
    code, _, err = run_cli("check", study)
    assert code == 1
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1
    assert errors[0].startswith(f"{study}:6:")
    assert "'hess.he.cell' is still the partial class" in errors[0]
    assert "replace it, e.g. hess(he.cell = " in err
    pack = stdlib_root() / "HESS" / "Packs" / "Pack.hess"
    assert f"note: {pack}:" in err and "'cell' is declared 'replaceable" in err
