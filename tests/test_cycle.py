"""Drive cycles: the shipped data, repetition, discretisation and every bad-input case."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hessdsl.compile.cycle import (
    CycleSamples,
    intervals,
    read_cycle_csv,
    repeat,
    scale_time,
    with_grade,
)
from hessdsl.diagnostics import HessError, render
from hessdsl.resources import cycles_dir, stdlib_root

WLTC = cycles_dir() / "wltc_3b.csv"
SHIPPED = sorted(cycles_dir().glob("*.csv"))


def hand_parse(path: Path) -> tuple[list[float], list[float]]:
    """An independent, minimal parser for the clean shipped files."""
    text = path.read_bytes().decode("utf-8")
    lines = [line for line in text.replace("\ufeff", "").splitlines() if line.strip()]
    header = lines[0].split(",")
    it, iv = header.index("cycSecs"), header.index("cycMps")
    t = [float(line.split(",")[it]) for line in lines[1:]]
    v = [float(line.split(",")[iv]) for line in lines[1:]]
    return t, v


def hand_distance(t: list[float], v: list[float]) -> float:
    return sum((t[k + 1] - t[k]) * (v[k] + v[k + 1]) / 2 for k in range(len(t) - 1))


def write(tmp_path: Path, text: str | bytes, name: str = "cycle.csv") -> Path:
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return path


def the_error(path: Path, **kwargs) -> HessError:
    with pytest.raises(HessError) as info:
        read_cycle_csv(path, **kwargs)
    err = info.value
    assert err.diagnostics, "a HessError must carry at least one diagnostic"
    for d in err.diagnostics:
        assert d.span.path == str(path)
        render(d)  # renders without raising, even for odd bytes
    return err


# --------------------------------------------------------------------------- shipped data


def test_shipped_data_sits_in_the_model_library():
    assert cycles_dir() == stdlib_root() / "HESS" / "Cycles" / "data"
    assert (cycles_dir() / "LICENSE-fastsim.txt").is_file()
    assert "Apache License" in (cycles_dir() / "LICENSE-fastsim.txt").read_text()
    assert WLTC in SHIPPED


def test_wltc_3b_reads_as_the_paper_study_says():
    c = read_cycle_csv(WLTC)
    assert c.name == "wltc_3b"
    assert c.source == str(WLTC)
    assert len(c) == 1801
    assert c.t[0] == 0.0 and c.t[-1] == 1800.0
    assert c.duration_s == 1800.0
    assert np.all(c.grade == 0.0)
    t, v = hand_parse(WLTC)
    expected = hand_distance(t, v)
    assert c.distance_m == pytest.approx(expected, rel=1e-9)
    assert c.distance_m / 1000 == pytest.approx(23.27, abs=0.01)
    np.testing.assert_array_equal(c.t, t)
    np.testing.assert_array_equal(c.v, v)


def test_wltc_3b_file_really_has_bom_and_crlf():
    raw = WLTC.read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf") and b"\r\n" in raw


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_cycle_reads_cleanly(path: Path):
    c = read_cycle_csv(path)
    t, v = hand_parse(path)
    assert len(c) == len(t) >= 2
    np.testing.assert_array_equal(c.v, v)
    assert np.all(np.diff(c.t) > 0) and np.all(c.v >= 0)
    assert c.distance_m == pytest.approx(hand_distance(t, v), rel=1e-9)


def test_samples_are_read_only_copies():
    t = np.array([0.0, 1.0, 2.0])
    c = CycleSamples("x", t, [0.0, 1.0, 0.0], np.zeros(3), "test")
    t[1] = 99.0
    assert c.t[1] == 1.0
    with pytest.raises(ValueError):
        c.v[0] = 5.0
    with pytest.raises(ValueError):
        CycleSamples("x", [0.0, 1.0], [0.0], [0.0, 0.0], "test")
    with pytest.raises(ValueError):
        CycleSamples("x", [0.0], [0.0], [0.0], "test")


# --------------------------------------------------------------------------- repeat etc.


def test_repeat_five_wltc_gives_the_study_cycle():
    one = read_cycle_csv(WLTC)
    five = repeat(one, 5)
    assert len(five) == 9001
    assert intervals(five).n == 9000
    assert five.duration_s == 9000.0
    assert five.distance_m == pytest.approx(5 * one.distance_m, rel=1e-12)
    assert five.distance_m / 1000 == pytest.approx(116.3, abs=0.05)
    np.testing.assert_array_equal(five.t, np.arange(9001.0))
    for i in range(5):
        np.testing.assert_array_equal(five.v[i * 1800 : i * 1800 + 1801], one.v)


def test_repeat_small_cycle_by_hand():
    c = CycleSamples("s", [10.0, 11.0, 13.0], [0.0, 2.0, 0.0], [0.0, 0.1, 0.0], "test")
    r = repeat(c, 3)
    np.testing.assert_array_equal(r.t, [10, 11, 13, 14, 16, 17, 19])
    np.testing.assert_array_equal(r.v, [0, 2, 0, 2, 0, 2, 0])
    np.testing.assert_array_equal(r.grade, [0, 0.1, 0, 0.1, 0, 0.1, 0])
    assert repeat(c, 1) is c


def test_repeat_joins_cycles_whose_end_speed_differs():
    c = CycleSamples("ramp", [0.0, 1.0, 2.0], [1.0, 2.0, 3.0], np.zeros(3), "test")
    r = repeat(c, 2)
    np.testing.assert_array_equal(r.t, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(r.v, [1, 2, 3, 2, 3])  # the second copy's v[0] is dropped


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_repeat_rejects_bad_counts(n):
    c = CycleSamples("s", [0.0, 1.0], [0.0, 1.0], [0.0, 0.0], "here.csv")
    with pytest.raises(HessError) as info:
        repeat(c, n)
    d = info.value.diagnostics[0]
    assert d.span.path == "here.csv"
    assert "repeat count" in d.message


def test_repeat_respects_the_sample_limit():
    c = CycleSamples("s", [0.0, 1.0, 2.0], [0.0, 1.0, 0.0], np.zeros(3), "test")
    with pytest.raises(HessError, match="limit"):
        repeat(c, 10, max_samples=20)
    assert len(repeat(c, 9, max_samples=20)) == 19


def test_scale_time_and_with_grade():
    c = CycleSamples("s", [0.0, 1.0, 3.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.01], "test")
    s = scale_time(c, 2.0)
    np.testing.assert_array_equal(s.t, [0, 2, 6])
    np.testing.assert_array_equal(s.v, c.v)
    assert s.distance_m == pytest.approx(2 * c.distance_m)
    assert s.duration_s == 6.0
    g = with_grade(c, 0.05)
    np.testing.assert_allclose(g.grade, [0.05, 0.05, 0.06])
    np.testing.assert_array_equal(g.t, c.t)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(HessError, match="factor"):
            scale_time(c, bad)
    with pytest.raises(HessError, match="grade"):
        with_grade(c, math.nan)


def test_intervals_match_a_hand_loop():
    t = [0.0, 1.0, 2.5, 4.0, 7.0]
    v = [0.0, 3.0, 4.5, 4.5, 0.0]
    g = [0.0, 0.02, 0.04, -0.01, 0.0]
    iv = intervals(CycleSamples("s", t, v, g, "test"))
    assert iv.n == 4
    for k in range(4):
        dt = t[k + 1] - t[k]
        assert iv.t0[k] == t[k]
        assert iv.dt[k] == dt
        assert iv.v_mean[k] == (v[k] + v[k + 1]) / 2
        assert iv.accel[k] == (v[k + 1] - v[k]) / dt
        assert iv.grade[k] == (g[k] + g[k + 1]) / 2
    # the trapezoid distance is exactly the sum of the intervals' mean speed times dt
    assert float(np.sum(iv.v_mean * iv.dt)) == pytest.approx(hand_distance(t, v), rel=1e-15)


# --------------------------------------------------------------------------- CSV variants

BODY = ["cycSecs,cycMps,cycGrade,extra", "0,0,0,a", "1,1.5,0.01,b", "2,3.25,0,c", "3,0,-0.02,d"]


@pytest.mark.parametrize("bom", [False, True], ids=["nobom", "bom"])
@pytest.mark.parametrize("eol", ["\n", "\r\n"], ids=["lf", "crlf"])
@pytest.mark.parametrize("trailing", [False, True], ids=["noeol", "eol"])
def test_bom_and_line_ends_read_identically(tmp_path, bom, eol, trailing):
    text = eol.join(BODY) + (eol if trailing else "")
    path = write(tmp_path, ("\ufeff" if bom else "") + text)
    c = read_cycle_csv(path)
    np.testing.assert_array_equal(c.t, [0, 1, 2, 3])
    np.testing.assert_array_equal(c.v, [0, 1.5, 3.25, 0])
    np.testing.assert_array_equal(c.grade, [0, 0.01, 0, -0.02])


def test_other_columns_quotes_blank_lines_and_names(tmp_path):
    path = write(tmp_path, 'x,"time", speed \n\n9,0,0\n\n8,"2",1\n,,\n', name="mine.csv")
    c = read_cycle_csv(path, time_column="time", speed_column="speed", name="custom")
    assert c.name == "custom"
    np.testing.assert_array_equal(c.t, [0, 2])
    np.testing.assert_array_equal(c.v, [0, 1])
    np.testing.assert_array_equal(c.grade, [0, 0])


def test_missing_grade_column_means_flat_unless_required(tmp_path):
    path = write(tmp_path, "cycSecs,cycMps\n0,0\n1,1\n")
    np.testing.assert_array_equal(read_cycle_csv(path).grade, [0, 0])
    np.testing.assert_array_equal(read_cycle_csv(path, grade_column=None).grade, [0, 0])
    err = the_error(path, grade_required=True)
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (1, 1)
    assert "cycGrade" in d.message and "not found" in d.message


# --------------------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    path = tmp_path / "nope.csv"
    err = the_error(path)
    assert err.diagnostics[0].span.line == 0
    assert "not found" in err.diagnostics[0].message


def test_directory_instead_of_file(tmp_path):
    err = the_error(tmp_path)
    assert "directory" in err.diagnostics[0].message


@pytest.mark.parametrize("text", ["", "\n\n", "\r\n  \r\n"], ids=["empty", "lf", "blank"])
def test_empty_file(tmp_path, text):
    err = the_error(write(tmp_path, text))
    d = err.diagnostics[0]
    assert d.span.line == 0
    assert "empty" in d.message


def test_bom_only_file_is_empty(tmp_path):
    err = the_error(write(tmp_path, b"\xef\xbb\xbf"))
    assert "empty" in err.diagnostics[0].message


def test_no_header(tmp_path):
    err = the_error(write(tmp_path, "0,0,0\n1,1,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (1, 1)
    assert "no header" in d.message


def test_header_only(tmp_path):
    err = the_error(write(tmp_path, "\ufeffcycSecs,cycMps,cycGrade\r\n"))
    d = err.diagnostics[0]
    assert d.span.line == 1
    assert "no data rows" in d.message and "at least 2 samples" in d.message


def test_single_sample(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps\n\n0,0\n"))
    d = err.diagnostics[0]
    assert d.span.line == 3
    assert "only 1 sample" in d.message and "at least 2 samples" in d.message


def test_missing_speed_column_lists_columns_and_suggests(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMpss,cycGrade\n0,0,0\n1,1,0\n"))
    assert len(err.diagnostics) == 1
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (1, 1)
    assert "cycMps" in d.message and "speed" in d.message and "not found" in d.message
    hints = " ".join(d.hints)
    assert "columns found: 'cycSecs', 'cycMpss', 'cycGrade'" in hints
    assert "did you mean 'cycMpss'" in hints


def test_both_columns_missing_are_both_reported(tmp_path):
    err = the_error(write(tmp_path, "\n\nsecs,mps\n0,0\n1,1\n"))
    messages = [d.message for d in err.diagnostics]
    assert len(messages) == 2
    assert "'cycSecs' (time)" in messages[0] and "'cycMps' (speed)" in messages[1]
    assert all(d.span.line == 3 for d in err.diagnostics)


def test_semicolon_separated_file_gets_a_hint(tmp_path):
    err = the_error(write(tmp_path, "cycSecs;cycMps\n0;0\n1;1\n"))
    hints = err.diagnostics[0].hints
    assert any("';'" in h for h in hints)
    assert not any("did you mean" in h for h in hints)


def test_duplicated_column(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps,cycSecs\n0,0,0\n1,1,1\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (1, 3)
    assert "appears 2 times" in d.message


def test_non_numeric_cell(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps,cycGrade\n0,0,0\n1,fast,0\n2,0,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (3, 2)
    assert "not a number" in d.message and "'fast'" in d.message and "cycMps" in d.message


def test_empty_cell(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps,cycGrade\n0,0,0\n1,1,\n2,0,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (3, 3)
    assert "empty cell" in d.message and "cycGrade" in d.message


def test_bad_cells_in_ignored_columns_do_not_matter(tmp_path):
    c = read_cycle_csv(write(tmp_path, "cycSecs,note,cycMps\n0,hello,0\n1,,1\n"))
    np.testing.assert_array_equal(c.v, [0, 1])


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "Infinity"])
def test_non_finite_values(tmp_path, value):
    err = the_error(write(tmp_path, f"cycSecs,cycMps,cycGrade\n0,0,0\n1,{value},0\n2,0,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (3, 2)
    assert "non-finite" in d.message and "cycMps" in d.message


def test_non_finite_time(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps\r\n0,0\r\nnan,0\r\n2,0\r\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (3, 1)
    assert "non-finite" in d.message and "cycSecs" in d.message


def test_negative_speed(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps,cycGrade\n0,0,0\n1,2,0\n2,-0.5,0\n3,0,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (4, 2)
    assert "negative speed" in d.message and "-0.5" in d.message


def test_duplicated_time(tmp_path):
    err = the_error(write(tmp_path, "cycMps,cycSecs\n0,0\n1,1\n1,1\n0,2\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (4, 2)
    assert "not strictly increasing" in d.message and "duplicated" in d.message
    assert "line 3" in d.message


def test_decreasing_time(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps\n0,0\n2,1\n1,1\n3,0\n"))
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (4, 1)
    assert "not strictly increasing" in d.message and "decreasing" in d.message


def test_many_errors_are_capped_but_counted(tmp_path):
    rows = "\n".join(f"{k},-1" for k in range(100))
    err = the_error(write(tmp_path, "cycSecs,cycMps\n" + rows + "\n"))
    assert len(err.diagnostics) == 5
    assert [d.span.line for d in err.diagnostics] == [2, 3, 4, 5, 6]
    assert "95 more negative speeds not shown (100 in all)" in err.diagnostics[-1].hints


def test_ragged_rows(tmp_path):
    err = the_error(write(tmp_path, "cycSecs,cycMps,cycGrade\n0,0,0\n1,1\n2,0,0,9\n3,0,0\n"))
    lines = [(d.span.line, d.span.column) for d in err.diagnostics]
    assert lines == [(3, 3), (4, 4)]
    assert all("ragged row" in d.message for d in err.diagnostics)
    assert "2 cells" in err.diagnostics[0].message and "3 columns" in err.diagnostics[0].message


def test_non_utf8_bytes(tmp_path):
    path = write(tmp_path, b"cycSecs,cycMps,note\n0,0,ok\n1,1,caf\xe9\n2,0,ok\n")
    err = the_error(path)
    d = err.diagnostics[0]
    assert (d.span.line, d.span.column) == (3, 3)
    assert "UTF-8" in d.message and "0xe9" in d.message
    assert any("UTF-8" in h for h in d.hints)


def test_utf16_file(tmp_path):
    path = write(tmp_path, "cycSecs,cycMps\n0,0\n1,1\n".encode("utf-16"))
    err = the_error(path)
    d = err.diagnostics[0]
    assert d.span.line == 1
    assert "UTF-16" in d.message


def test_unterminated_quote(tmp_path):
    err = the_error(write(tmp_path, 'cycSecs,cycMps\n0,0\n1,"1\n'))
    assert "malformed CSV" in err.diagnostics[0].message
    assert err.diagnostics[0].span.line >= 3


def test_sample_limit(tmp_path):
    rows = "\n".join(f"{k},1" for k in range(10))
    path = write(tmp_path, "cycSecs,cycMps\n" + rows + "\n")
    assert len(read_cycle_csv(path, max_samples=10)) == 10
    err = the_error(path, max_samples=9)
    d = err.diagnostics[0]
    assert d.span.line == 11
    assert "too many samples" in d.message and "9" in d.message


# --------------------------------------------------------------------------- property


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    v=st.lists(
        st.floats(min_value=0.0, max_value=120.0, allow_nan=False, allow_infinity=False),
        min_size=2,
        max_size=200,
    ),
    dt=st.floats(min_value=1e-3, max_value=10.0),
    crlf=st.booleans(),
    bom=st.booleans(),
)
def test_written_speeds_read_back(tmp_path, v, dt, crlf, bom):
    t = [k * dt for k in range(len(v))]
    eol = "\r\n" if crlf else "\n"
    text = (
        "cycSecs,cycMps,cycGrade"
        + eol
        + "".join(f"{tk!r},{vk!r},0{eol}" for tk, vk in zip(t, v, strict=True))
    )
    path = write(tmp_path, ("\ufeff" if bom else "") + text, name="prop.csv")
    c = read_cycle_csv(path)
    np.testing.assert_allclose(c.v, v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.t, t, rtol=0, atol=1e-12)
    assert c.distance_m == pytest.approx(hand_distance(t, v), rel=1e-12, abs=1e-12)
