"""The compiled cell functions (the .hess equations through SymPy and codegen) agree with the
hand-written numpy reference of paper-study §4 and §6 to 1e-12, for each shipped cell.

Units: the reference uses It in A*h and rates per second; the compiled model is SI (It in
coulombs, so der(It) is a current in A)."""

# ruff: noqa: E741  (I is a current)

from __future__ import annotations

import numpy as np
import pytest
from reference import paper_reference as pr

from hessdsl.compile.codegen import generate_function, load_functions
from hessdsl.compile.solve import causalize
from hessdsl.compile.symbolic import to_sympy
from hessdsl.compile.system import build_system
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate, evaluate_parameters
from hessdsl.model.library import Library, library_roots

CELLS = ["NCA_M35A", "NMC_VTC4", "LFP_ANR26650M1B", "LTO32140"]
OUTPUTS = ["Voc", "R", "V", "der(It)", "der(T)", "der(delta)"]
AH = 3600.0  # coulombs per ampere-hour


@pytest.fixture(scope="module")
def library():
    return Library(library_roots())


def compile_cell(library, name):
    """(function, its argument names, parameter values) for one cell elaborated alone."""
    flat = Elaborator(library).flatten(library.find(("HESS", "Cells", name)))
    system = build_system(flat)
    assert system.inputs == ["I"] and sorted(system.states) == ["It", "T", "delta"]
    params = evaluate_parameters(flat, {}, 1)
    env = {k: v for k, v in params.items() if not isinstance(v, str)}
    for s in system.states:
        env[s] = evaluate(flat.variables[s].start, env)
    env["I"] = np.array([0.0])
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    assigns = causalize(residuals, [e.span for e in system.equations], list(system.unknowns),
                        env, {}, system.name)
    computed = {n for n, _ in assigns}
    args = sorted({str(s) for _, e in assigns for s in e.free_symbols} - computed)
    source = generate_function("cell", args, assigns, OUTPUTS)
    fn = load_functions(source)["cell"]
    return fn, args, {k: float(v[0]) for k, v in env.items() if k in system.parameters}, flat


def grid(cell):
    """(It [A*h], T [K], I [A]) over the working range of the cell."""
    c = pr.CELLS[cell]
    It = np.linspace(0.0, 0.95 * c["Q"], 9)
    T = np.array([278.15, 288.15, 298.15, 308.15, 318.15])
    I = np.linspace(c["I_min"], c["I_max"], 11)
    return (a.ravel() for a in np.meshgrid(It, T, I, indexing="ij"))


@pytest.mark.parametrize("cell", CELLS)
def test_compiled_cell_matches_the_reference(library, cell):
    fn, args, params, flat = compile_cell(library, cell)
    assert set(args) >= {"It", "T", "I"}
    It_ah, T, I = grid(cell)
    values = {**params, "It": It_ah * AH, "T": T, "I": I}
    Voc, R, V, dIt, dT, ddelta = (np.broadcast_to(x, It_ah.shape)
                                  for x in fn(*[values[a] for a in args]))
    np.testing.assert_allclose(Voc, pr.ocv(cell, It_ah, T), rtol=1e-12, atol=0)
    np.testing.assert_allclose(R, pr.resistance(cell, It_ah, T), rtol=1e-12, atol=0)
    np.testing.assert_allclose(V, pr.terminal_voltage(cell, It_ah, T, I), rtol=1e-12, atol=0)
    np.testing.assert_allclose(dIt, pr.dIt_dt(I) * AH, rtol=1e-12, atol=0)
    # dT/dt and ddelta/dt vanish at some grid points (I = 0 at T_amb): compare on the scale
    ref_dT = pr.dT_dt(cell, It_ah, T, I)
    np.testing.assert_allclose(dT, ref_dT, rtol=1e-12, atol=1e-12 * np.abs(ref_dT).max())
    ref_dd = pr.ddelta_dt(cell, I)
    np.testing.assert_allclose(ddelta, ref_dd, rtol=1e-12, atol=0)
    assert np.count_nonzero(ddelta) == np.count_nonzero(I)


@pytest.mark.parametrize("cell", CELLS)
def test_cell_parameters_match_the_reference_table(library, cell):
    _, _, params, flat = compile_cell(library, cell)
    c = pr.CELLS[cell]
    assert params["Q"] == pytest.approx(c["Q"] * AH, rel=1e-15)
    assert params["R25"] == pytest.approx(c["R25"], rel=1e-15)
    assert params["B"] == pytest.approx(c["B"] / AH, rel=1e-15)
    assert params["I_max"] == pytest.approx(c["I_max"], rel=1e-14)
    a_cy, b_cy = pr.ageing_constants(c)
    assert params["a_cy"] == pytest.approx(a_cy, rel=1e-14)
    assert params["b_cy"] == pytest.approx(b_cy, rel=1e-14)
    assert evaluate(flat.variables["It"].start, params) == pytest.approx(0.1 * c["Q"] * AH)


def test_generated_source_is_plain_numpy(library):
    fn, args, params, _ = compile_cell(library, "NCA_M35A")
    assert fn.__name__ == "cell"
    # scalar call at the reference point: It = 0, T = Tref, I = 0 -> Voc = V0 + K + A
    values = {**params, "It": 0.0, "T": 298.15, "I": 0.0}
    Voc, R, V, dIt, dT, ddelta = fn(*[values[a] for a in args])
    assert float(Voc) == pytest.approx(3.7111 - 0.03386 + 0.5227, rel=1e-13)
    assert float(R) == pytest.approx(0.040, rel=1e-13)
    assert float(V) == float(Voc)
    assert (float(dIt), float(dT), float(ddelta)) == (0.0, 0.0, 0.0)


def test_scalar_code_divides_for_negative_integer_powers():
    """Scalar code (the kernel's) writes x**-n as a division: no libm pow, which the
    vectorised kernel could only call lane by lane, and no exception at x = 0 where numba's
    x**-n raises; the values are the divisions' to the bit."""
    import numba
    import sympy as sp

    x, y = sp.symbols("x y", real=True)
    source = generate_function("f", ["x", "y"], [("a", 1 / x), ("b", (x + y)**-3),
                                                 ("c", sp.exp(x**-2))], ["a", "b", "c"],
                               scalar=True)
    assert "**(-" not in source.replace(" ", "") and "(1/v0_x)" in source
    f = numba.njit(error_model="numpy")(load_functions(source)["f"])
    for u, v in ((0.7, 1.3), (3.0, -0.25), (0.05, 2.0)):
        w = u + v
        assert f(u, v) == (1.0 / u, 1.0 / (w * w * w), np.exp(1.0 / (u * u)))
    assert f(0.0, 1.0) == (np.inf, 1.0, np.inf)
