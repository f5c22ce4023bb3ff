"""The one Study API: Study.run by method and with overrides, its variants (with_overrides,
lossless, read from the converters' equations), and reasons that cite the model as
Diagnostics (Point.why)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.compile.contract import CONVERTER
from hessdsl.compile.lossless import lossless_values
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.library import Library, library_roots
from hessdsl.resources import stdlib_root
from hessdsl.solve.dp import solve_dp
from hessdsl.solve.pmp import design_constraint_failures
from hessdsl.solve.sustaining import solve_group

HERE = Path(__file__).parent
SHORT = HERE / "data" / "short_study.hess"


def _flat(path: Path, qname: str):
    lib = Library(library_roots(str(path), []))
    return Elaborator(lib).flatten(lib.find(tuple(qname.split("."))), check_values=False)


def _converters(flat) -> list[str]:
    return [p for p, bases in flat.component_bases.items() if CONVERTER in bases]


@pytest.fixture(scope="module")
def short():
    return hessdsl.load(SHORT, gamma=[0.25, 0.5])


def test_every_converter_of_a_topology_is_lossless_at_its_efficiency_bound():
    flat = _flat(SHORT, "HESS.Topologies.FullyActiveHESS")
    converters = _converters(flat)
    assert len(converters) == 2
    # P_bat = P_bus/eta or P_bus*eta: the loss P_bat - P_bus vanishes at eta = 1 (its max)
    assert lossless_values(flat, converters) == {f"{c}.eta": 1.0 for c in converters}


def test_with_overrides_keeps_what_the_study_was_loaded_with(short):
    variant = short.with_overrides({"hess.dcdc.eta": [0.9]})
    assert variant.gamma_grid == short.gamma_grid == [0.25, 0.5]
    assert all(np.all(np.asarray(g.params["hess.dcdc.eta"]) == 0.9)
               for g in variant.compiled.groups)
    lossless = short.lossless()
    assert all(np.all(np.asarray(g.params["hess.dcdc.eta"]) == 1.0)
               for g in lossless.compiled.groups)
    ran = short.run(overrides={"hess.dcdc.eta": [0.9]})
    assert [p.metrics["J_E_kWh"] for p in ran.points] == \
        [p.metrics["J_E_kWh"] for p in variant.run().points]


def test_run_by_dp_is_the_dynamic_programme(short):
    dp = short.run(method="dp")
    direct = solve_dp(short)
    assert dp.method == "dp" and len(dp.points) == short.total_points
    for p, q in zip(dp.points, direct.points, strict=True):
        assert (p.feasible, p.reason) == (q.feasible, q.reason)
        assert p.metrics["J"] == q.metrics["J"] or not p.feasible
    with pytest.raises(ValueError, match="unknown method 'lp'"):
        short.run(method="lp")


def test_run_by_dp_refuses_what_only_pmp_has(short, run_cli):
    with pytest.raises(ValueError, match="no chunk"):
        short.run(method="dp", chunk=4)
    short.minimiser = "numeric"
    try:
        with pytest.raises(ValueError, match="minimiser 'numeric' is PMP's"):
            short.run(method="dp")
    finally:
        short.minimiser = "auto"
    code, _, err = run_cli("run", SHORT, "--method", "dp", "--minimiser", "numeric")
    assert code == 1 and "--method dp has none" in err and "Traceback" not in err, err


def test_a_reason_that_cites_the_model_is_a_diagnostic():
    bad = [p for p in hessdsl.load(SHORT).run().points if p.why is not None]
    assert bad, "the short study has designs below the power constraint (at gamma = 0)"
    line = next(n for n, text in enumerate(
        (stdlib_root() / "HESS" / "Topologies" / "SemiActiveHESS.hess").read_text().splitlines(),
        start=1) if "P_avail(min" in text)
    for p in bad:
        assert not p.feasible and p.why.span.line == line
        assert p.reason == f"{p.why.message} ({p.why.span})"  # the contract's text unchanged
        assert pickle.loads(pickle.dumps(p.reason)).diagnostic == p.why  # to executors


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_the_traces_of_one_point_are_those_a_traced_run_kept(short, objective):
    """Study.traces solves one design again (the TUI's selected one): the same bits as the
    traces of a run that kept every design's, co-states shot again included."""
    traced = short.run(objective=objective, keep_traces=True)
    assert len(traced.points) >= 4
    for p in traced.points:
        kept, again = traced.trace(p), short.traces(p, objective)
        assert kept.keys() == again.keys()
        for name, values in kept.items():
            assert np.array_equal(values, again[name], equal_nan=True), (p.pair, p.gamma, name)


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_a_sizing_that_fails_its_design_constraints_is_not_run(objective):
    """A design whose sizing fails (the power constraint at small γ) reports no totals, so
    its cycle is not run: the other designs' totals are the bits of a run that ran every
    design (one that keeps traces), and the failing ones have the same reasons."""
    study = hessdsl.load(SHORT)
    batch = study.batches()[0]
    group, drive = batch.group, study.drive(batch.group, batch.cycle)
    failing = np.array([r is not None for r in design_constraint_failures(group)])
    assert failing.any() and not failing.all()
    skipped, _ = solve_group(group, drive, objective, keep_traces=False)
    every, _ = solve_group(group, drive, objective, keep_traces=True)
    assert skipped.reasons == every.reasons
    assert np.array_equal(skipped.feasible, every.feasible)
    run_by_kernel = [k for k in skipped.totals if np.isnan(skipped.totals[k][failing]).all()]
    assert "J_energy" in run_by_kernel
    for k, v in skipped.totals.items():
        assert np.array_equal(v[~failing], every.totals[k][~failing]), k
        assert np.isfinite(every.totals[k][failing]).all(), k
