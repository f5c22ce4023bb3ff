"""Arrays: declarations with sizes from parameters (or `:` from the value), literals, ranges,
fill(), indexing and slices, for loops, sum/size/min/max, Modelica's products, component
arrays; each unrolled into scalars by elaboration, compiled, and every misuse a located
error. The models are user files in tests/data/lang/arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lang_models import compiled, flatten, parameters

from hessdsl.lang import printer
from hessdsl.lang.parser import parse
from hessdsl.model.evaluate import evaluate

DATA = Path(__file__).resolve().parent / "data" / "lang" / "arrays"
ERRORS = DATA / "errors.hess"


# ---- syntax ------------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(DATA.glob("*.hess")), ids=lambda p: p.name)
def test_every_array_file_round_trips(path):
    tree = parse(path.read_text(), str(path))
    assert parse(printer.unparse(tree), str(path)) == tree


def test_subscripts_ranges_and_for_in_the_tree():
    text = ("model M\n  Real v[n, :] = z;\nequation\n  for i in 1:n loop\n    v[i, 2] = 1;\n"
            "  end for;\nend M;\n")
    (cls,) = parse(text).classes
    (decl,) = cls.declarations
    assert len(decl.subscripts) == 2 and type(decl.subscripts[1]).__name__ == "Colon"
    (loop,) = cls.equations
    assert loop.iterator == "i" and loop.range.step is None
    (eq,) = loop.equations
    assert eq.lhs.name == ("v",) and len(eq.lhs.subscripts[0]) == 2
    assert printer.unparse(parse(text)) == text


def test_a_unit_literal_is_still_a_unit_after_a_number():
    (cls,) = parse("model M\n  parameter Real x[2] = {3 [V], 4 [V]};\nend M;\n").classes
    assert cls.declarations[0].value.items[0].unit == "V"


# ---- elaboration and compilation ---------------------------------------------------------


def test_a_string_of_cells_unrolls_and_compiles():
    flat = flatten(DATA / "Strings.hess", "Strings")
    assert [n for n in flat.variables if n.startswith("v[")] == ["v[1]", "v[2]", "v[3]", "v[4]"]
    p = parameters(flat)
    assert [p[f"R[{i}]"] for i in range(1, 5)] == pytest.approx([0.01, 0.02, 0.03, 0.04])
    assert [p[f"E0[{i}]"] for i in range(1, 5)] == [3.6] * 4
    fn = compiled(flat, ["V", "P_loss", "v[3]"])
    current = np.array([0.0, 10.0, -5.0])
    V, P_loss, v3 = fn(I=current)
    assert np.allclose(V, 4 * 3.6 - 0.1 * current, rtol=1e-14)
    assert np.allclose(P_loss, 0.1 * current**2, rtol=1e-14)
    assert np.allclose(v3, 3.6 - 0.03 * current, rtol=1e-14)


def test_array_algebra_matches_numpy():
    flat = flatten(DATA / "Algebra.hess", "Algebra")
    p = parameters(flat)

    def vec(name, n):
        return [p[f"{name}[{i}]"] for i in range(1, n + 1)]

    A, x = np.array([[1, 2], [3, 4]]), np.array([1, 1])
    assert vec("y", 2) == list(A @ x) and vec("yT", 2) == list(x @ A)
    assert [p[f"AA[{i},{j}]"] for i in (1, 2) for j in (1, 2)] == list((A @ A).ravel())
    assert p["dot"] == x @ (A @ x) == 10
    assert vec("soc", 5) == [0, 0.25, 0.5, 0.75, 1]
    assert p["lo"] == 4 and p["cols"] == 2
    assert vec("scaled", 5) == pytest.approx(list(1.5 * np.linspace(0, 1, 5)))
    assert vec("row2", 2) == [3, 4] and vec("col1", 2) == [1, 3]
    unrolled = {e.lhs.name[0]: float(evaluate(e.rhs, {})) for e in flat.equations}
    assert unrolled == {f"z[{i},{j}]": 10 * i + j for i in (1, 2) for j in (1, 2, 3)}


def test_component_arrays_get_their_own_modifiers():
    flat = flatten(DATA / "TwoPacks.hess", "TwoPacks")
    assert flat.components["p[1]"] == flat.components["p[2]"] == "HESS.Packs.Pack"
    assert flat.components["p[2].cell"] == "HESS.Cells.NCA_M35A"
    p = parameters(flat)
    ns = np.ceil(400 / 4.2)
    np1, np2 = (np.ceil(e * 3.6e6 / (ns * 3.6 * 3.5 * 3600)) for e in (10, 20))
    assert (p["p[1].Np"], p["p[2].Np"]) == (np1, np2) == (9, 17)
    assert p["strings"] == np1 + np2
    assert p["E_rated"] == pytest.approx((np1 + np2) * ns * 3.6 * 3.5 * 3600, rel=1e-14)


def test_a_parameter_that_sizes_an_array_cannot_be_swept(run_cli):
    code, _, err = run_cli("check", DATA / "sweep_size.hess")
    assert code == 1
    assert ("sweep_size.hess:14:3: error: sweep: 's.n' is fixed when the model is built: it "
            "sets an array size, an index or a table point") in err


def line_of(text: str) -> int:
    return next(i for i, ln in enumerate(ERRORS.read_text().splitlines(), 1) if text in ln)


@pytest.mark.parametrize("marker, column, message", [
    ("v[5] = 0", 5, "index 5 is out of range 1..4 of 'v'"),
    ("Real a[3] = {1, 2}", 25, "size mismatch: 'a' has size {3}, its value has size {2}"),
    ("v = {1, 2};", 3, "size mismatch: the left side is {4}, the right side {2}"),
    ("Real w[x]", 10, "the size of an array must be known when the model is built, but 'x' is "
                      "a variable"),
    ("b[2] = a + 1", 25, "'+' is not defined between an array and a scalar"),
    ("Real q[:]", 10, "'q' has a size ':' but no value to take it from"),
    ("Real s = {1, 2}", 22, "'s' is a scalar, but its value is an array of size {2}"),
    ("a[1.5]", 24, "an index must be a whole number, found 1.5"),
    ("b = A[1]", 22, "'A' has 2 dimensions, found 1 subscripts"),
    ("{{1, 2}, {3}}", 28, "the rows of an array literal differ in size: {2} and {1}"),
    ("c = a*b", 22, "size mismatch for '*': {2} and {3}"),
    ("v[i] = i", 7, "index 4 is out of range 1..3 of 'v'"),
])
def test_misuse_is_a_located_error(run_cli, marker, column, message):
    code, _, err = run_cli("check", ERRORS)
    assert code == 1
    assert f"errors.hess:{line_of(marker)}:{column}: error: {message}" in err, err
