"""Helpers for the language tests: elaborate a class of a user's file, its parameter values,
and its equations compiled (SymPy, codegen) as the solver gets them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hessdsl.compile.codegen import generate_function, load_functions
from hessdsl.compile.solve import causalize
from hessdsl.compile.symbolic import to_sympy
from hessdsl.compile.system import build_system
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate_parameters
from hessdsl.model.library import Library, library_roots


def flatten(path: Path, name: str):
    lib = Library(library_roots(path))
    entries = {e.qname[-1]: e for e in lib.entries_of_file(lib.load_file(path))}
    return Elaborator(lib).flatten(entries[name])


def parameters(flat) -> dict[str, float]:
    return {k: float(v[0]) for k, v in evaluate_parameters(flat, {}, 1).items()
            if not isinstance(v, str)}


def compiled(flat, outputs: list[str]):
    """A function of the model's inputs (keywords) returning ``outputs``."""
    system = build_system(flat)
    system.sort()
    env = {k: np.array([v]) for k, v in parameters(flat).items()}
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    assigns = causalize(residuals, [e.span for e in system.equations], list(system.unknowns),
                        env, {}, system.name)
    computed = {n for n, _ in assigns}
    args = sorted({str(s) for _, e in assigns for s in e.free_symbols} - computed)
    fn = load_functions(generate_function("model", args, assigns, outputs))["model"]

    def run(**given):  # outputs as float arrays (a constant output comes back as a number)
        out = fn(*[given.get(a, env.get(a)) for a in args])
        return tuple(np.atleast_1d(np.asarray(x, dtype=float)) for x in out)

    return run


def motor_power(cycle_csv: Path, mass: float, p_max: float, extra_loss=None) -> np.ndarray:
    """P_em of the Model3Glider (paper-study §1-3) per interval of a cycle, written out
    independently of the .hess files; ``extra_loss(t_mid)`` adds to the motor's loss."""
    cyc = np.genfromtxt(cycle_csv, delimiter=",", names=True)
    t, s = cyc["cycSecs"], cyc["cycMps"]
    v, a = (s[1:] + s[:-1]) / 2, np.diff(s) / np.diff(t)
    grade = cyc["cycGrade"][:-1] if "cycGrade" in cyc.dtype.names else 0 * v
    force = (mass * a + 0.5 * 1.2 * 0.23 * 2.22 * v**2 + np.where(v > 0, 0.009 * mass * 9.81, 0)
             + mass * 9.81 * np.sin(np.arctan(grade)))
    tau_w = force * 0.334
    omega = v / 0.334 * 9.0
    tau = np.where(tau_w > 0, tau_w / (9.0 * 0.97), tau_w * 0.97 / 9.0)
    loss = 0.05 * tau**2 + 0.2 * omega + 1e-6 * omega**3 + 300
    if extra_loss is not None:
        loss = loss + extra_loss((t[1:] + t[:-1]) / 2)
    return np.where(v > 0, np.maximum(tau * omega + loss, -p_max), 0)
