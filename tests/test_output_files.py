"""Every file a run writes is an ordinary file (the permissions of a new file under the
umask, not mkstemp's private 0600) and no temporary file is left beside it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from hessdsl import cli

SHORT = Path(__file__).parent / "data" / "short_study.hess"


def test_outputs_have_ordinary_permissions(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["run", str(SHORT), "--gamma", "0.5", "--quiet",
                     "--json", str(out / "r.json"), "--csv", str(out / "r.csv"),
                     "--traces", str(out / "traces"), "--rrd", str(out / "r.rrd")]) == 0
    assert cli.main(["figures", str(SHORT), "--gamma", "0.5", "--out", str(out / "figs")]) == 0
    capsys.readouterr()
    umask = os.umask(0)
    os.umask(umask)
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {p.suffix for p in files} == {".json", ".csv", ".rrd", ".png", ".svg"}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, p
    assert not [p for p in out.rglob(".*")], "temporary files left behind"
