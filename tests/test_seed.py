"""The generated code the package ships (hessdsl/compile/seed): every study in models/ and
examples/, every objective it declares, loads on an empty cache folder without deriving
anything, and the shipped entries are exactly the ones the generator makes today."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from seed import REPO, SEED, shipped_studies
from test_native import call

import hessdsl
from hessdsl.compile import cache, objective_code, study
from hessdsl.compile.kernel_source import KERNEL_ARRAYS, kernel_sources
from hessdsl.compile.objective_cache import with_objective
from hessdsl.solve import kernel, lanes, native
from hessdsl.solve.designs import subset
from hessdsl.solve.kernel import Generated
from hessdsl.solve.pmp import kernel_arrays


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """An empty cache folder, and every way of deriving code refused."""
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    monkeypatch.delenv("HESS_NO_SEED", raising=False)
    refused = []

    def refuse(name):
        def derive(*args, **kwargs):
            refused.append(name)
            raise AssertionError(f"{name} derived code the seed should hold: "
                                 "run python tests/seed.py")
        return derive

    monkeypatch.setattr(study, "_generate", refuse("the topology's and vehicle's code"))
    monkeypatch.setattr(study, "wiring_problems", refuse("the wiring's check"))
    monkeypatch.setattr(objective_code, "objective_code", refuse("an objective's functions"))
    return tmp_path


def test_every_shipped_study_loads_every_objective_from_the_seed_and_uses_all_of_it(
        empty_cache, monkeypatch):
    """Each study hits the seed for its code, its wiring and each objective it declares, and
    every shipped entry is read by one of them: none is stale (left by an earlier
    generator: python tests/seed.py writes the folder afresh)."""
    read, load = set(), cache.load

    def reading(k, kind=""):
        if not (empty_cache / kind / f"{k}.json").exists() and (SEED / kind / f"{k}.json").exists():
            read.add(Path(kind, f"{k}.json"))
        return load(k, kind)

    monkeypatch.setattr(cache, "load", reading)
    for path, name, _ in shipped_studies():
        loaded = hessdsl.load(path, study_name=name)
        assert loaded.compiled.cache_hits == len(loaded.compiled.groups), name
        for objective in loaded.compiled.objectives():
            [batch, *_] = loaded.batches(objective)
            assert batch.group.split["objective"] == objective
    assert not list(empty_cache.glob("**/*.json"))  # nothing derived, nothing written
    assert read == {p.relative_to(SEED) for p in SEED.glob("**/*.json")
                    if p.parent.name != "native"}  # (the libraries' records: below)


def run(function, arrays: dict) -> np.ndarray:
    return call(function, arrays)["TOT"]


def first_design(loaded, batch, objective=None):
    """The batch's first design with ``objective`` (None: the study's), its drive and its
    kernel (a ``Generated`` of its own: no library loaded for it in this process)."""
    objective = objective or loaded.compiled.objective
    one = with_objective(subset(batch.group, [0]), objective)
    module = Generated(kernel_sources(one.split, one.contract, objective))
    return one, loaded.drive(one, batch.cycle), module


def test_a_new_machine_runs_the_shipped_kernels_from_the_seeds_libraries(empty_cache,
                                                                        monkeypatch):
    """Every batch of every shipped study runs its own objective (every objective it declares,
    for the studies in models/) with the libraries the package ships (built for any
    processor: nothing is compiled here), and every shipped library is used by one of
    them."""
    monkeypatch.setattr(native, "build", lambda *a: pytest.fail("built a library here"))
    monkeypatch.setattr(kernel, "_GENERATED", {})  # the vehicles' loops loaded afresh too
    monkeypatch.setattr(lanes, "_KERNELS", {})  # the vectorised kernels' libraries too
    monkeypatch.setattr(lanes, "_build_apart", lambda *a: pytest.fail("started a build"))
    monkeypatch.delenv("HESS_NO_LANES", raising=False)
    other_levels = set()  # the vectorised kernels' libraries for the other processor levels
    for path, name, which in shipped_studies():
        loaded = hessdsl.load(path, study_name=name)
        objectives = list(loaded.compiled.objectives().values()) if which == "every" else \
            [loaded.compiled.objective]
        for objective, batch in ((o, b) for o in objectives for b in loaded.batches(o)):
            one, drive, module = first_design(loaded, batch, objective)
            arrays = kernel_arrays(one, module, drive)
            kinds = native.argument_kinds([bool(arrays[k]) if k == "KEEP" else arrays[k]
                                           for k in KERNEL_ARRAYS])
            if module.kernel._function(kinds) is not None:  # else numba runs it (recorded)
                assert np.isfinite(run(module.kernel, arrays)).any(), name
            try:
                rewritten = lanes.lanes_source(module.sources, lanes.sizes(arrays))[0]
            except lanes.Refused:
                continue
            for level, _ in lanes.LEVELS:  # the package has the library for each level
                stem = lanes._library((*module.sources, rewritten), level)._stem(
                    lanes.KINDS, native.portable(level))
                shipped = SEED / "native" / f"{stem}.json"
                assert shipped.exists(), f"{name}: no vectorised kernel for {level} in the " \
                    "seed (compile/kernel_lanes or lanes_math changed?): run python tests/seed.py"
                record = json.loads(shipped.read_text())
                if level != lanes.level() or not lanes.usable():
                    other_levels.add(record["library"])
            if lanes.usable():
                vectorised = lanes.lanes_kernel(module, arrays)
                vectorised.run(arrays, np.arange(1), 1)  # the shipped library ran
                assert vectorised.native._loaded and all(vectorised.native._loaded.values())
                assert np.isfinite(arrays["TOT"][0]).any(), name
    records = [json.loads(p.read_text(encoding="utf-8"))
               for p in (empty_cache / "kernels" / "native").glob("*.json")]
    assert records and all(r.get("seeded") for r in records)
    assert {r["seeded"] for r in records if r["symbol"]} | other_levels == \
        {p.name for p in (SEED / "native").glob("*.so")}


def test_the_shipped_paper_kernel_gives_numbas_numbers_to_the_bit(tmp_path, monkeypatch):
    """Built for any processor, the paper study's library computes what numba compiles
    for this one."""
    loaded = hessdsl.load(REPO / "models" / "paper_study.hess")
    [batch] = loaded.batches()
    group = subset(batch.group, np.arange(0, batch.group.n, 10))  # each pair over γ 0 to 1
    drive = loaded.drive(group, batch.cycle)
    module = Generated(kernel_sources(group.split, group.contract, loaded.compiled.objective))
    theirs = run(module.compiled().kernel, kernel_arrays(group, module, drive))
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))  # no library: the seed's is copied
    monkeypatch.delenv("HESS_NO_SEED", raising=False)
    monkeypatch.setattr(native, "build", lambda *a: pytest.fail("built a library here"))
    mine = run(module.kernel, kernel_arrays(group, module, drive))
    [record] = [json.loads(p.read_text()) for p in (tmp_path / "kernels" / "native").glob("*.json")]
    assert record["seeded"] and all(module.kernel._loaded.values())
    np.testing.assert_array_equal(mine, theirs)
