"""The generated code the package ships (hessdsl/compile/seed): every study in models/ and
examples/, every objective it declares, loads on an empty cache folder without deriving
anything, and the shipped entries are exactly the ones the generator makes today."""

from __future__ import annotations

from pathlib import Path

import pytest
from seed import SEED, shipped_studies

import hessdsl
from hessdsl.compile import cache, objective_code, study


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
    for path, name in shipped_studies():
        loaded = hessdsl.load(path, study_name=name)
        assert loaded.compiled.cache_hits == len(loaded.compiled.groups), name
        for objective in loaded.compiled.objectives():
            [batch, *_] = loaded.batches(objective)
            assert batch.group.split["objective"] == objective
    assert not list(empty_cache.glob("**/*.json"))  # nothing derived, nothing written
    assert read == {p.relative_to(SEED) for p in SEED.glob("**/*.json")}
