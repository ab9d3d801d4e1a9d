"""Tests for packline.traces: the trace CSV loader and the packaged validation traces."""

from __future__ import annotations

import pathlib
import pickle

import numpy as np
import pytest

from packline.traces import (
    Trace,
    TraceError,
    load_trace,
    load_validation_traces,
    validation_trace_paths,
)

EXPECTED_DURATIONS_S = [600.0, 660.0, 540.0, 720.0, 630.0, 600.0, 780.0]


def _write(tmp_path: pathlib.Path, text: str, name: str = "trace.csv") -> pathlib.Path:
    """Writes ``text`` byte for byte (no newline translation) and returns the path."""
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8"))
    return path


def _refused(path: pathlib.Path, line: int | None, column: str | None) -> TraceError:
    """Loads ``path``, expecting a TraceError that names the file, line and column."""
    with pytest.raises(TraceError) as info:
        load_trace(path)
    message = str(info.value)
    assert str(path) in message
    assert info.value.line == line
    assert info.value.column == column
    if line is not None:
        assert f"line {line}" in message
    if column is not None:
        assert f"'{column}'" in message
    return info.value


# --- refusals ---------------------------------------------------------------------------


def test_missing_file(tmp_path):
    error = _refused(tmp_path / "absent.csv", None, None)
    assert "cannot read" in str(error)


def test_directory_is_unreadable(tmp_path):
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    _refused(folder, None, None)


def test_not_utf8(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"time_s,lane\n0.5,0\xe9\n")
    assert "UTF-8" in str(_refused(path, None, None))


def test_empty_file(tmp_path):
    assert "missing header" in str(_refused(_write(tmp_path, ""), None, None))


@pytest.mark.parametrize(
    ("header", "missing"),
    [("lane", "time_s"), ("time_s", "lane"), ("t,lane", "time_s"), ("time_s,Lane", "lane")],
)
def test_missing_column(tmp_path, header, missing):
    error = _refused(_write(tmp_path, f"{header}\n1,0\n"), 1, missing)
    assert "missing column" in str(error)


def test_header_absent_data_first(tmp_path):
    """A file whose first line is data has no ``time_s`` column."""
    _refused(_write(tmp_path, "0.1,0\n0.2,1\n"), 1, "time_s")


def test_duplicated_column(tmp_path):
    error = _refused(_write(tmp_path, "time_s,lane,lane\n0.1,0,1\n"), 1, "lane")
    assert "duplicated" in str(error)


@pytest.mark.parametrize("row", ["0.2", "0.2,1,7", "0.2,1,"])
def test_wrong_field_count(tmp_path, row):
    error = _refused(_write(tmp_path, f"time_s,lane\n0.1,0\n{row}\n"), 3, None)
    assert "fields" in str(error)


@pytest.mark.parametrize("value", ["abc", "", "1_0", "0x10", "1,5"])
def test_time_not_a_number(tmp_path, value):
    text = f'time_s,lane\n0.1,0\n0.2,1\n"{value}",0\n'
    assert "not a number" in str(_refused(_write(tmp_path, text), 4, "time_s"))


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "Infinity"])
def test_time_nan_or_infinite(tmp_path, value):
    text = f"time_s,lane\n0.1,0\n{value},1\n"
    assert "NaN or infinite" in str(_refused(_write(tmp_path, text), 3, "time_s"))


def test_time_overflowing_to_infinity(tmp_path):
    text = "time_s,lane\n0.1,0\n1e400,1\n"
    assert "infinity" in str(_refused(_write(tmp_path, text), 3, "time_s"))


def test_negative_time(tmp_path):
    text = "time_s,lane\n-0.001,0\n0.2,1\n"
    assert "negative" in str(_refused(_write(tmp_path, text), 2, "time_s"))


def test_unsorted_time(tmp_path):
    text = "time_s,lane\n0.1,0\n0.3,1\n0.3,0\n0.299,1\n"
    error = _refused(_write(tmp_path, text), 5, "time_s")
    assert "sorted" in str(error)
    assert "0.3" in str(error)


@pytest.mark.parametrize("value", ["2", "-1", "0.5", "abc", "", "nan", "inf", "1e400"])
def test_lane_not_0_or_1(tmp_path, value):
    text = f"time_s,lane\n0.1,0\n0.2,{value}\n"
    _refused(_write(tmp_path, text), 3, "lane")


@pytest.mark.parametrize("value", ["1.0", "0.0", "1e0", "+1", "-0", "01"])
def test_lane_integral_but_not_plain_integer(tmp_path, value):
    text = f"time_s,lane\n0.1,0\n0.2,{value}\n"
    error = _refused(_write(tmp_path, text), 3, "lane")
    assert "written as the integer 0 or 1" in str(error)


@pytest.mark.parametrize("text", ["time_s,lane\n", "time_s,lane", "time_s,lane\r\n\r\n\n"])
def test_header_without_data_rows(tmp_path, text):
    assert "no data rows" in str(_refused(_write(tmp_path, text), None, None))


def test_blank_line_between_rows(tmp_path):
    text = "time_s,lane\n0.1,0\n\n0.2,1\n"
    assert "blank line" in str(_refused(_write(tmp_path, text), 3, None))


def test_blank_line_before_header(tmp_path):
    text = "\ntime_s,lane\n0.1,0\n"
    assert "blank line" in str(_refused(_write(tmp_path, text), 1, None))


def test_malformed_quoting(tmp_path):
    text = 'time_s,lane\n0.1,0\n"0.2"x,1\n'
    assert "malformed CSV" in str(_refused(_write(tmp_path, text), 3, None))


def test_line_numbers_follow_file_lines_with_crlf(tmp_path):
    text = "time_s,lane\r\n0.1,0\r\n0.2,0\r\n0.3,1\r\n0.4,3\r\n"
    _refused(_write(tmp_path, text), 5, "lane")


def test_error_names_file_given_as_string(tmp_path):
    path = _write(tmp_path, "time_s,lane\n0.1,2\n", name="my_trace.csv")
    with pytest.raises(TraceError, match="my_trace.csv, line 2, column 'lane'"):
        load_trace(str(path))


def test_trace_error_is_value_error_and_pickles(tmp_path):
    error = TraceError(tmp_path / "x.csv", "bad", line=3, column="lane")
    assert isinstance(error, ValueError)
    copy = pickle.loads(pickle.dumps(error))
    assert str(copy) == str(error)
    assert (copy.path, copy.line, copy.column) == (error.path, 3, "lane")


# --- accepted traces --------------------------------------------------------------------


def test_round_trip_preserves_times_and_lanes(tmp_path):
    times = ["0", "0.189", "0.393", "0.393", "1.5", "599.678", "600"]
    lanes = ["1", "0", "1", "1", "0", "0", "1"]
    rows = "".join(f"{t},{lane}\n" for t, lane in zip(times, lanes, strict=True))
    trace = load_trace(_write(tmp_path, "time_s,lane\n" + rows, name="hand.csv"))
    assert trace.name == "hand"
    assert trace.path == str(tmp_path / "hand.csv")
    assert len(trace) == len(times)
    assert trace.times_s.dtype == np.float64
    assert trace.lanes.dtype == np.int32
    assert trace.times_s.tolist() == [float(t) for t in times]
    assert trace.lanes.tolist() == [int(lane) for lane in lanes]
    assert trace.duration_s == 600.0


def test_bom_extra_columns_reordered_whitespace_and_blank_tail(tmp_path):
    text = "\ufefflane, time_s ,camera\r\n1,0.250,a\r\n0, 0.5,b\r\n\r\n\r\n"
    trace = load_trace(_write(tmp_path, text))
    assert trace.times_s.tolist() == [0.25, 0.5]
    assert trace.lanes.tolist() == [1, 0]


def test_single_row_and_quoted_fields(tmp_path):
    trace = load_trace(_write(tmp_path, 'time_s,lane\n"12.001","0"'))
    assert trace.times_s.tolist() == [12.001]
    assert trace.lanes.tolist() == [0]
    assert trace.duration_s == 13.0


@pytest.mark.parametrize(("last", "duration"), [("599.678", 600.0), ("600.0", 600.0), ("0", 0.0)])
def test_duration_rounds_up_to_whole_second(tmp_path, last, duration):
    trace = load_trace(_write(tmp_path, f"time_s,lane\n0,0\n{last},1\n"))
    assert trace.duration_s == duration
    assert isinstance(trace.duration_s, float)


def test_trace_arrays_are_read_only(tmp_path):
    trace = load_trace(_write(tmp_path, "time_s,lane\n0.1,0\n0.2,1\n"))
    with pytest.raises(ValueError):
        trace.times_s[0] = 5.0
    with pytest.raises(ValueError):
        trace.lanes[0] = 1


def test_trace_rejects_mismatched_arrays():
    with pytest.raises(ValueError, match="equal length"):
        Trace(name="x", path="x.csv", times_s=np.zeros(3), lanes=np.zeros(2))


# --- packaged validation traces ---------------------------------------------------------


def test_validation_trace_paths_sorted_by_scenario():
    paths = validation_trace_paths()
    assert [p.name for p in paths] == [f"scenario_{i}.csv" for i in range(1, 8)]
    assert all(isinstance(p, pathlib.Path) and p.is_file() for p in paths)


def test_validation_traces_load_with_expected_sizes_and_durations():
    traces = load_validation_traces()
    assert [t.name for t in traces] == [f"scenario_{i}" for i in range(1, 8)]
    for trace in traces:
        lines = pathlib.Path(trace.path).read_text(encoding="utf-8").splitlines()
        data_lines = [line for line in lines[1:] if line.strip()]
        assert len(trace) == len(data_lines), trace.name
        assert np.all(np.diff(trace.times_s) >= 0.0), trace.name
        assert set(np.unique(trace.lanes).tolist()) <= {0, 1}, trace.name
    assert [t.duration_s for t in traces] == EXPECTED_DURATIONS_S
