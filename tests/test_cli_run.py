"""`hess run`: exit codes, messages, the tables, and the --csv / --traces files."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hessdsl

HERE = Path(__file__).parent
SHORT = HERE / "data" / "short_study.hess"
STEPS = 589
PAIRS = ("NCA_M35A + NMC_VTC4", "NCA_M35A + LTO32140")
GAMMAS = (0.0, 0.25, 0.5, 0.75, 1.0)
METRICS = ("J_E_kWh", "J_TCO_usd", "E_ec_hp_kWh", "E_ec_he_kWh", "E_t_hp_kWh", "E_t_he_kWh",
           "E_shaft_kWh", "E_em_kWh", "E_loss_em_kWh", "E_loss_dc_kWh", "E_loss_hp_kWh",
           "E_loss_he_kWh", "mass_cells_kg", "Ns_hp", "Np_hp", "Ns_he", "Np_he", "dSoC_hp",
           "dSoC_he", "delta_hp", "delta_he", "T_peak_hp_K", "T_peak_he_K")
TRACE_COLUMNS = ("t", "v", "P_em", "P_dc", "P_hp", "P_he", "I_hp", "V_hp", "SoC_hp", "T_hp",
                 "delta_hp", "I_he", "V_he", "SoC_he", "T_he", "delta_he")


def hess(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hessdsl.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=180, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": str(HERE.parent)})


def no_traceback(proc):
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "internal error" not in proc.stderr


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    proc = hess("run", SHORT, "--all", "--csv", folder / "points.csv", "--traces",
                folder / "traces")
    return proc, folder


def test_run_ok_prints_the_pair_table(full_run):
    proc, _ = full_run
    assert proc.returncode == 0, proc.stderr
    no_traceback(proc)
    out = proc.stdout
    assert "ShortStudy" in out and "energy" in out
    for pair in PAIRS:
        rows = [ln for ln in out.splitlines() if ln.startswith(pair) and "0.25" in ln]
        assert rows, out  # the optimum γ* = 0.25 of both pairs (see test_results_json)
    assert "†" not in out  # both packs discharged: Table IV's net-energy ratios


def test_a_store_that_gains_energy_shows_its_throughput_efficiency(run_cli, tmp_path):
    """TightLimits' high-energy pack may barely discharge and ends net charged: the
    contract's E_t/E_ec is above 1 there (kept so in the JSON); the table shows the
    store's throughput efficiency in its place, marked, and says what it is."""
    written = tmp_path / "tight.json"
    code, out, err = run_cli("run", HERE / "data" / "interior" / "tight.hess", "--json", written)
    assert code == 0, err
    best = json.loads(written.read_text())["pairs"][0]["optimum"]
    assert best["eff_he"] > 1 and 0 < best["eff_through_he"] < 1 and 0 < best["eff_hp"] < 1
    [row] = [ln for ln in out.splitlines() if ln.startswith("NCA_M35A + LFP_ANR26650M1B")]
    assert f" {best['eff_through_he']:6.4f}† {best['eff_hp']:7.4f} " in row
    assert "† throughput efficiency" in out


def test_all_prints_a_row_per_gamma(full_run):
    proc, _ = full_run
    lines = proc.stdout.splitlines()
    for pair in PAIRS:
        start = max(i for i, ln in enumerate(lines) if ln.strip() == pair)
        rows = []
        for ln in lines[start + 1:]:
            m = re.match(r"\s*(\d\.\d+)\s", ln)
            if m:
                rows.append(float(m.group(1)))
            elif rows and not ln.strip():
                break
        assert rows == list(GAMMAS), (pair, rows)
    assert proc.stdout.count("infeasible") == 2  # γ = 0 of each pair


def test_csv_file(full_run):
    _, folder = full_run
    with open(folder / "points.csv", encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10
    header = rows[0].keys()
    for col in ("he", "hp", "gamma", "feasible", "reason", *METRICS):
        assert col in header, col
    assert [float(r["gamma"]) for r in rows] == list(GAMMAS) * 2
    results = hessdsl.load(SHORT).run()
    for row, p in zip(rows, results.points, strict=True):
        assert (row["he"], row["hp"]) == p.pair
        feasible = row["feasible"].strip().lower() in ("1", "true")
        assert feasible == p.feasible
        if p.feasible:
            for key in METRICS:
                assert float(row[key]) == pytest.approx(p.metrics[key], rel=1e-12), key
        else:
            assert row["reason"] == p.reason


def _column(header, name):
    """Index of the column for ``name`` (a unit suffix such as '_W' is allowed)."""
    hits = [i for i, h in enumerate(header) if h == name or
            (h.startswith(name + "_") and h[len(name) + 1:] in
             ("s", "mps", "W", "A", "V", "1", "K", "kW"))]
    assert len(hits) == 1, (name, header)
    return hits[0]


def test_traces_files(full_run):
    _, folder = full_run
    files = sorted((folder / "traces").iterdir())
    assert len(files) == 10, files  # one per design point
    assert all(f.suffix in (".csv", ".parquet") for f in files)
    results = hessdsl.load(SHORT).run(keep_traces=True)
    p = next(p for p in results.points if p.pair[1] == "NMC_VTC4" and p.gamma == 0.25)
    tr = results.trace(p)
    matched = 0
    for f in files:
        assert f.suffix == ".csv"  # (parquet would need its own reader here)
        with open(f, encoding="utf-8", newline="") as fh:
            rows = list(csv.reader(fh))
        header, body = rows[0], rows[1:]
        assert len(body) == STEPS, f
        cols = {name: _column(header, name) for name in TRACE_COLUMNS}
        t = np.array([float(r[cols["t"]]) for r in body])
        np.testing.assert_array_equal(t, np.arange(STEPS))
        if "NMC" in f.name and "0.25" in f.name:
            matched += 1
            for name in ("P_dc", "P_hp", "P_he", "I_hp", "SoC_hp", "T_he"):
                col = np.array([float(r[cols[name]]) for r in body])
                np.testing.assert_allclose(col, tr[name], rtol=1e-6, atol=1e-9, err_msg=name)
        if "gamma_0.0000" in f.name:  # no hp pack: zero power and current, no SoC or T
            assert {r[cols["SoC_hp"]] for r in body} == {r[cols["T_hp"]] for r in body} == {""}
            assert {float(r[cols["P_hp"]]) for r in body} == {0.0}
            assert all(r[cols["SoC_he"]] for r in body)
    assert matched == 1


def test_broken_study_file_is_a_located_user_error(tmp_path, run_cli):
    bad = tmp_path / "broken.hess"
    bad.write_text('import HESS.*;\n\nstudy Broken "a statement without its ;"\n'
                   "  Vehicles.Model3Glider car\n  Cycles.WLTC3bLow cycle;\nend Broken;\n",
                   encoding="utf-8")
    code, out, err = run_cli("run", bad)
    assert code == 1, (code, err)
    assert "Traceback" not in out + err
    assert re.search(r"broken\.hess:4:\d+", err), err
    assert "^" in err  # the source line with a caret


def test_misspelt_class_is_a_located_user_error(tmp_path, run_cli):
    bad = tmp_path / "typo.hess"
    bad.write_text(SHORT.read_text(encoding="utf-8").replace("Cycles.WLTC3bLow",
                                                             "Cycles.WLTC3bLwo"),
                   encoding="utf-8")
    code, _, err = run_cli("run", bad)
    assert code == 1
    assert re.search(r"typo\.hess:\d+:\d+", err), err
    assert "WLTC3bLow" in err  # did you mean


def test_missing_study_file(tmp_path, run_cli):
    code, _, err = run_cli("run", tmp_path / "nope.hess")
    assert code == 1
    assert "nope.hess" in err


def test_unknown_objective_is_an_error_at_the_study_with_the_registry():
    """The name is the command line's, not a line of the study: the file, no line of it."""
    proc = hess("run", SHORT, "--objective", "tcoo")
    assert proc.returncode == 1
    assert f"{SHORT}: error: unknown objective 'tcoo', asked for instead of the study's" in \
        proc.stderr, proc.stderr
    assert "did you mean 'tco'?" in proc.stderr
    assert "objectives: energy, tco, energy_cs" in proc.stderr
    no_traceback(proc)


@pytest.mark.parametrize("gamma", ["abc", "0.5:0:1", "1:0.1:0", "0.1:0.2", "0.2,x", ""])
def test_bad_gamma_is_an_argparse_error(gamma):
    proc = hess("run", SHORT, "--gamma", gamma)
    assert proc.returncode == 2, (gamma, proc.stdout, proc.stderr)
    assert "--gamma" in proc.stderr
    if gamma:
        assert gamma in proc.stderr
    no_traceback(proc)


def test_gamma_override(tmp_path, run_cli):
    out = tmp_path / "o.csv"
    code, stdout, err = run_cli("run", SHORT, "--gamma", "0.2:0.1:0.4", "--csv",
                                       out, "--quiet")
    assert code == 0, err
    assert stdout.strip() == ""  # --quiet
    with open(out, encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["gamma"]) for r in rows] == pytest.approx([0.2, 0.3, 0.4] * 2, abs=1e-12)


def test_gamma_outside_the_unit_interval_is_reported(run_cli):
    """γ = 1.5 is no design: the model's own limit on γ says so, the run does not crash."""
    code, stdout, err = run_cli("run", SHORT, "--gamma", "1.5", "--all")
    assert "internal error" not in err
    if code == 0:
        assert "no feasible design" in stdout
        assert "gamma" in stdout
    else:
        assert code in (1, 2) and "gamma" in err


def test_run_says_which_kernel_solved_every_simulation_of_a_shooting(run_cli, monkeypatch):
    """A charge-sustaining run solves a design once per co-state it tries: its 'kernel:'
    line counts every one of those runs (more than the designs), not only the last
    simulation's; the short study's 10 designs are too few for the vectorised kernel."""
    monkeypatch.setenv("HESS_NO_RESULT_CACHE", "1")
    code, out, err = run_cli("run", SHORT, "--objective", "energy_cs")
    assert code == 0, err
    [line] = [x for x in out.splitlines() if x.startswith("kernel: ")]
    runs = int(re.fullmatch(r"kernel: scalar for (\d+) design runs \(fewer than 64 designs "
                            r"in a call\)", line).group(1))
    assert runs > len(GAMMAS) * len(PAIRS)
