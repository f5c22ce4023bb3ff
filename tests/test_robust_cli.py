"""Bad `--gamma` ranges on the command line: argparse's usage error (exit 2), no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from hessdsl import cli

STUDIES = Path(__file__).resolve().parent / "data" / "fuzz" / "studies.hess"


@pytest.mark.parametrize("gamma", [
    "nan", "inf", "-inf", "1e999", "0:0:1", "1:0.1:0", "0:0.1", "0:0.1:1:2", ",", "", "a",
    "0:nan:1", "0:1e-9:1",  # 1e9 points: over the limit
    "0:1e-320:1", "0:1:1e999",
])
def test_bad_gamma_range_is_a_usage_error(capsys, gamma):
    with pytest.raises(SystemExit) as info:
        cli.main(["run", str(STUDIES), "--gamma", gamma])
    _, err = capsys.readouterr()
    assert info.value.code == 2
    assert "error: argument --gamma" in err and "Traceback" not in err, err
