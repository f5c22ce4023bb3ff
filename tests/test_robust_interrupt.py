"""Ctrl-C in `hess run`: exit 130 with one line and no traceback, and no output file left
behind (no file at all, or, if the run had already finished, a complete valid JSON)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

STUDIES = Path(__file__).resolve().parent / "data" / "fuzz" / "studies.hess"  # runs LongStudy


def interrupted_run(tmp_path: Path, delay_s: float, env: dict) -> tuple[int, str, str, Path]:
    out = tmp_path / "out" / "results.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hessdsl.cli", "run", str(STUDIES), "--quiet", "--json",
         str(out), "--csv", str(tmp_path / "out" / "results.csv")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("hess run did not stop within 120 s of Ctrl-C")
    return proc.returncode, stdout, stderr, out


def assert_clean_stop(rc: int, stdout: str, stderr: str, out: Path) -> None:
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    left = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
    if rc == 0:  # it finished first: the files must be complete
        assert left == ["results.csv", "results.json"], left
        json.loads(out.read_text(encoding="utf-8"))
        return
    assert rc == 130, (rc, stderr)
    assert stderr.splitlines() == ["interrupted; no output files were written"], stderr
    assert left == [], left  # no partial or temporary file


@pytest.mark.parametrize("delay_s", [1.5, 3.0])
def test_ctrl_c_while_compiling(tmp_path, delay_s):
    env = dict(os.environ, HESS_NO_CACHE="1")  # generating the code takes several seconds
    assert_clean_stop(*interrupted_run(tmp_path, delay_s, env))


def test_ctrl_c_while_solving(tmp_path):
    """LongStudy: 5001 designs charge-sustaining over 3000 steps (about a minute); the
    compiled code comes from the cache that the other tests of this file filled."""
    import hessdsl

    hessdsl.load(STUDIES, study_name="LongStudy")  # warm the cache: load() ends before solving
    assert_clean_stop(*interrupted_run(tmp_path, 4.0, dict(os.environ)))


def test_ctrl_c_inside_code_run_from_a_string_still_exits_130(tmp_path):
    """Ctrl-C landing in code that Python runs with exec() of a string (dataclasses and numba
    define functions so) made `python -m hessdsl.cli` die by SIGINT at exit: rc -2, not 130,
    although the interrupt was caught and reported (seen once in about 20 runs above)."""
    (tmp_path / "interrupted_in_exec.py").write_text(
        "import sys\nimport hessdsl.cli as cli\n"
        "cli._run = lambda args: exec('raise KeyboardInterrupt')\n"
        f"sys.exit(cli.main(['run', {str(STUDIES)!r}]))\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "interrupted_in_exec"], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert (proc.returncode, proc.stderr) == (130, "interrupted; no output files were written\n")
