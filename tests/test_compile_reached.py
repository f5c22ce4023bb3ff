"""The composed check of each limit's inverse (compile/reached) against the forward one it
replaces: on every shipped wiring, for bounds on the solution branch and beyond it (a
current past the maximum-power point, a voltage below half the OCV), the variable where the
inverse reaches the bound is what the forward solution computes at that control."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import hessdsl
from hessdsl.compile.reached import calls, reached_value, unsafe_names
from hessdsl.compile.symbolic import symbol
from hessdsl.model.evaluate import evaluate
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import limit_arrays

ROOT = Path(__file__).resolve().parents[1]
STUDIES = [(ROOT / "models" / "paper_study.hess", None)] + [
    (ROOT / "examples" / "topologies.hess", name) for name in ("Semi", "Mirror", "Active", "Three")]


@pytest.fixture(scope="module", params=STUDIES, ids=lambda s: s[1] or s[0].stem)
def group(request):
    path, name = request.param
    return hessdsl.load(path, study_name=name).batches()[0].group


def _env(group, scale: float):
    """Every known of the first design at its start states, the demand ``scale`` times 20 kW,
    with ``pre``'s outputs."""
    env = {k: np.float64(np.ravel(v)[0]) for k, v in group.params.items()
           if np.asarray(v).dtype.kind in "fiub"}
    for s in group.split["states"]:
        env[s] = np.float64(evaluate(group.flat.variables[s].start, env))
    env[group.contract.demand], env["dt"] = np.float64(20e3 * scale), np.float64(1.0)
    fn, args, outs = group.functions, group.split["args"], group.split["outputs"]
    with np.errstate(all="ignore"):  # a store a design does not have divides by zero
        env.update(zip(outs["pre"], fn["pre"](*[env[a] for a in args["pre"]]), strict=True))
    for c in group.contract.controls[:-1]:  # the outer control of two, held at 0
        env[c] = np.float64(0.0)
    return env


def test_every_limit_with_a_quadratic_is_composed(group):
    """The cells' currents and voltages go through the root of the power equation: each of
    their limits (and the SoC's) gets its composed check, with no root left in it."""
    outs = group.split["outputs"]
    composed = outs.get("reached", []) + outs.get("reached_outer", [])
    assert len(composed) == len(group.split["constraints"]) > 0
    source = group.split["source"]
    body = source[source.index("def reached("):].split("\n\n")[0]
    assert "sqrt" not in body and "exp" not in body


def _call(group, name: str, env: dict) -> dict:
    args, outs = group.split["args"][name], group.split["outputs"][name]
    return dict(zip(outs, group.functions[name](*[env[a] for a in args]), strict=True))


@pytest.mark.parametrize("design", ["first", "middle", "last"])
@pytest.mark.parametrize("scale", [-3.0, -0.5, 0.0, 0.7, 4.0])
def test_reached_equals_the_forward_check(group, design, scale):
    group = subset(group, np.array([{"first": 0, "middle": group.n // 2}.get(design, group.n - 1)]))
    outs = group.split["outputs"]
    env = _env(group, scale)
    constraints = group.split["constraints"]
    limits = limit_arrays(group, group.params, constraints, 1)[:, :, 0]
    compared = beyond = 0
    for suffix in ("", "_outer"):
        if "reached" + suffix not in outs:
            continue
        own = [i for i, c in enumerate(constraints) if bool(c["outer"]) == bool(suffix)]
        for b in np.linspace(-3.0, 4.0, 29):
            # from far below the lower limit to far beyond the upper one (off the branch)
            e = dict(env)
            for i in own:
                lo, hi = limits[i]
                e[constraints[i]["bound"]] = lo + b * (hi - lo)
            with np.errstate(all="ignore"):
                controls = _call(group, "bounds" + suffix, e)
                for i in own:
                    e[constraints[i]["control"]] = controls[constraints[i]["control"]]
                forward = _call(group, "values" + suffix, e)
                reached = _call(group, "reached" + suffix, e)
            for i in own:
                if not np.isfinite(controls[constraints[i]["control"]]):
                    continue
                want, got = float(forward[f"value#{i}"]), float(reached[f"reached#{i}"])
                # a store a design does not have (no strings): neither has a value
                assert got == pytest.approx(want, rel=1e-7, abs=1e-7 * (1 + abs(want)),
                                            nan_ok=True), \
                    (constraints[i]["variable"], e[constraints[i]["bound"]])
                compared += np.isfinite(want)
                beyond += abs(want - e[constraints[i]["bound"]]) > 1e-6 * (1 + abs(want))
    assert compared > 0 and beyond > 0  # bounds the branch reaches, and bounds it does not


def test_a_root_the_forward_solution_chose_is_not_skipped():
    """Composed through a block with two solutions, the check keeps its meaning: a current
    past the maximum-power point (Voc/2R) maps back to the other root, Voc/R - I."""
    power, current, ocv, r, b = (symbol(n) for n in ("P", "I", "Voc", "R", "bound_0"))
    root = (ocv - sp.sqrt(ocv**2 - 4 * r * power)) / (2 * r)  # forward: I from P, one of two
    post = [("I", root), ("V", ocv - r * current)]
    inverse = [("I", b), ("V", ocv - r * b), ("P", b * (ocv - r * b))]
    reached = reached_value(current, post, set(), inverse, unsafe_names(post, {"I", "V"}),
                            root)
    assert reached is not None and calls(reached) == 0
    f = sp.lambdify([b, ocv, r], reached)
    assert f(1.0, 4.0, 0.5) == pytest.approx(1.0)  # on the branch: the bound itself
    assert f(6.0, 4.0, 0.5) == pytest.approx(4.0 / 0.5 - 6.0)  # beyond it: the other root


def test_no_composition_where_it_saves_nothing():
    """A limit whose forward value costs no call (a linear wiring) keeps the forward check."""
    power, current, b = (symbol(n) for n in ("P", "I", "bound_0"))
    post = [("I", power / 400)]
    assert reached_value(current, post, set(), [("I", b), ("P", 400 * b)], set(),
                         power / 400) is None
