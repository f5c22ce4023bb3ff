"""The kernel with the design loop innermost (hessdsl.compile.kernel_lanes, hessdsl.solve.lanes):
the scalar kernel's totals, states and failures to the bit (its general minimiser, for the
steps whose interior minimum is not inside every limit, called lane by lane), its library
built in a process of its own while a run takes the scalar kernel, and no rewrite where the
step has a loop of its own."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.solve import lanes
from hessdsl.solve.kernel import KernelUse, run_kernel
from hessdsl.solve.pmp import kernel_arrays, objective_kernel

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "models" / "paper_study.hess"
TIGHT = REPO / "tests" / "data" / "interior" / "tight.hess"
OWN = REPO / "tests" / "data" / "lanes" / "own_cell.hess"
RESULTS = ("S", "TOT", "FAIL")


@pytest.fixture
def lanes_on(monkeypatch):
    """The vectorised kernel allowed (tests/conftest.py turns it off elsewhere)."""
    monkeypatch.delenv("HESS_NO_LANES", raising=False)
    if not lanes.usable():
        pytest.skip("the vectorised kernel needs an x86-64-v3 processor")


@pytest.fixture
def spied(monkeypatch):
    """Each Lanes.run of this process: the designs it was given."""
    calls, run = [], lanes.Lanes.run

    def spy(self, arrays, chosen, workers):
        run(self, arrays, chosen, workers)
        calls.append(len(chosen))

    monkeypatch.setattr(lanes.Lanes, "run", spy)
    return calls


def case(path: Path, objective: str = "energy", **load):
    """A study's first batch: its kernel and a function giving fresh kernel arrays."""
    study = hessdsl.load(path, **load)
    [batch, *_] = study.batches(objective)
    group, module = objective_kernel(batch.group, objective)
    drive = study.drive(group, batch.cycle)
    arrays = kernel_arrays(group, module, drive)
    return group, module, lambda: {k: (v.copy() if isinstance(v, np.ndarray) else v)
                                   for k, v in arrays.items()}


def bits(arrays: dict) -> dict:
    return {k: arrays[k].view(np.uint64).copy() for k in RESULTS}


def scalar_bits(module, fresh, n: int, monkeypatch) -> dict:
    monkeypatch.setenv("HESS_NO_LANES", "1")
    arrays = fresh()
    run_kernel(module, arrays, n)
    monkeypatch.delenv("HESS_NO_LANES")
    return bits(arrays)


def test_every_paper_design_gets_the_scalar_kernels_bits(lanes_on, spied, monkeypatch):
    """All 303 designs of the paper study (one-pack designs, whose every step takes the
    general minimiser, and sizings that fail included): every total, state and failure is
    the scalar kernel's to the bit, on one thread and on two."""
    group, module, fresh = case(PAPER)
    theirs = scalar_bits(module, fresh, group.n, monkeypatch)
    assert lanes.lanes_kernel(module, fresh(), build=True) is not None
    for workers in (1, 2):
        arrays = fresh()
        run_kernel(module, arrays, group.n, workers)
        mine = bits(arrays)
        for k in RESULTS:
            np.testing.assert_array_equal(mine[k], theirs[k], err_msg=k)
    assert spied == [group.n, group.n]
    assert not fresh()["EX"].all()  # one-pack designs among them: the general minimiser ran


def test_a_sweep_whose_limits_bind_is_the_scalar_kernels_to_the_bit(lanes_on, spied,
                                                                  monkeypatch):
    """tests/data/interior/tight.hess over 91 values of γ: its current limits bind on many
    steps of every design, whose control the general minimiser sets; the results are the
    scalar kernel's."""
    study = hessdsl.load(TIGHT, gamma=[round(0.05 + 0.01 * i, 12) for i in range(91)])
    [batch] = study.batches()
    group, module = objective_kernel(batch.group, "energy")
    arrays = kernel_arrays(group, module, study.drive(group, batch.cycle))
    fresh = lambda: {k: (v.copy() if isinstance(v, np.ndarray) else v)  # noqa: E731
                     for k, v in arrays.items()}
    theirs = scalar_bits(module, fresh, group.n, monkeypatch)
    assert lanes.lanes_kernel(module, fresh(), build=True) is not None
    mine = fresh()
    run_kernel(module, mine, group.n, 2)
    for k in RESULTS:
        np.testing.assert_array_equal(bits(mine)[k], theirs[k], err_msg=k)
    assert spied == [group.n] == [91]


def test_hexp_rounds_as_libm_does():
    """The vectorised kernel's exp: libm's bits on every range, the special inputs included
    (this processor's libm is glibc's variant with fused multiply-adds where it has FMA)."""
    import math

    import numba

    from hessdsl.compile.lanes_math import hexp

    @numba.njit(error_model="numpy")
    def both(x, a, b):
        for i in range(x.size):
            a[i] = math.exp(x[i])
            b[i] = hexp(x[i])

    rng = np.random.default_rng(12)
    x = np.concatenate([rng.uniform(lo, hi, 40_000) for lo, hi in (
        (-700, 700), (-1, 1), (-1e-12, 1e-12), (-745.2, -708), (512, 709.7))] +
        [[np.inf, -np.inf, np.nan, 710.0, -746.0, 0.0, -0.0, 5e-324, 1e-300]])
    a, b = np.empty_like(x), np.empty_like(x)
    both(x, a, b)
    np.testing.assert_array_equal(a.view(np.uint64), b.view(np.uint64))


def test_a_kernel_with_a_loop_in_its_step_is_not_rewritten(lanes_on, spied):
    """The TCO's Newton iterations: no vectorised kernel, the scalar one runs it."""
    group, module, fresh = case(PAPER, "tco")
    assert lanes.lanes_kernel(module, fresh(), build=True) is None
    arrays = fresh()
    used = run_kernel(module, arrays, 70, active=np.arange(group.n) < 70)
    assert spied == [] and np.isfinite(arrays["TOT"][:70, 0]).any()
    assert (used.kernel, used.designs) == ("scalar", 70)
    assert used.why == "the rewrite does not take this kernel: a loop inside the step"


def test_a_few_designs_or_kept_traces_take_the_scalar_kernel(lanes_on, spied):
    group, module, fresh = case(PAPER)
    arrays = fresh()
    used = run_kernel(module, arrays, group.n, active=np.arange(group.n) < lanes.LANES_MIN - 1)
    assert spied == []
    assert used == KernelUse("scalar", lanes.LANES_MIN - 1, "fewer than 64 designs in a call")


def without_timing(document):
    """A JSON document without what differs between runs of the same results."""
    if isinstance(document, dict):
        return {k: without_timing(v) for k, v in document.items()
                if k not in ("timing_s", "kernels")}
    if isinstance(document, list):
        return [without_timing(v) for v in document]
    return document


def test_a_users_own_structure_builds_its_vectorised_kernel_apart(lanes_on, spied, run_cli,
                                                                  tmp_path, monkeypatch):
    """A study of a cell of the user's own (a structure the package ships no code for), 91
    designs: the first `hess run` takes the scalar kernel and starts the vectorised kernel's
    build in a process of its own; a run after that build solves in the vectorised kernel,
    and both write the same JSON."""
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("HESS_NO_RESULT_CACHE", "1")  # every design solved by both runs
    monkeypatch.setattr(lanes, "_KERNELS", {})
    monkeypatch.setattr(lanes, "_STARTED", set())
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    code, out, err = run_cli("run", OWN, "--json", first)
    assert code == 0, err
    assert spied == []  # not built yet: the scalar kernel
    builds = tmp_path / "cache" / "lanes-build"
    assert builds.is_dir()  # the build started (its lock file is gone once it ends)
    deadline = time.monotonic() + 240
    while list(builds.glob("*.lock")) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not list(builds.iterdir()), "the vectorised kernel's build did not end"
    code, out, err = run_cli("run", OWN, "--json", second)
    assert code == 0, err
    [n] = spied
    assert n >= lanes.LANES_MIN
    assert f"kernel: vectorised ({lanes.level()}) for {n} design runs" in out
    before, after = json.loads(first.read_text()), json.loads(second.read_text())
    building = "its library is being built in a process of its own, for the runs after this one"
    assert before["kernels"] == [{"kernel": "scalar", "design_runs": n, "why": building}]
    assert after["kernels"] == [{"kernel": f"vectorised ({lanes.level()})", "design_runs": n,
                                 "why": None}]
    assert without_timing(before) == without_timing(after)
