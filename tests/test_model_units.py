"""Units: every equation and binding is checked for dimensional consistency, and the
message says where and with which dimensions."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from hessdsl.diagnostics import HessError, Span
from hessdsl.model import units
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.flat import FlatModel
from hessdsl.model.library import Library, library_roots

V_DIMS = "V = m^2*kg/(A*s^3)"
W_DIMS = "W = m^2*kg/s^3"


def flatten(tmp_path: Path, body: str, header: str = "import HESS.Units.*;\n") -> FlatModel:
    path = tmp_path / "m.hess"
    path.write_text(f"{header}model M\n{body}end M;\n", encoding="utf-8")
    lib = Library(library_roots(path))
    (entry,) = lib.entries_of_file(lib.load_file(path))
    return Elaborator(lib).flatten(entry, check_values=False)


def diagnostics(tmp_path: Path, body: str, header: str = "import HESS.Units.*;\n"):
    with pytest.raises(HessError) as err:
        flatten(tmp_path, body, header)
    return err.value.diagnostics


def line_col(d) -> tuple[int, int]:
    return d.span.line, d.span.column


# ---- equations ---------------------------------------------------------------------------


def test_joule_loss_written_as_a_voltage_names_both_dimensions(tmp_path):
    (d,) = diagnostics(tmp_path, "  parameter Resistance R = 1 [Ohm];\n  input Current I;\n"
                                 "  Voltage V;\nequation\n  V = R*I^2;\n")
    assert d.message == ("equation is not unit-consistent: left side has unit " + V_DIMS +
                         ", right side has unit " + W_DIMS)
    assert line_col(d) == (7, 3)
    assert (d.span.end_line, d.span.end_column) == (7, 13)  # the whole equation


def test_the_consistent_version_passes(tmp_path):
    flat = flatten(tmp_path, "  parameter Resistance R = 1 [Ohm];\n  input Current I;\n"
                             "  Voltage V;\n  Power P;\nequation\n  V = R*I;\n  P = R*I^2;\n")
    assert flat.variables["P"].dims == units.unit("W", Span("t")).dims
    assert len(flat.equations) == 2


def test_exp_of_a_dimensional_argument(tmp_path):
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Real y;\nequation\n  y = exp(U);\n")
    assert d.message == "the argument of exp() must be dimensionless, found " + V_DIMS
    assert line_col(d) == (6, 11)  # at the argument
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Real y;\nequation\n"
                                 "  y = log(U/(1 [V])) + log(U);\n")
    assert d.message == "the argument of log() must be dimensionless, found " + V_DIMS
    assert line_col(d) == (6, 28)


def test_sum_of_different_units(tmp_path):
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  input Current I;\n  Real y;\nequation\n"
                                 "  y = U + I;\n")
    assert d.message == "'+' needs operands with the same unit, found " + V_DIMS + " and A"
    assert line_col(d) == (7, 7)


def test_comparison_and_min_max_need_the_same_unit(tmp_path):
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Voltage y;\nequation\n"
                                 "  y = if U > 1 then U else 0;\n")
    assert d.message == "'>' needs operands with the same unit, found " + V_DIMS + \
        " and 1 (dimensionless)"
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  input Current I;\n  Voltage y;\n"
                                 "equation\n  y = max(U, I);\n")
    assert d.message == "max() needs operands with the same unit, found " + V_DIMS + " and A"


def test_sqrt_halves_dimensions(tmp_path):
    flat = flatten(tmp_path, '  parameter Area area = 4 [m^2];\n  Length side;\n'
                             "equation\n  side = sqrt(area);\n")
    assert flat.variables["side"].dims == (("[length]", Fraction(1)),)
    (d,) = diagnostics(tmp_path, "  parameter Area area = 4 [m^2];\n  Area bad;\n"
                                 "equation\n  bad = sqrt(area);\n")
    assert d.message == ("equation is not unit-consistent: left side has unit m^2, right side "
                         "has unit m")
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Real y;\nequation\n  y = sqrt(U);\n")
    assert d.message.endswith("right side has unit m*kg^(1/2)/(A^(1/2)*s^(3/2))")


def test_powers(tmp_path):
    flat = flatten(tmp_path, "  input Voltage U;\n  Real y(unit = \"V^2\");\n  Real z;\n"
                             "equation\n  y = U^2;\n  z = 2^(U/(1 [V]));\n")
    assert flat.variables["y"].dims == units.power(units.unit("V", Span("t")).dims, Fraction(2))
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Real y;\nequation\n  y = 2^U;\n")
    assert d.message == "an exponent must be dimensionless, found " + V_DIMS
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  input Real n;\n  Real y;\nequation\n"
                                 "  y = U^n;\n")
    assert d.message == "the exponent of a quantity with a unit must be a constant number"
    assert line_col(d) == (7, 9)


def test_der_divides_by_time(tmp_path):
    flat = flatten(tmp_path, "  input Current I;\n  Charge It(start = 0);\nequation\n"
                             "  der(It) = I;\n")
    assert flat.variables["It"].is_state
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Voltage x(start = 0);\nequation\n"
                                 "  der(x) = U;\n")
    assert d.message == ("equation is not unit-consistent: left side has unit "
                         "m^2*kg/(A*s^4), right side has unit " + V_DIMS)


def test_der_of_a_parameter_or_an_input(tmp_path):
    (d,) = diagnostics(tmp_path, "  parameter Real k = 1;\n  Real x;\nequation\n"
                                 "  x = der(k);\n")
    assert d.message == "der() of parameter 'k' is always 0"
    assert d.hints == ("a state must be a plain variable",)
    assert line_col(d) == (6, 11)
    (d,) = diagnostics(tmp_path, "  input Voltage U;\n  Real y;\nequation\n  y = der(U);\n")
    assert d.message == "der() of input 'U' is always 0"


# ---- bindings ----------------------------------------------------------------------------


def test_plain_number_for_a_dimensional_parameter_suggests_the_unit(tmp_path):
    (d,) = diagnostics(tmp_path, "  parameter Charge Q = 3.5;\n")
    assert d.message == ("value of 'Q' has unit 1 (dimensionless), but 'Q' is declared in A*h "
                         "(C = A*s)")
    assert d.hints == ("write 3.5 [A*h]",)
    assert line_col(d) == (3, 24)


def test_plain_number_in_a_modifier_or_start_value(tmp_path):
    (d,) = diagnostics(tmp_path, "  extends Cells.NCA_M35A(Q = 3.5);\n", "import HESS.*;\n")
    assert d.hints == ("write 3.5 [A*h]",)
    assert line_col(d) == (3, 30)
    (d,) = diagnostics(tmp_path, "  Charge It(start = 3);\nequation\n  der(It) = 1 [A];\n")
    assert d.message.startswith("start of 'It' has unit 1 (dimensionless)")
    assert d.hints == ("write 3 [A*h]",)


def test_wrong_unit_on_a_literal(tmp_path):
    (d,) = diagnostics(tmp_path, "  parameter Voltage V = 3 [A];\n")
    assert d.message == "value of 'V' has unit A, but 'V' is declared in V (" + V_DIMS + ")"
    assert d.hints == ()


def test_literal_zero_fits_any_unit(tmp_path):
    flat = flatten(tmp_path, "  Voltage V(start = 0, min = 0);\n  input Current I;\nequation\n"
                             "  V = if I > 0 then 0 else 1 [V];\n")
    assert flat.variables["V"].min.value == 0.0


def test_a_plain_number_is_dimensionless(tmp_path):
    (d,) = diagnostics(tmp_path, "  Voltage V;\nequation\n  V = 2;\n")
    assert d.message == ("equation is not unit-consistent: left side has unit " + V_DIMS +
                         ", right side has unit 1 (dimensionless)")


def test_unit_string_must_be_a_string(tmp_path):
    (d,) = diagnostics(tmp_path, "  Real x(unit = V);\n", "")
    assert d.message == 'unit must be a string like "V"'
    assert line_col(d) == (2, 17)


# ---- unknown units -----------------------------------------------------------------------


def test_unknown_unit_in_a_literal_with_did_you_mean(tmp_path):
    (d,) = diagnostics(tmp_path, "  parameter Resistance R = 40 [mOhmm];\n")
    assert d.message == "unknown unit 'mOhmm'"
    assert d.hints == ("did you mean 'mOhm' (0.001 Ohm) or 'Ohm' (1 Ohm) or 'kOhm' (1000 Ohm)?",)
    assert line_col(d) == (3, 28)


@pytest.mark.parametrize("written, hint", [
    # the same letters in another case: the user's magnitude, no size needed
    ("KWh", "did you mean 'kW*h'?"),
    ("kwh", "did you mean 'kW*h'?"),
    ("Kw", "did you mean 'kW'?"),  # not 'K' (kelvin)
    # the letters fit units of different sizes: each is given with its size
    ("mv", "did you mean 'mV' (0.001 V) or 'MV' (1e+06 V)?"),
    ("mw", "did you mean 'mW' (0.001 W) or 'MW' (1e+06 W)?"),
    # a near spelling may change the magnitude: it always says by how much
    ("kWhh", "did you mean 'kW*h' (3.6e+06 J) or 'kW' (1000 W)?"),
])
def test_unit_suggestions_never_change_the_magnitude_silently(tmp_path, written, hint):
    (d,) = diagnostics(tmp_path, f"  parameter Real x = 3 [{written}];\n")
    assert d.message == f"unknown unit '{written}'"
    assert d.hints == (hint,)


def test_unknown_unit_in_a_declaration_or_type(tmp_path):
    (d,) = diagnostics(tmp_path, '  Real x(unit = "mOhmm");\n', "")
    assert d.message == "unknown unit 'mOhmm'"
    assert line_col(d) == (2, 17)  # at the unit string
    (d,) = diagnostics(tmp_path, '  type X = Real(unit = "Vlt");\n  X x;\n', "")
    assert d.message == "unknown unit 'Vlt'"
    assert line_col(d) == (2, 24)  # where the type writes it


def test_unit_table():
    span = Span("t")
    assert units.unit("A*h", span).factor == 3600.0
    assert units.unit("degC", span).offset == 273.15
    assert units.unit("USD/(kW*h)", span).factor == pytest.approx(1 / 3.6e6, rel=1e-15)
    assert units.describe(units.DIMENSIONLESS) == "1 (dimensionless)"
    assert units.describe(units.unit("Ohm", span).dims) == "Ohm = m^2*kg/(A^2*s^3)"
    assert units.describe(units.unit("A", span).dims) == "A"
    assert units.describe(units.unit("mA*h", span).dims) == "C = A*s"
    with pytest.raises(HessError) as err:
        units.unit("furlongs_per_fortnight_x", span)
    assert err.value.diagnostics[0].message == "unknown unit 'furlongs_per_fortnight_x'"


# ---- integer rounding --------------------------------------------------------------------


def test_ceil_and_floor_treat_near_integers_as_integers(tmp_path):
    # 0.1*3/0.1 is 3.0000000000000004 in floating point: ceil must still give 3
    flat = flatten(tmp_path, "  parameter Integer n = ceil(0.1*3/0.1);\n"
                             "  parameter Integer m = floor(0.7/0.1);\n"
                             "  parameter Integer k = ceil(3.001);\n")
    env = evaluate_parameters(flat, {}, 1)
    assert 0.1 * 3 / 0.1 > 3 and 0.7 / 0.1 < 7  # the float values are off
    assert (env["n"][0], env["m"][0], env["k"][0]) == (3.0, 7.0, 4.0)
    assert isinstance(env["n"], np.ndarray)
