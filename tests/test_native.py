"""The loops over a whole cycle as native libraries (hessdsl.solve.native): the same numbers
as numba's to the bit, built once per machine, and numba wherever a library cannot be."""

from __future__ import annotations

import ast
import builtins
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import hessdsl
from hessdsl.compile import cache
from hessdsl.compile.kernel_source import KERNEL_ARRAYS, kernel_sources, module_name
from hessdsl.compile.vehicle_source import vehicle_grid_source
from hessdsl.solve import kernel, native
from hessdsl.solve.designs import subset
from hessdsl.solve.kernel import Generated
from hessdsl.solve.native import NativeFunction
from hessdsl.solve.pmp import kernel_arrays

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "models" / "paper_study.hess"
THREE = REPO / "tests" / "data" / "threestore" / "three.hess"
OUTPUTS = ("S", "TOT", "TR", "FAIL")


def kernel_case(study, objective: str, keep: bool = False):
    """The first batch's kernel (a ``Generated`` of its own: no library loaded yet in this
    process; its numba modules imported from the cache folder) and a function making its
    arrays afresh, for every tenth design (the paper's: each pair over γ 0 to 1)."""
    [batch, *_] = study.batches(objective)
    group = subset(batch.group, np.arange(0, batch.group.n, 10))
    drive = study.drive(group, batch.cycle)
    module = Generated(kernel_sources(group.split, group.contract, group.objectives[objective]))
    module.compiled()
    return module, lambda: kernel_arrays(group, module, drive, keep_traces=keep)


def call(function, arrays: dict) -> dict:
    """``function`` (a kernel) on ``arrays`` in the kernel's order; its outputs."""
    function(*(bool(arrays[a]) if a == "KEEP" else arrays[a] for a in KERNEL_ARRAYS))
    return {a: arrays[a] for a in OUTPUTS}


@pytest.fixture(scope="module")
def paper():
    return hessdsl.load(PAPER)


@pytest.fixture(scope="module")
def three():
    return hessdsl.load(THREE, study_name="Three")


@pytest.mark.parametrize("objective", ["energy", "tco"])
def test_the_paper_kernel_runs_natively_with_numbas_numbers_to_the_bit(paper, objective):
    module, arrays = kernel_case(paper, objective, keep=objective == "energy")
    mine = call(module.kernel, arrays())
    assert module.kernel._loaded and all(module.kernel._loaded.values())  # the library ran
    theirs = call(module.compiled().kernel, arrays())
    for a in OUTPUTS:
        np.testing.assert_array_equal(mine[a], theirs[a], err_msg=a)
    assert np.isfinite(mine["TOT"]).all() and mine["TOT"][:, 0].min() > 0


def test_the_vehicles_loop_runs_natively_with_numbas_numbers(paper, monkeypatch):
    [batch, *_] = paper.batches()
    monkeypatch.setattr(kernel, "_GENERATED", {})  # the vehicle's loop loaded afresh
    mine = paper.drive(batch.group, batch.cycle, every_output=True)
    [vehicle] = [g for g in kernel._GENERATED.values() if "vehicle_grid" in vars(g)]
    assert vehicle.vehicle_grid._loaded and all(vehicle.vehicle_grid._loaded.values())
    monkeypatch.setattr(native, "argument_kinds", lambda args: None)  # numba runs every call
    theirs = paper.drive(batch.group, batch.cycle, every_output=True)
    for a in ("P_em", "P_shaft", "P_loss_em"):
        np.testing.assert_array_equal(getattr(mine, a), getattr(theirs, a), err_msg=a)
    for i in range(3):
        np.testing.assert_array_equal(mine.integrals[i], theirs.integrals[i])
    assert np.isfinite(mine.P_em).all() and mine.P_em.shape == (len(mine.dt), batch.group.n)


def test_a_kernel_that_allocates_arrays_runs_in_numba_and_says_why(three, tmp_path,
                                                                   monkeypatch):
    """The two-control minimiser holds its scan in an array numba's runtime allocates: no
    library, the reason recorded, and a later load does not try again."""
    module, arrays = kernel_case(three, "energy")
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))  # no library built yet
    monkeypatch.setenv("HESS_NO_SEED", "1")  # nor the package's (tests/test_seed.py)
    call(module.kernel, arrays())
    [about] = (tmp_path / "kernels" / "native").glob("*_kernel_*.json")
    assert json.loads(about.read_text()) == {
        "symbol": None, "reason": "the code allocates arrays with numba's runtime"}
    monkeypatch.setattr(native, "build", lambda *a: pytest.fail("built again"))
    again = Generated(module._sources)
    np.testing.assert_array_equal(call(again.kernel, arrays())["TOT"],
                                  call(module.compiled().kernel, arrays())["TOT"])


def test_without_a_c_compiler_numba_runs_the_kernel(paper, tmp_path, monkeypatch):
    module, arrays = kernel_case(paper, "energy")
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))  # no library built yet
    monkeypatch.setenv("HESS_NO_SEED", "1")  # nor the package's (tests/test_seed.py)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    out = call(module.kernel, arrays())
    [about] = (tmp_path / "kernels" / "native").glob("*_kernel_*.json")
    meta = json.loads(about.read_text())
    assert meta["symbol"] is None and "no-such-cc" in meta["reason"]
    assert not list((tmp_path / "kernels" / "native").glob("*.so"))
    np.testing.assert_array_equal(out["TOT"], call(module.compiled().kernel, arrays())["TOT"])


def test_arguments_a_library_cannot_take_go_to_numba(paper):
    module, arrays = kernel_case(paper, "energy")
    given = arrays()
    given["PAR"] = np.asfortranarray(given["PAR"])  # not C-contiguous
    assert native.argument_kinds([given["PAR"]]) is None
    readonly = np.zeros(3)
    readonly.flags.writeable = False
    assert native.argument_kinds([readonly]) is None
    assert native.argument_kinds([np.zeros((2, 3)), True, 2, 0.5]) == (
        ("array", "<f8", 2), ("scalar", "bool"), ("scalar", "int64"), ("scalar", "float64"))
    np.testing.assert_array_equal(call(module.kernel, given)["TOT"],
                                  call(module.compiled().kernel, arrays())["TOT"])


def test_the_wrapper_reads_each_arrays_shape_in_order():
    kinds = (("array", "<f8", 2), ("scalar", "bool"), ("array", "|b1", 3))
    assert native.wrapper_source(kinds) == (
        "def native(a0, a1, a2, shapes):\n"
        "    entry(carray(a0, (shapes[0], shapes[1], )), a1, "
        "carray(a2, (shapes[2], shapes[3], shapes[4], )))\n")


def test_the_machine_stamp_names_this_processor():
    stamp = native.machine()
    assert stamp == native.machine() and len(stamp) == 40


def test_a_library_removed_from_the_cache_is_built_again(paper, tmp_path, monkeypatch):
    module, arrays = kernel_case(paper, "energy")
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("HESS_NO_SEED", "1")  # built here, not copied from the package
    first = call(module.kernel, arrays())["TOT"]
    [library] = (tmp_path / "kernels" / "native").glob("*_kernel_*.so")
    library.unlink()
    again = Generated(module._sources)
    np.testing.assert_array_equal(call(again.kernel, arrays())["TOT"], first)
    assert all(again.kernel._loaded.values())  # a library ran: built again, under a new name
    [rebuilt] = (tmp_path / "kernels" / "native").glob("*_kernel_*.so")
    assert rebuilt != library


def test_a_shipped_library_that_does_not_load_here_is_built_anew(paper, tmp_path, monkeypatch):
    """The package's library copied into an empty cache folder, but it does not load (as on
    a machine with an older C library): this machine builds its own, and the numbers are the
    same."""
    module, arrays = kernel_case(paper, "energy")
    seed = tmp_path / "seed"
    shutil.copytree(cache.SEED, seed)
    for library in (seed / "native").glob("*.so"):
        library.write_bytes(b"not a library")
    monkeypatch.setattr(cache, "SEED", seed)
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HESS_NO_SEED", raising=False)
    out = call(module.kernel, arrays())["TOT"]
    assert all(module.kernel._loaded.values())
    [record] = [json.loads(p.read_text()) for p in
                (tmp_path / "cache" / "kernels" / "native").glob("*_kernel_*.json")]
    assert record["symbol"] and "seeded" not in record
    assert len(list((tmp_path / "cache" / "kernels" / "native").glob("*.so"))) == 1
    np.testing.assert_array_equal(out, call(module.compiled().kernel, arrays())["TOT"])


def test_a_library_the_package_does_not_ship_leaves_the_cache_folder_untouched(tmp_path):
    """No record in the package: nothing is copied or created (a build follows)."""
    kinds = (("array", "<f8", 2),)
    function = NativeFunction("hess_kernel_not_shipped", "kernel", compiled=None)
    assert function._seeded(kinds, tmp_path, "stem") is None
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("which", ["paper", "three"])
def test_a_generated_module_reads_its_constants_and_entries_without_importing(
        request, which):
    """``Generated`` reads the constants (PARAMETERS, TOTALS…) and entry functions of a
    generated module from its lines, without parsing it: what Python's own parser reads
    from the same source, for the kernel and the vehicle's loop."""
    study = request.getfixturevalue(which)
    [batch, *_] = study.batches()
    group = batch.group
    car = ["time", *(f"{group.roles['vehicle']}.{x}" for x in ("v", "a", "grade"))]
    for sources in (kernel_sources(group.split, group.contract, study.compiled.objective),
                    (vehicle_grid_source(group.vehicle, car, [0]),)):
        read = Generated(sources)
        tree = ast.parse(sources[-1]).body
        constants = {n.targets[0].id: ast.literal_eval(n.value) for n in tree
                     if isinstance(n, ast.Assign) and len(n.targets) == 1 and
                     isinstance(n.targets[0], ast.Name) and
                     isinstance(n.value, (ast.List, ast.Tuple, ast.Constant))}
        assert all(getattr(read, k) == v for k, v in constants.items())
        assert ("TOTALS" in constants) == ("kernel" in read.__dict__)  # the vehicle's: none
        entries = {n.name for n in tree if isinstance(n, ast.FunctionDef)} & \
            set(kernel.NATIVE_ENTRIES)
        assert entries and all(isinstance(getattr(read, e), NativeFunction) for e in entries)
        assert read._module is None  # nothing imported to read them


def _undefined_globals(source: str) -> set[str]:
    """The names a module's functions read that neither they nor the module define."""
    tree = ast.parse(source)
    module = {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets
              if isinstance(t, ast.Name)} | \
        {n.name for n in tree.body if isinstance(n, ast.FunctionDef)} | \
        {a.asname or a.name for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
         for a in n.names}
    missing = set()
    for f in (n for n in tree.body if isinstance(n, ast.FunctionDef)):
        local = {a.arg for a in f.args.args} | {n.id for n in ast.walk(f)
                                                 if isinstance(n, ast.Name) and
                                                 isinstance(n.ctx, ast.Store)}
        missing |= {n.id for n in ast.walk(f) if isinstance(n, ast.Name) and
                    isinstance(n.ctx, ast.Load)} - local - module - set(dir(builtins))
    return missing


def test_the_interval_and_the_rate_are_modules_of_their_own(paper):
    """A kernel's admissible interval and its objective's rate are modules of their own
    (named by their sources), each defining what its functions read: a cell given by tables
    changes the topology's module (its tables and pre) but not the interval's, so numba's
    cache serves one to both studies."""
    table = hessdsl.load(REPO / "examples" / "table_cell_map_motor.hess")

    def modules(study):
        group = study.batches()[0].group
        return kernel_sources(group.split, group.contract, group.objectives["energy"])

    ours, tabled = modules(paper), modules(table)
    assert len(ours) == len(tabled) == 4  # interval, topology, rate, kernel
    assert ours[0] == tabled[0] and ours[1] != tabled[1]
    assert "tbl_" in tabled[1] and "tbl_" not in tabled[0] + tabled[2]
    for sources in (ours, tabled):
        assert all(not _undefined_globals(s) for s in sources)
        for source in sources[:-1]:
            assert f"from {module_name(source)} import" in sources[-1]
