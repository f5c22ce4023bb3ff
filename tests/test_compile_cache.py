"""The on-disk cache of generated code: a hit skips SymPy (measured in fresh processes), and
editing a model file changes the key (a miss)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hessdsl.compile import cache

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "tests" / "data" / "short_study.hess"

LOAD = """
import json, sys, time
t0 = time.perf_counter()
import hessdsl
hessdsl.load('tests/data/short_study.hess')
print(json.dumps({'seconds': time.perf_counter() - t0, 'sympy': 'sympy' in sys.modules}))
"""

# Compile with the SymPy stage replaced by a tripwire: a hit never reaches it, a miss does.
PROBE = """
import json, sys
from hessdsl.compile import study as cs
def tripwire(*args, **kwargs):
    raise SystemExit('MISS')
cs._generate = tripwire
compiled = cs.compile_study(sys.argv[1])
print(json.dumps({'hits': compiled.cache_hits, 'sympy': 'sympy' in sys.modules}))
"""


def run(code: str, cwd: Path, cache_dir: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HESS_CACHE_DIR=str(cache_dir))
    env.pop("HESS_NO_CACHE", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def two_loads(tmp_path_factory):
    """Load the short study twice in fresh processes sharing one empty cache folder."""
    tmp = tmp_path_factory.mktemp("cache_test")
    # a private copy of the study at the same relative path, so editing it is safe
    work = tmp / "work"
    (work / "tests" / "data").mkdir(parents=True)
    shutil.copy(STUDY, work / "tests" / "data" / "short_study.hess")
    cache_dir = tmp / "cache"

    def load() -> dict:
        proc = run(LOAD, work, cache_dir)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.strip().splitlines()[-1])

    cold = load()
    entries = sorted(p.name for p in cache_dir.glob("*.json"))
    warm = load()
    print(f"\nhessdsl.load(short_study): cold {cold['seconds']:.2f} s, "
          f"cached {warm['seconds']:.2f} s")
    return {"work": work, "cache": cache_dir, "cold": cold, "warm": warm, "entries": entries}


def test_a_cache_hit_is_faster_and_never_reaches_sympy(two_loads):
    work, cache_dir = two_loads["work"], two_loads["cache"]
    cold, warm = two_loads["cold"], two_loads["warm"]
    assert cold["sympy"] is True  # the first load compiled
    assert len(two_loads["entries"]) == 2  # one entry per cell pair (NMC, LTO)
    assert warm["seconds"] < cold["seconds"]
    assert sorted(p.name for p in cache_dir.glob("*.json")) == two_loads["entries"]

    # the same file again: both groups hit, the SymPy stage is never reached
    probe = run(PROBE, work, cache_dir, "tests/data/short_study.hess")
    assert probe.returncode == 0, probe.stderr
    assert json.loads(probe.stdout)["hits"] == 2

    # edit the model file (a comment is enough: the key hashes the source text) -> a miss
    path = work / "tests" / "data" / "short_study.hess"
    original = path.read_text(encoding="utf-8")
    path.write_text(original + "// edited\n", encoding="utf-8")
    try:
        probe = run(PROBE, work, cache_dir, "tests/data/short_study.hess")
        assert probe.returncode == 1 and probe.stderr.strip() == "MISS", probe.stderr
    finally:
        path.write_text(original, encoding="utf-8")


def test_a_cache_hit_does_not_import_sympy(two_loads):
    assert two_loads["warm"]["sympy"] is False


def test_cache_key_and_store(tmp_path, monkeypatch):
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    k1, k2 = cache.key("model text A", "labels"), cache.key("model text B", "labels")
    assert k1 != k2 and len(k1) == 40 and k1 == cache.key("model text A", "labels")
    assert cache.load(k1) is None
    cache.store(k1, {"source": "def f():\n    return 1\n"})
    assert cache.load(k1) == {"source": "def f():\n    return 1\n"}
    assert cache.load(k2) is None
    assert not list((tmp_path / "c").glob("*.tmp"))  # written atomically
    monkeypatch.setenv("HESS_NO_CACHE", "1")
    assert cache.load(k1) is None


def test_a_corrupt_cache_entry_is_a_miss(tmp_path, monkeypatch):
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    k = cache.key("x")
    (tmp_path / f"{k}.json").write_text("{not json", encoding="utf-8")
    assert cache.load(k) is None


def test_the_key_follows_the_generator_this_process_runs(tmp_path, monkeypatch):
    """An edit to the generator's files while a process runs (a TUI, a language server, a
    test session) leaves that process's key alone (it describes the code it loaded), and the
    process writes no entry from then on: the modules it imports only on a miss would run the
    edited code under the old key."""
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    edited = tmp_path / "compiler"
    shutil.copytree(Path(cache.__file__).parent, edited)
    before = cache.key("model")
    cache._compiler_digest.cache_clear()
    monkeypatch.setattr(cache, "_FOLDER", edited)
    (edited / "power_split.py").write_text("# edited\n", encoding="utf-8")
    assert cache.key("model") == before
    cache.store(before, {"source": "stale"})
    assert cache.load(before) is None and not (tmp_path / "c").exists()
    (edited / "power_split.py").write_bytes(cache._LOADED["power_split.py"])  # edit undone
    cache.store(before, {"source": "fresh"})
    assert cache.load(before) == {"source": "fresh"}
