"""Fuzzing the drive-cycle reader: random bytes and CSV-ish text give a valid cycle or a
HessError whose every diagnostic names the file (and a line inside it); never another
exception. (tests/test_cycle.py has one case per known mistake and a read-back property.)"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hessdsl.compile.cycle import intervals, read_cycle_csv
from hessdsl.diagnostics import HessError, render

SCALE = float(os.environ.get("HESS_FUZZ_SCALE", "1"))
RANDOM = bool(os.environ.get("HESS_FUZZ_RANDOM"))


def fuzz_settings(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=not RANDOM,
                    database=None, suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def csv_path(tmp_path_factory):
    return tmp_path_factory.mktemp("cycles") / "fuzz.csv"


def read(path, data: bytes, **kwargs):
    """The reader's answer, with every property of a good one asserted."""
    path.write_bytes(data)
    n_lines = data.count(b"\n") + 1
    try:
        c = read_cycle_csv(path, **kwargs)
    except HessError as err:
        assert err.diagnostics, "a HessError without a diagnostic"
        for d in err.diagnostics:
            assert d.span.path == str(path), d
            assert 0 <= d.span.line <= n_lines, d
            assert d.message
            text = render(d)
            assert text.startswith(str(path))
            assert len(text.splitlines()[0]) < 2000  # one readable line, even for junk
        return None
    except Exception as exc:  # noqa: BLE001 - the point of the test
        pytest.fail(f"read_cycle_csv raised {exc!r} on {data[:200]!r}")
    assert len(c) >= 2
    for a in (c.t, c.v, c.grade):
        assert a.dtype == np.float64 and np.all(np.isfinite(a))
    assert np.all(np.diff(c.t) > 0) and np.all(c.v >= 0)
    iv = intervals(c)
    assert np.all(np.isfinite(iv.accel)) and np.all(iv.dt > 0)
    assert math.isfinite(c.distance_m)
    return c


@fuzz_settings(150)
@given(data=st.binary(max_size=400))
def test_random_bytes(csv_path, data):
    read(csv_path, data)


@fuzz_settings(150)
@given(data=st.binary(max_size=300))
def test_random_bytes_after_a_valid_header(csv_path, data):
    read(csv_path, b"cycSecs,cycMps,cycGrade\n" + data)


CELLS = ["0", "1", "2", "0.5", "-1", "-0", "1e3", "1e308", "1e309", "-1e309", "nan", "NaN",
         "inf", "-inf", "Infinity", "1e-320", "", " ", "x", "1,5", '"1"', '"', '""', "1.2.3",
         "0x10", "1_0", "٣", "１", "+1", ".", "e", "1e", "\t2", "3 ", "None", "true"]
HEADERS = ["cycSecs", "cycMps", "cycGrade", "cycsecs", "time", "speed", "", "cycSecs ",
           "\ufeffcycSecs", '"cycMps"', "cycMps", "cycSecs"]


@st.composite
def csv_text(draw) -> bytes:
    eol = draw(st.sampled_from(["\n", "\r\n", "\r", "\n\n"]))
    sep = draw(st.sampled_from([",", ",", ",", ";", "\t"]))
    header = draw(st.lists(st.sampled_from(HEADERS), min_size=0, max_size=4))
    width = max(len(header), 1)
    rows = []
    t = 0.0
    for _ in range(draw(st.integers(0, 30))):
        if draw(st.integers(0, 9)) == 0:  # now and then a junk row
            rows.append(sep.join(draw(st.lists(st.sampled_from(CELLS), max_size=5))))
            continue
        t += draw(st.sampled_from([1.0, 1.0, 0.5, 0.0, -1.0, 1e-9]))
        cells = [repr(t), draw(st.sampled_from(["0", "1", "10", "33.3", "1e6"] + CELLS)),
                 draw(st.sampled_from(["0", "0.05", "-0.1"] + CELLS))]
        rows.append(sep.join((cells * width)[:width]))
    text = eol.join([sep.join(header), *rows]) + draw(st.sampled_from(["", eol]))
    bom = "\ufeff" if draw(st.booleans()) else ""
    encoding = draw(st.sampled_from(["utf-8", "utf-8", "utf-8", "latin-1", "utf-16"]))
    return (bom + text).encode(encoding, errors="replace")


@fuzz_settings(250)
@given(data=csv_text())
def test_csv_like_text(csv_path, data):
    read(csv_path, data)


@fuzz_settings(100)
@given(data=csv_text(), grade_required=st.booleans(),
       columns=st.sampled_from([("cycSecs", "cycMps", "cycGrade"), ("time", "speed", None),
                                ("cycSecs", "cycSecs", "cycSecs"), ("cycMps", "cycSecs", "")]))
def test_csv_like_text_with_other_columns(csv_path, data, grade_required, columns):
    t, v, g = columns
    read(csv_path, data, time_column=t, speed_column=v, grade_column=g,
         grade_required=grade_required)


def test_a_directory_named_like_a_csv(tmp_path):
    folder = tmp_path / "cycle.csv"
    folder.mkdir()
    with pytest.raises(HessError) as info:
        read_cycle_csv(folder)
    assert info.value.diagnostics[0].span.path == str(folder)
