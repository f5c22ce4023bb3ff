"""The cell's own equations as one numpy function, and their simulation on a data set.

Nothing of a voltage law is written here. The cell class is elaborated; its equations are
causalized with the parameters, the inputs and the states known (as the study compiler
does: compile/system.py, compile/solve.py); the variables the data measures (e.g. ``V``)
become the *targets*. A state the data gives as a column (e.g. a cycler's charge counter
``It``, a logged temperature ``T``) is taken from the data; every other state a target
needs is integrated by explicit Euler on the data's time steps from its ``start`` value,
with each sample's inputs held to the next sample, as the solver's time loop does. The
targets and the state derivatives go through the project's code generator into one
function, evaluated for many parameter vectors at once (the finite-difference Jacobian of
the least squares is one simulation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hessdsl.compile.codegen import generate_function, load_functions
from hessdsl.compile.solve import causalize, inline, prune
from hessdsl.compile.symbolic import symbol, to_sympy
from hessdsl.compile.system import build_system, der_name
from hessdsl.diagnostics import Diagnostic, HessError, Span, did_you_mean, error
from hessdsl.fit.data import FitData
from hessdsl.model.evaluate import evaluate, evaluate_parameters
from hessdsl.model.flat import FlatModel


@dataclass
class CellLaw:
    """The targets of ``flat`` as a function of the data columns, the integrated states and
    the parameters (``fn(*args)``, numpy broadcasting over parameter vectors)."""

    flat: FlatModel
    targets: tuple[str, ...]  # measured variables (data columns), in output order
    columns: tuple[str, ...]  # data columns the function reads (inputs, given states)
    integrated: tuple[str, ...]  # states integrated by explicit Euler
    held: tuple[str, ...]  # states a target needs, held at their start (data without time)
    parameters: tuple[str, ...]  # parameters the targets depend on
    expressions: dict  # target -> SymPy expression
    derivatives: dict  # integrated state -> SymPy expression of its derivative
    source: str  # generated Python
    _fn: object = field(repr=False, default=None)

    def starts(self, env: dict, states) -> list[np.ndarray]:
        """Start values of ``states`` for the parameter vectors in ``env``."""
        return [np.asarray(evaluate(self.flat.variables[s].start, env), dtype=float)
                for s in states]

    def simulate(self, data: FitData, env: dict) -> np.ndarray:
        """The targets (k, len(targets), n) over the samples of ``data`` for the k parameter
        vectors of ``env`` (each parameter an array of length k)."""
        k = len(np.atleast_1d(env[next(iter(env))]))
        shape = (k, 1) if not self.integrated else (k,)  # over samples too, or one step
        params = [np.asarray(env[p], dtype=float).reshape(shape) for p in self.parameters]
        held = [np.broadcast_to(v, (k,)).reshape(shape) for v in self.starts(env, self.held)]
        n = len(data)
        m = len(self.targets)
        with np.errstate(all="ignore"):
            if not self.integrated:
                cols = [data.columns[c][None, :] for c in self.columns]
                out = self._fn(*cols, *held, *params)
                return np.stack([np.broadcast_to(o, (k, n)) for o in out[:m]], axis=1)
            dt = np.diff(data.time)
            x = [np.broadcast_to(v, (k,)).astype(float) for v in
                 self.starts(env, self.integrated)]
            rows = np.stack([data.columns[c] for c in self.columns], axis=1).tolist()
            y = np.empty((k, m, n))
            for i in range(n):
                out = self._fn(*x, *rows[i], *held, *params)
                for j in range(m):
                    y[:, j, i] = out[j]
                if i < n - 1:
                    x = [xs + dt[i] * d for xs, d in zip(x, out[m:], strict=True)]
        return y


def compile_law(flat: FlatModel, data: list[FitData], cell: str,
                targets: tuple[str, ...] | None = None) -> CellLaw:
    """Causalize ``flat`` (of the class ``cell``, as messages name it) with the data's columns
    known and its measured variables (or the variables ``targets``, computed from the
    columns) as targets; refuse (located) what cannot be simulated from the data."""
    where = flat.span or Span(flat.name)
    system = build_system(flat)
    variables = flat.variables
    named = set().union(*(d.columns for d in data))
    timed = data[0].time is not None
    for d in data[1:]:
        if (d.time is not None) != timed:
            raise error(Span(d.path, d.header_line, 1),
                        f"this file has {'a' if d.time is not None else 'no'} time column, "
                        f"but {data[0].path} has {'one' if timed else 'none'}",
                        "fit time series and points without time in separate runs")
    states = set(system.states)
    given = {c for c in named if c in states or c in system.inputs}
    if targets is None:
        targets = tuple(sorted(c for c in named if c not in given))
    if not targets:
        names = [v for v in variables if not variables[v].is_parameter]
        raise error(Span(data[0].path, data[0].header_line, 1),
                    f"no column measures a variable of '{cell}'",
                    "the data gives only inputs and states; add the measured variable, e.g. "
                    "the terminal voltage, as a column named after it",
                    *(f"'{h}' names nothing of '{cell}': {did_you_mean(h, names)}"
                      for h in data[0].ignored if did_you_mean(h, names)))
    if len({frozenset(d.columns) for d in data}) > 1:
        first = data[0]
        for d in data[1:]:
            if set(d.columns) != set(first.columns):
                raise error(Span(d.path, d.header_line, 1),
                            f"the columns differ from those of {first.path}: "
                            f"{', '.join(sorted(d.columns))} against "
                            f"{', '.join(sorted(first.columns))}",
                            "fit several files at once only when they measure the same "
                            "variables")
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    env = {k: v for k, v in evaluate_parameters(flat, {}, 1).items() if not isinstance(v, str)}
    assignments = causalize(residuals, [e.span for e in system.equations],
                            list(system.unknowns), env, {}, system.name)
    outputs = list(targets)
    integrated: list[str] = []
    held: list[str] = []
    while True:
        needed = prune(assignments, outputs)
        used = set().union(*({str(s) for s in e.free_symbols} for _, e in needed))
        used |= set(outputs) & set(variables)
        new = sorted(s for s in used & states if s not in given and s not in integrated
                     and s not in held)
        if not new:
            break
        for s in new:
            if variables[s].start is None:
                raise error(variables[s].span, f"state '{s}' has no start value, and the "
                                               "data has no column for it",
                            f"give {s}(start = …) in the cell, or a column '{s}' in the data")
            if timed:
                integrated.append(s)
                outputs.append(der_name(s))
            else:
                held.append(s)
    missing_inputs = sorted(used & set(system.inputs) - given)
    if missing_inputs:
        raise HessError([Diagnostic(Span(d.path, d.header_line, 1),
                                    f"no column for the input '{u}' of '{cell}'",
                                    (f"the measured {', '.join(targets)} depend on it: add a "
                                     f"column '{u}' with its unit in brackets",))
                         for u in missing_inputs for d in data[:1]])
    parameters = tuple(sorted(p for p in used if p in variables and variables[p].is_parameter))
    untyped = [p for p in parameters if variables[p].base_type not in ("Real", "Integer")]
    if untyped:
        raise error(where, f"the measured variables of '{cell}' depend on non-numeric parameters "
                           f"{', '.join(untyped)}")
    columns = tuple(sorted(used & given))
    args = [*integrated, *columns, *held, *parameters]
    exprs = [(f"out.{o}", inline(symbol(o), needed, set())) for o in outputs]
    source = generate_function("cell_law", args, exprs, [n for n, _ in exprs])
    fn = load_functions(source)["cell_law"]
    solved = dict(zip(outputs, (e for _, e in exprs), strict=True))
    return CellLaw(flat, targets, columns, tuple(integrated), tuple(held), parameters,
                   {t: solved[t] for t in targets},
                   {s: solved[der_name(s)] for s in integrated}, source, fn)
