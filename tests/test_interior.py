"""The interior minimiser (compile/kernel_parts.interior_minimiser): where the rate is convex
and its least value over the whole domain meets every limit, the kernel takes that control
without the admissible interval. It must choose what the general minimiser (every
stationary point, the interval's ends and the kink) chooses, on steps where the limits do
not bind and where they do."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.compile.kernel_source import kernel_sources
from hessdsl.solve.designs import subset
from hessdsl.solve.kernel import load_kernel, run_kernel
from hessdsl.solve.pmp import kernel_arrays

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "models" / "paper_study.hess"
TIGHT = REPO / "tests" / "data" / "interior" / "tight.hess"


@pytest.fixture(scope="module")
def paper():
    return hessdsl.load(PAPER)


@pytest.fixture(scope="module")
def tight():
    return hessdsl.load(TIGHT)


def _runs(study, objective: str, every: int, keep: bool, lam: float | None = None):
    """The first batch (every ``every``-th design) solved by the kernel with the interior
    minimiser and by the one without (``lam``: every co-state): their outputs, and the two
    sources."""
    [batch, *_] = study.batches(objective)
    group = subset(batch.group, np.arange(0, batch.group.n, every))
    drive = study.drive(group, batch.cycle)
    with_interior = kernel_sources(group.split, group.contract, group.objectives[objective])
    general = kernel_sources(group.split, group.contract, group.objectives[objective],
                             interior=False)
    outs = []
    for sources in (with_interior, general):
        module = load_kernel(*sources)
        arrays = kernel_arrays(group, module, drive, keep_traces=keep)
        if lam is not None:
            arrays["LAM"][:] = lam
        run_kernel(module, arrays, group.n, 1)
        outs.append({a: arrays[a] for a in ("TOT", "S", "FAIL", "TR")})
    return outs, with_interior[-1], general[-1]


def _same(mine: dict, theirs: dict) -> None:
    """The same totals, states and failures, to the bit: the interior minimiser chooses the
    control the general one chooses, computed the same way."""
    for a in ("FAIL", "TOT", "S"):
        np.testing.assert_array_equal(mine[a], theirs[a], err_msg=a)


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_the_paper_study_chooses_what_the_general_minimiser_chooses(paper, objective):
    (mine, theirs), source, general = _runs(paper, objective, 10, keep=False)
    assert f"convex_{objective}(" in source and f"convex_{objective}(" not in general
    assert np.isfinite(mine["TOT"]).all()
    _same(mine, theirs)


@pytest.mark.parametrize("lam", [-20.0, 14.2, 60.0])
def test_with_a_co_state_it_chooses_what_the_general_minimiser_chooses(paper, lam):
    """energy_cs with a co-state on the hp pack's current, as its shooting sets one (about
    14 V at the paper's optima; a negative one makes the rate's convexity unprovable, and
    every step takes the general minimiser)."""
    (mine, theirs), *_ = _runs(paper, "energy_cs", 10, keep=False, lam=lam)
    _same(mine, theirs)


def test_the_traces_keep_the_interval_and_the_control(paper):
    """With traces the interval is still computed (P_dc_min, P_dc_max), and the control is
    the one the sweep without traces takes: a focus design's totals are the sweep's."""
    (mine, theirs), *_ = _runs(paper, "energy", 25, keep=True)
    _same(mine, theirs)
    np.testing.assert_array_equal(mine["TR"][1:3], theirs["TR"][1:3])  # P_dc_min, P_dc_max
    control, lo, hi = mine["TR"][0], mine["TR"][1], mine["TR"][2]
    scale = 1e-9 * (1 + np.abs(control))
    assert np.all(control >= lo - scale) and np.all(control <= hi + scale)
    (sweep, _), *_ = _runs(paper, "energy", 25, keep=False)
    np.testing.assert_array_equal(sweep["TOT"], mine["TOT"])


def test_where_the_limits_bind_the_general_minimiser_takes_over(tight):
    """tests/data/interior/tight.hess: the packs' currents limited so that many steps' least
    energy split lies beyond a limit; the interval's end is then the control, as before."""
    (mine, theirs), *_ = _runs(tight, "energy", 1, keep=True)
    _same(mine, theirs)
    control, lo, hi = mine["TR"][0], mine["TR"][1], mine["TR"][2]
    at_end = (control == lo) | (control == hi)
    inside = (control > lo) & (control < hi)
    assert at_end.mean() > 0.1 and inside.mean() > 0.5, (at_end.mean(), inside.mean())


def test_the_user_study_checks_and_runs(run_cli):
    code, out, err = run_cli("check", str(TIGHT))
    assert code == 0, err
    code, out, err = run_cli("run", str(TIGHT))
    assert code == 0 and "NCA_M35A + LFP_ANR26650M1B" in out, err


def test_limits_are_the_values_at_one_control(paper):
    """``limits`` (every limited variable at one control, common subexpressions once) gives
    what ``values`` gives with every limit's copy of the control at that control, on knowns
    drawn at random."""
    [batch, *_] = paper.batches("energy")
    split, functions = batch.group.split, batch.group.functions
    rng = np.random.default_rng(7)
    knowns = {a: rng.uniform(0.5, 2.0, 500) for f in ("limits", "values")
              for a in split["args"][f]}
    control = batch.group.contract.controls[0]
    knowns[control] = rng.uniform(-3.0, 3.0, 500)
    for c in split["constraints"]:
        knowns[c["control"]] = knowns[control]
    with np.errstate(invalid="ignore"):  # a root of a negative power: beyond the domain
        mine = functions["limits"](*(knowns[a] for a in split["args"]["limits"]))
        theirs = functions["values"](*(knowns[a] for a in split["args"]["values"]))
    assert len(mine) == len(theirs) == len(split["constraints"])
    for m, t in zip(mine, theirs, strict=True):
        finite = np.isfinite(t)
        assert finite.mean() > 0.3
        np.testing.assert_array_equal(np.isfinite(m), finite)
        np.testing.assert_allclose(m[finite], t[finite], rtol=1e-12, atol=1e-12)
