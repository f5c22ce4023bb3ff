"""Connectors and connection sets (Modelica semantics): potentials equal and flows summing to
zero over each set of two or more connectors, outside connectors counted negative, unconnected
flows zero, local balance of models with pins, balance of connector classes. Circuits written
with HESS.Interfaces.Pin in tests/data/lang/connect, solved and checked against Ohm's law."""

from __future__ import annotations

from pathlib import Path

import pytest
from lang_models import compiled, flatten

from hessdsl.lang import printer
from hessdsl.lang.parser import parse
from hessdsl.model.evaluate import references

DATA = Path(__file__).resolve().parent / "data" / "lang" / "connect"
CIRCUITS = DATA / "circuits.hess"
ERRORS = DATA / "errors.hess"


def test_connect_with_subscripts_round_trips():
    text = "model M\nequation\n  connect(p[2].n, gnd.p);\nend M;\n"
    assert printer.unparse(parse(text)) == text


def test_a_grounded_loop_balances_and_obeys_ohms_law():
    flat = flatten(CIRCUITS, "Series")
    # the ground node joins three pins: 2 potential equations and 1 current balance
    pins = {f"{c}.{v}" for c in ("r2.n", "src.n", "gnd.p") for v in ("v", "i")}
    node = [e for e in flat.equations if e.owner == ()
            and references(e.lhs) | references(e.rhs) <= pins]
    assert len(node) == 3
    i, v1, v2, ground = (x[0] for x in compiled(flat, ["src.i", "r1.v", "r2.v", "gnd.p.i"])())
    assert i == pytest.approx(-12 / 6, rel=1e-14)  # the source's current runs from n to p
    assert (v1, v2) == pytest.approx((4.0, 8.0), rel=1e-14)
    assert ground == 0.0  # no current leaves a loop through its ground


def test_outside_connectors_and_parallel_branches():
    flat = flatten(CIRCUITS, "Loaded")
    mid, load, src, par = (x[0] for x in compiled(flat, ["div.mid.v", "load.i", "src.i",
                                                         "par[3].i"])())
    lower = 1 / (1 / 3e3 + 1 / 6e3)  # the lower resistor in parallel with the load
    assert mid == pytest.approx(10 * lower / (1e3 + lower), rel=1e-12)
    assert load == pytest.approx(mid / 6e3, rel=1e-12)
    assert par == pytest.approx(10 / 4, rel=1e-12)
    drawn = 10 / (1e3 + lower) + 10 / 1 + 10 / 2 + 10 / 4
    assert src == pytest.approx(-drawn, rel=1e-12)


def test_models_with_pins_are_locally_balanced(run_cli):
    code, out, _ = run_cli("check", CIRCUITS)
    assert code == 0
    assert "model Divider: 15 equations, 18 unknowns" in out
    assert "locally balanced with 3 connector flows" in out
    assert "model Series: 20 equations, 20 unknowns" in out


def test_the_stdlib_pin_is_a_balanced_connector(run_cli):
    pin = Path(__file__).resolve().parents[1] / "models/HESS/Interfaces/Pin.hess"
    code, out, _ = run_cli("check", pin)
    assert code == 0 and "connector HESS.Interfaces.Pin: 1 potential and 1 flow variables" in out


def line_of(text: str) -> int:
    return next(i for i, ln in enumerate(ERRORS.read_text().splitlines(), 1) if text in ln)


@pytest.mark.parametrize("marker, column, message", [
    ("connector HalfPin", 1, "connector 'HalfPin' is unbalanced: 1 flow and 2 potential "
                             "variables"),
    ("connect(p, c)", 14, "connect() joins two connectors"),
    ("connect(p, f)", 3, "connectors differ: potential variables ['v'] of 'p' and ['phi'] of "
                         "'f'"),
    ("connect(a, b)", 3, "connect() belongs in an equation section, not an initial equation "
                         "section"),
    ("model Unbalanced", 1, "'Unbalanced' is not locally balanced: 3 equations and 1 connector "
                            "flows for 3 unknowns"),
])
def test_misuse_is_a_located_error(run_cli, marker, column, message):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(marker)}:{column}: error: {message}" in err, err


def test_an_unconnected_pin_carries_no_current():
    flat = flatten(CIRCUITS, "Dangling")
    (zero,) = [e for e in flat.equations if e.description == "an unconnected flow is zero"]
    assert zero.lhs.name == ("r3.n.i",)
    i3, v_free, i = (x[0] for x in compiled(flat, ["r3.i", "r3.n.v", "src.i"])())
    assert (i3, v_free, i) == pytest.approx((0.0, 12.0, -2.0), rel=1e-14)
