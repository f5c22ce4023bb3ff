"""The on-disk cache of generated code, keyed by structure: a hit skips SymPy (measured in
fresh processes); a value edit (a comment, a cell's resistance) is a hit that runs with the new
value and without SymPy or numba (its native libraries); a structural edit of one cell
recompiles its pair only."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hessdsl.compile import cache
from hessdsl.resources import stdlib_root

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "tests" / "data" / "short_study.hess"

LOAD = """
import json, sys, time
t0 = time.perf_counter()
import hessdsl
hessdsl.load('short_study.hess')
print(json.dumps({'seconds': time.perf_counter() - t0, 'sympy': 'sympy' in sys.modules}))
"""

# Compile, counting the combinations that reach the SymPy stage (misses).
PROBE = """
import json, sys
from hessdsl.compile import study as cs
generate, misses = cs._generate, []
def counted(flat, *args, **kwargs):
    misses.append(flat.name)
    return generate(flat, *args, **kwargs)
cs._generate = counted
compiled = cs.compile_study(sys.argv[1])
print(json.dumps({'hits': compiled.cache_hits, 'misses': len(misses),
                  'sympy': 'sympy' in sys.modules,
                  'R25': [float(g.params['hess.hp.cell.R25'][0]) for g in compiled.groups]}))
"""

# The whole `hess run`, in the process a user starts, then which of the modules a run that
# finds its code needs none of it imported (SymPy, numba and scipy compile; numpy.ma is
# 11 ms that np.unique imports; dynamic programming's modules are 14 ms).
RUN = """
import json, sys
from hessdsl.cli import main
code = main(['run', 'short_study.hess', '--quiet', '--json', 'out.json'])
print(json.dumps({'code': code, 'imported': sorted(
    m for m in ('sympy', 'numba', 'scipy', 'numpy.ma', 'hessdsl.solve.dp')
    if m in sys.modules)}))
"""

# Another objective than the loaded one, run: which objectives' functions the cache holds
# before and after, and its totals.
OTHER_OBJECTIVE = """
import json, sys
from pathlib import Path
import hessdsl
folder = Path(sys.argv[1]) / 'objectives'
def entries():
    return sorted(p.name for p in folder.glob('*.json'))
study = hessdsl.load('short_study.hess')
loaded, sympy = entries(), 'sympy' in sys.modules
tco = study.run(objective='tco')
print(json.dumps({'loaded': loaded, 'sympy_at_load': sympy, 'after': entries(),
                  'sympy': 'sympy' in sys.modules,
                  'J': [repr(p.metrics['J']) for p in tco.points]}))
"""


def run(code: str, cwd: Path, cache_dir: Path, *args: str) -> subprocess.CompletedProcess:
    # the entries the package ships are off: these tests watch the cache folder's own misses
    env = dict(os.environ, HESS_CACHE_DIR=str(cache_dir), HESS_NO_SEED="1")
    env.pop("HESS_NO_CACHE", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def probe(work: Path, cache_dir: Path) -> dict:
    proc = run(PROBE, work, cache_dir, "short_study.hess")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def kernel_files(cache_dir: Path) -> dict[str, int]:
    """Every kernel module and numba cache file, with its modification time."""
    return {str(p.relative_to(cache_dir)): p.stat().st_mtime_ns
            for p in (cache_dir / "kernels").rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def two_loads(tmp_path_factory):
    """Load the short study twice in fresh processes sharing one empty cache folder, on a
    private copy of the study and of the library (found first, next to the study)."""
    tmp = tmp_path_factory.mktemp("cache_test")
    work = tmp / "work"
    work.mkdir()
    shutil.copy(STUDY, work / "short_study.hess")
    shutil.copytree(stdlib_root() / "HESS", work / "HESS")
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


def edited(path: Path, old: str, new: str):
    """Replace ``old`` by ``new`` in ``path`` (once, and it must be there)."""
    text = path.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new), encoding="utf-8")
    return text


def test_a_cache_hit_is_faster_and_never_reaches_sympy(two_loads):
    work, cache_dir = two_loads["work"], two_loads["cache"]
    cold, warm = two_loads["cold"], two_loads["warm"]
    assert cold["sympy"] is True  # the first load compiled
    # NMC_VTC4 and LTO32140 are one model (GenericCell) with other values: one entry
    assert len(two_loads["entries"]) == 1
    assert warm["seconds"] < cold["seconds"]
    assert sorted(p.name for p in cache_dir.glob("*.json")) == two_loads["entries"]
    assert probe(work, cache_dir) == {"hits": 2, "misses": 0, "sympy": False,
                                      "R25": [0.020, 0.0015]}


def test_a_cache_hit_does_not_import_sympy(two_loads):
    assert two_loads["warm"]["sympy"] is False


def test_a_value_edit_runs_without_compiling_or_importing_a_compiler(two_loads):
    """A comment and a cell's resistance edited: the same code, the new value."""
    work, cache_dir = two_loads["work"], two_loads["cache"]
    cell = work / "HESS" / "Cells" / "NMC_VTC4.hess"
    proc = run(RUN, work, cache_dir)
    assert proc.returncode == 0, proc.stderr
    before = json.loads((work / "out.json").read_text(encoding="utf-8"))
    kernels = kernel_files(cache_dir)
    original = edited(cell, "R25 = 0.020 [Ohm],", "R25 = 0.9*0.020 [Ohm], // less resistive")
    try:
        assert probe(work, cache_dir) == {"hits": 2, "misses": 0, "sympy": False,
                                          "R25": [0.9 * 0.020, 0.0015]}
        proc = run(RUN, work, cache_dir)
        assert proc.returncode == 0, proc.stderr
        # the kernel and the vehicle's loop run as the libraries the first run built
        assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"code": 0, "imported": []}
        assert kernel_files(cache_dir) == kernels  # nothing written, nothing recompiled
        after = json.loads((work / "out.json").read_text(encoding="utf-8"))
    finally:
        cell.write_text(original, encoding="utf-8")
    def optimum(results, cell):
        return [p for p in results["pairs"] if p["hp"] == cell][0]["optimum"]["J_E_kWh"]

    nmc, lto = optimum(before, "NMC_VTC4"), optimum(before, "LTO32140")
    nmc_after, lto_after = optimum(after, "NMC_VTC4"), optimum(after, "LTO32140")
    assert nmc_after < nmc  # less loss in the hp cells
    assert lto_after == lto  # the other pair untouched


def test_an_objective_is_derived_when_first_run_and_then_cached(two_loads):
    """The study minimises energy: its load derived energy's functions alone; running tco
    derives tco's (SymPy) into one more entry, and a later process runs it from the cache
    without SymPy, to the same totals."""
    work, cache_dir = two_loads["work"], two_loads["cache"]
    first = run(OTHER_OBJECTIVE, work, cache_dir, str(cache_dir))
    assert first.returncode == 0, first.stderr
    first = json.loads(first.stdout.strip().splitlines()[-1])
    again = run(OTHER_OBJECTIVE, work, cache_dir, str(cache_dir))
    assert again.returncode == 0, again.stderr
    again = json.loads(again.stdout.strip().splitlines()[-1])
    assert len(first["loaded"]) == 1 and not first["sympy_at_load"]
    assert len(first["after"]) == 2 and first["sympy"]
    assert again["loaded"] == again["after"] == first["after"] and not again["sympy"]
    assert again["J"] == first["J"] and len(first["J"]) == 10


# A run that says which generated functions numba compiled (a function served from numba's
# cache is not compiled) and each pair's hottest hp cell at its optimum.
COMPILED = """
import json, sys
from numba.core import event
compiled = []
class Recorder(event.Listener):
    def on_start(self, ev):
        compiled.append(ev.data['dispatcher'].py_func.__name__)
    def on_end(self, ev):
        pass
event.register('numba:compile', Recorder())
import hessdsl
results = hessdsl.load('short_study.hess').run()
print(json.dumps({'compiled': sorted(set(compiled)), 'T_peak': [
    results.optimum(pair).metrics['T_peak_hp_K'] for pair in results.pairs()]}))
"""


def test_an_edit_of_the_heat_balance_compiles_neither_the_interval_nor_the_rate(two_loads):
    """The cells' heat balance edited (a structural edit: their temperature's equation): the
    limits' inverses and checks, the admissible interval and the rate read the same, so
    numba's cache serves them and only the topology's functions and the kernel's loop
    compile; the edit shows in the temperatures."""
    work, cache_dir = two_loads["work"], two_loads["cache"]
    before = run(COMPILED, work, cache_dir)
    assert before.returncode == 0, before.stderr
    before = json.loads(before.stdout.strip().splitlines()[-1])
    cell = work / "HESS" / "Cells" / "LumpedCell.hess"
    original = edited(cell, "mass*cp*der(T) = P_loss -", "mass*cp*der(T) = 1.5*P_loss -")
    try:
        after = run(COMPILED, work, cache_dir)
    finally:
        cell.write_text(original, encoding="utf-8")
    assert after.returncode == 0, after.stderr
    after = json.loads(after.stdout.strip().splitlines()[-1])
    assert {"forward", "kernel"} <= set(after["compiled"])
    assert not {"admissible", "bounds", "values", "reached", "rate_energy",
                "stationary_energy_pos", "stationary_energy_neg"} & set(after["compiled"])
    assert all(a > b for a, b in zip(after["T_peak"], before["T_peak"], strict=True))


def test_a_structural_edit_recompiles_only_its_pair(two_loads):
    work, cache_dir = two_loads["work"], two_loads["cache"]
    cell = work / "HESS" / "Cells" / "NMC_VTC4.hess"
    original = edited(cell, "end NMC_VTC4;", "  Power heat \"twice the loss\";\n"
                                             "equation\n  heat = 2*P_loss;\nend NMC_VTC4;")
    try:
        assert probe(work, cache_dir)["misses"] == 1  # the NMC pair only
        assert probe(work, cache_dir)["misses"] == 0  # and then it is cached
    finally:
        cell.write_text(original, encoding="utf-8")
    assert probe(work, cache_dir)["misses"] == 0  # the first form is still there


def test_a_start_value_the_limits_overrule_is_judged_and_served_from_the_cache(two_loads):
    """A start value nearer the other root of the hp pack's quadratic (the one where nearly
    all the power is lost in R): the cells' declared current and voltage limits exclude that
    root, so the judgement recorded with the cached code still chooses the first and no
    combination recompiles. (A judgement that fails compiles a second variant:
    tests/test_compile_nominal.py.)"""
    work, cache_dir = two_loads["work"], two_loads["cache"]
    study = work / "short_study.hess"
    original = edited(study, "P_design = car.motor.P_max)",
                      "P_design = car.motor.P_max, hp.I(start = 1e5 [A]))")
    try:
        assert probe(work, cache_dir)["misses"] == 0
    finally:
        study.write_text(original, encoding="utf-8")
    [entry] = [json.loads(p.read_text(encoding="utf-8")) for p in cache_dir.glob("*.json")
               if p.name in two_loads["entries"]]
    [variant] = entry["variants"]
    assert any(c["kind"] == "nearest" and any(b is not None for pair in c["limits"] for b in pair)
               for c in variant["judged"]["checks"])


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
