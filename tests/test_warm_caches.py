"""Parsed files and elaborated studies come from the cache folder, and never stale: an edited
value, an edited CSV file and a new file that shadows a library class are each seen."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hessdsl.compile import study as cs
from hessdsl.lang import parser

DATA = Path(__file__).parent / "data" / "speed"


@pytest.fixture
def work(tmp_path, monkeypatch):
    """A copy of the curve study with its library folder, and an empty cache folder."""
    monkeypatch.setenv("HESS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HESS_NO_CACHE", raising=False)
    shutil.copytree(DATA, tmp_path / "work")
    return tmp_path / "work"


@pytest.fixture
def counted(monkeypatch):
    """How many files were parsed and studies elaborated (not read from the cache)."""
    calls = {"parse": 0, "elaborate": 0}
    parse, elaborate = parser.parse, cs._elaborate

    def counting_parse(*args, **kwargs):
        calls["parse"] += 1
        return parse(*args, **kwargs)

    def counting_elaborate(*args, **kwargs):
        calls["elaborate"] += 1
        return elaborate(*args, **kwargs)

    monkeypatch.setattr(parser, "parse", counting_parse)
    monkeypatch.setattr(cs, "_elaborate", counting_elaborate)
    return calls


def model(work: Path):
    """(scale, table points) of the study's curve, elaborated (or read back)."""
    _, _, [(_, flat)] = cs.elaborate_study(str(work / "curve_study.hess"), [work / "lib"])
    [table] = [e.rhs.right for e in flat.equations if e.owner == ("c",) and
               getattr(e.rhs, "op", None) == "*"]
    return flat.variables["c.scale"].value.value, table.values


def test_a_second_elaboration_is_read_back(work, counted):
    assert model(work) == (2.0, (3.0, 3.72, 4.15))
    assert counted == {"parse": 2, "elaborate": 1}
    assert model(work) == (2.0, (3.0, 3.72, 4.15))
    assert counted == {"parse": 2, "elaborate": 1}  # nothing parsed or elaborated again


def test_an_edited_value_is_seen_and_only_its_file_parsed_again(work, counted):
    model(work)
    curve = work / "lib" / "Curve.hess"
    curve.write_text(curve.read_text().replace("scale = 2;", "scale = 3;"))
    assert model(work) == (3.0, (3.0, 3.72, 4.15))
    assert counted == {"parse": 3, "elaborate": 2}


def test_an_edited_csv_file_is_read_again(work, counted):
    model(work)
    (work / "lib" / "ocv.csv").write_text("soc,ocv_V\n0.0,3.10\n0.5,3.70\n1.0,4.20\n")
    assert model(work) == (2.0, (3.1, 3.7, 4.2))
    assert counted["elaborate"] == 2


def test_a_new_file_that_shadows_a_library_class_is_seen(work, counted):
    model(work)
    # the study's own folder is searched before --lib folders
    shadow = (work / "lib" / "Curve.hess").read_text().replace("scale = 2;", "scale = 5;")
    (work / "Curve.hess").write_text(shadow)
    shutil.copy(work / "lib" / "ocv.csv", work / "ocv.csv")
    assert model(work) == (5.0, (3.0, 3.72, 4.15))
    assert counted["elaborate"] == 2


def test_a_syntax_error_is_reported_every_time(work):
    curve = work / "lib" / "Curve.hess"
    curve.write_text(curve.read_text().replace("scale = 2;", "scale = ;"))
    for _ in range(2):
        with pytest.raises(cs.HessError, match="Curve.hess:4"):
            model(work)


def test_a_prepared_cycle_is_read_back_until_its_file_changes(tmp_path, monkeypatch):
    """The cycle a study drives (read, checked, repeated) comes from the cache folder; an
    edited CSV file is read again."""
    from hessdsl.compile import cycle as cycles
    from hessdsl.solve.study import load

    monkeypatch.delenv("HESS_NO_CACHE", raising=False)  # the user's cache folder: the
    work = tmp_path / "work"  # code is compiled already; a new folder is a new cycle entry
    shutil.copytree(Path(__file__).parent / "data" / "solve", work)
    reads = []
    read = cycles._read_cycle
    monkeypatch.setattr(cycles, "_read_cycle", lambda *a: reads.append(1) or read(*a))

    def speeds():
        [cycle] = load(work / "cycles.hess", study_name="OnLow300").cycles
        return cycle.samples.v

    first = speeds()
    assert (len(reads), float(first.max())) == (1, pytest.approx(56.5 / 3.6, rel=1e-3))
    assert list(speeds()) == list(first) and len(reads) == 1  # read back
    csv = work / "wltc_low_300.csv"
    lines = csv.read_text().splitlines()
    lines[-1] = lines[-1].split(",")[0] + ",9.5"
    csv.write_text("\n".join(lines) + "\n")
    assert speeds()[-1] == 9.5 and len(reads) == 2
