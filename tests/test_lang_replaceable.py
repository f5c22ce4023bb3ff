"""`replaceable … constrainedby …`: parse and print, the stdlib interfaces (Interfaces.Cell for
Pack.cell, Interfaces.Motor for Vehicle.motor), plug compatibility, access through the
constraining class only, and a user's own cell and motor through `hess check` and `hess run`
(files in tests/data/lang/replaceable, written as a user would)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hessdsl.diagnostics import HessError
from hessdsl.lang import printer
from hessdsl.lang.parser import parse
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.library import Library, library_roots

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "lang" / "replaceable"
ERRORS = DATA / "errors.hess"


def flatten(path: Path, name: str):
    lib = Library(library_roots(path))
    entries = {e.qname[-1]: e for e in lib.entries_of_file(lib.load_file(path))}
    return Elaborator(lib).flatten(entries[name])


def line_of(path: Path, text: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), 1) if text in line)


# ---- syntax ------------------------------------------------------------------------------


@pytest.mark.parametrize("text, printed", [
    ("model M\n  replaceable A a constrainedby B;\nend M;\n", None),
    ("model M\n  replaceable A a(x = 1) constrainedby P.B(y = 2, z(start = 0)) \"the a\";\n"
     "end M;\n", None),
    ("model M\n  replaceable A a, b constrainedby B \"both\";\nend M;\n",
     "model M\n  replaceable A a constrainedby B \"both\";\n"
     "  replaceable A b constrainedby B \"both\";\nend M;\n"),
])
def test_constrainedby_round_trips(text, printed):
    tree = parse(text)
    assert printer.unparse(tree) == (printed or text)
    assert parse(printer.unparse(tree)) == tree


def test_constrainedby_parts_in_the_tree():
    (decl,) = parse("model M\n  replaceable A a \"d\" constrainedby P.B(y = 2);\nend M;\n") \
        .classes[0].declarations
    assert decl.constraint == ("P", "B") and decl.description == "d"
    assert [m.path for m in decl.constraint_mods] == [("y",)]
    assert (decl.constraint_span.line, decl.constraint_span.column) == (2, 23)


def test_two_descriptions_are_refused_at_the_constraint():
    with pytest.raises(HessError) as err:
        parse("model M\n  replaceable A a \"one\" constrainedby B \"two\";\nend M;\n", "m.hess")
    (d,) = err.value.diagnostics
    assert (d.span.line, d.span.column) == (2, 25)
    assert d.message == "'a' has a description and so does its constraining clause"


# ---- the stdlib interfaces ---------------------------------------------------------------


def test_stdlib_cells_implement_the_cell_interface():
    lib = Library(library_roots())
    cell = lib.find(("HESS", "Interfaces", "Cell"))
    for name in ("GenericCell", "NCA_M35A", "NMC_VTC4", "LFP_ANR26650M1B", "LTO32140"):
        assert lib.is_subclass(lib.find(("HESS", "Cells", name)), cell), name
    motor = lib.find(("HESS", "Interfaces", "Motor"))
    assert lib.is_subclass(lib.find(("HESS", "Vehicles", "Motor")), motor)


def test_a_users_cell_that_extends_the_interface_fills_a_pack():
    flat = flatten(DATA / "packs.hess", "LinearPack")
    assert flat.components["p.cell"] == "LinearCell"
    env = evaluate_parameters(flat, {}, 1)
    ns, np_ = float(env["p.Ns"][0]), float(env["p.Np"][0])
    assert ns == np.ceil(400 / 4.2) and np_ == np.ceil(3.6e6 / (ns * 3.6 * 2 * 3600))


def test_a_plug_compatible_cell_needs_no_extends():
    flat = flatten(DATA / "packs.hess", "LoosePack")
    assert flat.components["p.cell"] == "LooseCell"
    assert "HESS.Interfaces.Cell" not in flat.component_bases["p.cell"]


@pytest.mark.parametrize("marker, column, message", [
    ("cell = NoSoC", 16, "'NoSoC' does not extend 'HESS.Interfaces.Cell' and cannot replace "
                         "'cell': it has no 'SoC'; 'T' has variability parameter, not variable"),
    ("p.cell.R25", 7, "'R25' is not an element of 'HESS.Interfaces.Cell', the class 'p.cell' "
                      "is constrained by"),
    ("NCA_M35A c constrainedby", 20, "constrainedby belongs to a replaceable declaration"),
    ("replaceable Real x", 22, "constrainedby applies to components of a model class, not to "
                               "a Real"),
    ("cell = Interfaces.Cell", 16, "'HESS.Interfaces.Cell' is partial and cannot replace "
                                   "'cell'"),
    ("replaceable NoSoC c", 21, "'NoSoC' does not extend 'HESS.Interfaces.Cell' and does not "
                                "fit the constraint of 'c': it has no 'SoC'; 'T' has "
                                "variability parameter, not variable"),
])
def test_misuse_is_a_located_error(run_cli, marker, column, message):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(ERRORS, marker)}:{column}: error: {message}" in err, err


def test_the_motor_is_replaceable_by_the_motor_interface():
    flat = flatten(DATA / "Car.hess", "Car")
    assert flat.components["motor"] == "EfficiencyMotor"
    env = evaluate_parameters(flat, {}, 1)
    assert float(env["motor.eta"][0]) == 0.8 and float(env["motor.P_max"][0]) == 100e3


# ---- through the CLI ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def user_parts_run(tmp_path_factory):
    """`hess run` of the study with the user's cell (hp) and motor: JSON and traces."""
    from hessdsl.cli import main

    out = tmp_path_factory.mktemp("user_parts")
    assert main(["run", str(DATA / "study.hess"), "--quiet", "--json", str(out / "r.json"),
                 "--traces", str(out / "traces")]) == 0
    return json.loads((out / "r.json").read_text()), out / "traces"


def test_user_cell_and_motor_run_in_the_paper_topology(user_parts_run):
    result, traces = user_parts_run
    (pair,) = result["pairs"]
    assert (pair["hp"], pair["hp_chemistry"]) == ("LinearCell", "LIN")
    point = pair["points"][0]
    assert point["feasible"] and point["gamma"] == 0.1
    assert (point["Ns_hp"], point["Np_hp"]) == (96, 9)  # ceil(400/4.2), ceil(6 kWh/(96*7.2 Wh))
    rows = np.genfromtxt(traces / "NCA_M35A-LinearCell_gamma_0.1000.csv", delimiter=",",
                         names=True)
    # the linear cell's law, independently: V = Ns*(3.2 V + 0.9 V*SoC - 0.02 Ohm*I/Np)
    volts = 96 * (3.2 + 0.9 * rows["SoC_hp_1"] - 0.02 * rows["I_hp_A"] / 9)
    assert np.allclose(volts, rows["V_hp_V"], rtol=1e-6, atol=0)
    # the constant-efficiency motor (eta 0.8, 100 kW), from the cycle and the glider alone
    speed = np.genfromtxt(REPO / "models/HESS/Cycles/data/wltc_low_3.csv", delimiter=",",
                          names=True)["cycMps"]
    v, a = (speed[1:] + speed[:-1]) / 2, np.diff(speed)
    m = 1380 + point["mass_cells_kg"]
    force = m * a + 0.5 * 1.2 * 0.23 * 2.22 * v**2 + np.where(v > 0, 0.009 * m * 9.81, 0)
    shaft = np.where(force > 0, force * v / 0.97, force * v * 0.97)
    p_em = np.where(v > 0, np.maximum(np.where(shaft > 0, 1.25, 0.75) * shaft, -100e3), 0)
    assert np.allclose(rows["P_em_W"], p_em, rtol=1e-6, atol=1e-2)
