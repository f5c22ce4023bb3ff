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
