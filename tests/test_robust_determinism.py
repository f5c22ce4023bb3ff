"""Determinism: the same study gives bit-identical JSON (all but `timing_s`) when run twice in
one process, loaded twice, and in two fresh processes that generate the code again (no
cache) under different hash seeds and kernel thread counts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import hessdsl
from hessdsl.results import export

STUDIES = Path(__file__).resolve().parent / "data" / "fuzz" / "studies.hess"
OBJECTIVES = ("energy", "tco", "energy_cs")

SCRIPT = """
import json, sys
import hessdsl
from hessdsl.results import export
study = hessdsl.load(sys.argv[1], study_name="DriveStudy")
print(json.dumps([export.json_text(study.run(objective=o), hessdsl.__version__)
                  for o in sys.argv[2:]]))
"""


def without_timing(text: str) -> str:
    data = json.loads(text)
    assert set(data.pop("timing_s")) >= {"parse", "compile", "solve"}
    data.pop("kernels")  # which kernel solved what: a design read back is solved by none
    return json.dumps(data, indent=1, allow_nan=False)  # floats round-trip exactly


def in_process(study) -> list[str]:
    return [without_timing(export.json_text(study.run(objective=o), hessdsl.__version__))
            for o in OBJECTIVES]


def test_same_json_in_one_process_and_in_two_processes():
    env = dict(os.environ, HESS_NO_CACHE="1")  # each process generates the code itself
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, str(STUDIES), *OBJECTIVES],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=dict(env, PYTHONHASHSEED=seed, HESS_THREADS=threads))
             # started first: they run while this process works; other hash seeds (set and
             # dict orders) and kernel thread counts (design chunks) must not matter
             for seed, threads in (("1", "1"), ("2", "2"))]
    study = hessdsl.load(STUDIES, study_name="DriveStudy")
    first = in_process(study)
    assert in_process(study) == first  # the same Study object, run again
    assert in_process(hessdsl.load(STUDIES, study_name="DriveStudy")) == first  # reloaded
    data = json.loads(first[0])
    assert any(p["feasible"] for p in data["pairs"][0]["points"])
    assert not all(p["feasible"] for p in data["pairs"][0]["points"])
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        assert [without_timing(t) for t in json.loads(out)] == first
