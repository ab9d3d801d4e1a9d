"""Loading of vision-system detection traces.

A trace is a CSV file with the header ``time_s,lane`` and one row per product
detected by the vision system: ``time_s`` is the detection time in seconds
from the start of the recording (non-negative, sorted non-decreasing) and
``lane`` is the integer 0 or 1. Extra columns are allowed and ignored, the
column order is free, a UTF-8 byte-order mark is accepted and blank lines at
the end of the file are skipped.

Every malformed file is refused with a :class:`TraceError` whose message names
the file and, where it applies, the 1-based line number in the file (the
header is line 1) and the column.

Two sets of seven traces ship as package data: ``packline/data/validation`` (the
judged set, ``scenario_<n>.csv``) and ``packline/data/stoppages`` (the stop set of
2026-12-17, ``stoppage_<n>.csv``: inflow stops and a start-up in every trace, judged on
its own, never mixed into the validation set's constraints).
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.resources
import io
import math
import os
import pathlib
import re
from collections.abc import Iterator

import numpy as np

TIME_COLUMN = "time_s"
LANE_COLUMN = "lane"
LANES = ("0", "1")  # the reference machine's lanes (a machine of n lanes: "0" .. str(n - 1))

_DECIMAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_SCENARIO = re.compile(r"[a-z]+_(\d+)")
# Packaged trace sets: folder under packline/data -> what it is.
SUITES = {
    "validation": "the judged validation traces (no stoppage)",
    "stoppages": "the stop set: one-lane stops of 4-15 s, a 20-s stop of both lanes, a start-up "
    "from zero, each with its catch-up (judged on its own)",
}


class TraceError(ValueError):
    """A trace file that cannot be read or does not follow the trace format.

    Attributes:
        path: The file, as given to :func:`load_trace`.
        reason: What is wrong, without the location.
        line: 1-based line number in the file (header is line 1), if any.
        column: Name of the offending column, if any.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        reason: str,
        *,
        line: int | None = None,
        column: str | None = None,
    ) -> None:
        self.path = os.fspath(path)
        self.reason = reason
        self.line = line
        self.column = column
        where = self.path
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column '{column}'"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):
        """Support pickling despite the keyword-only constructor."""
        kwargs = {"line": self.line, "column": self.column}
        return (_rebuild_trace_error, (self.path, self.reason, kwargs))


def _rebuild_trace_error(path: str, reason: str, kwargs: dict) -> TraceError:
    return TraceError(path, reason, **kwargs)


@dataclasses.dataclass(frozen=True, eq=False)
class Trace:
    """Detections of one recording, in time order.

    The arrays are stored read-only. Equality is identity (comparing arrays
    element-wise is left to the caller).

    Attributes:
        name: File stem, e.g. ``"scenario_1"``.
        path: Path of the file the trace was read from.
        times_s: float64 ``[N]`` detection times in seconds, sorted.
        lanes: int32 ``[N]`` lane of each detection, 0 .. n_lanes - 1.
    """

    name: str
    path: str
    times_s: np.ndarray
    lanes: np.ndarray

    def __post_init__(self) -> None:
        times = np.array(self.times_s, dtype=np.float64)
        lanes = np.array(self.lanes, dtype=np.int32)
        if times.ndim != 1 or times.shape != lanes.shape:
            raise ValueError(
                f"times_s and lanes must be 1-D of equal length, got {times.shape} "
                f"and {lanes.shape}"
            )
        times.flags.writeable = False
        lanes.flags.writeable = False
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "lanes", lanes)

    @property
    def duration_s(self) -> float:
        """Last detection time rounded up to the whole second (0.0 if empty)."""
        if len(self.times_s) == 0:
            return 0.0
        return float(math.ceil(self.times_s[-1]))

    def __len__(self) -> int:
        """Number of detections."""
        return len(self.times_s)


def _read_text(path: str | os.PathLike) -> str:
    """Reads the whole file as UTF-8, dropping a byte-order mark."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            return f.read()
    except OSError as e:
        raise TraceError(path, f"cannot read file ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise TraceError(path, f"not valid UTF-8 text ({e.reason})") from e


def _csv_rows(path: str | os.PathLike, text: str) -> Iterator[tuple[int, list[str]]]:
    """Yields ``(line_number, fields)`` for every non-blank row.

    Blank lines are only allowed at the end of the file.
    """
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    blank_line = None
    try:
        for row in reader:
            if not row or (len(row) == 1 and not row[0].strip()):
                blank_line = blank_line or reader.line_num
                continue
            if blank_line is not None:
                raise TraceError(path, "blank line before the end of the file", line=blank_line)
            yield reader.line_num, row
    except csv.Error as e:
        raise TraceError(path, f"malformed CSV ({e})", line=reader.line_num) from e


def _column_indices(path: str | os.PathLike, header: list[str] | None) -> tuple[int, int]:
    """Finds the ``time_s`` and ``lane`` columns in the header row."""
    if header is None:
        raise TraceError(path, f"empty file: missing header '{TIME_COLUMN},{LANE_COLUMN}'")
    names = [name.strip() for name in header]
    indices = []
    for column in (TIME_COLUMN, LANE_COLUMN):
        count = names.count(column)
        if count != 1:
            problem = "missing" if count == 0 else "duplicated"
            raise TraceError(path, f"{problem} column in header {header!r}", line=1, column=column)
        indices.append(names.index(column))
    return indices[0], indices[1]


def _parse_float(path: str | os.PathLike, text: str, line: int, column: str) -> float:
    """Parses a finite decimal number, refusing NaN, infinities and non-numbers."""
    text = text.strip()
    if not _DECIMAL.fullmatch(text):
        try:
            value = float(text)
        except ValueError:
            value = None
        if value is None or math.isfinite(value):
            raise TraceError(path, f"not a number: {text!r}", line=line, column=column)
        raise TraceError(path, f"NaN or infinite value {text!r}", line=line, column=column)
    value = float(text)
    if not math.isfinite(value):
        raise TraceError(path, f"value {text!r} overflows to infinity", line=line, column=column)
    return value


def _parse_time(path: str | os.PathLike, text: str, line: int, previous: float) -> float:
    """Parses a detection time that is non-negative and not before ``previous``."""
    value = _parse_float(path, text, line, TIME_COLUMN)
    if value < 0.0:
        raise TraceError(path, f"negative time {value!r}", line=line, column=TIME_COLUMN)
    if value < previous:
        raise TraceError(
            path,
            f"time {value!r} is before the previous row's {previous!r} (rows must be sorted)",
            line=line,
            column=TIME_COLUMN,
        )
    return value + 0.0  # normalises -0.0 to 0.0


def _lane_names(n_lanes: int) -> str:
    return "0 or 1" if n_lanes == 2 else ("0" if n_lanes == 1 else f"0 .. {n_lanes - 1}")


def _parse_lane(path: str | os.PathLike, text: str, line: int, n_lanes: int = 2) -> int:
    """Parses a lane, which must be written exactly as an integer 0 .. n_lanes - 1."""
    text = text.strip()
    if text in tuple(str(i) for i in range(n_lanes)):
        return int(text)
    value = _parse_float(path, text, line, LANE_COLUMN)
    names = _lane_names(n_lanes)
    if value.is_integer() and 0 <= value < n_lanes:
        reason = f"lane must be written as the integer {names}, got {text!r}"
    else:
        reason = f"lane must be {names}, got {text!r}"
    raise TraceError(path, reason, line=line, column=LANE_COLUMN)


def load_trace(path: str | os.PathLike, n_lanes: int = 2) -> Trace:
    """Reads and validates one trace CSV file.

    Args:
        path: The CSV file.
        n_lanes: the machine's lanes (a row's lane must be 0 .. n_lanes - 1).

    Returns:
        The trace, named after the file stem.

    Raises:
        TraceError: If the file cannot be read or breaks the trace format; the
            message names the file, and the line and column where they apply.
    """
    rows = _csv_rows(path, _read_text(path))
    header_line, header = next(rows, (1, None))
    if header_line != 1:
        raise TraceError(path, "blank line before the header", line=1)
    time_index, lane_index = _column_indices(path, header)
    times: list[float] = []
    lanes: list[int] = []
    for line, row in rows:
        if len(row) != len(header):
            raise TraceError(
                path, f"expected {len(header)} fields like the header, got {len(row)}", line=line
            )
        previous = times[-1] if times else 0.0
        times.append(_parse_time(path, row[time_index], line, previous))
        lanes.append(_parse_lane(path, row[lane_index], line, n_lanes))
    if not times:
        raise TraceError(path, "no data rows after the header")
    name = pathlib.PurePath(os.fspath(path)).stem
    return Trace(name=name, path=os.fspath(path), times_s=np.array(times), lanes=np.array(lanes))


def suite_folder(suite: str, machine: str = "reference"):
    """The package-data folder of a machine's trace set.

    The reference's sets are ``packline/data/<suite>/`` (recorded-style); another
    shipped machine's are ``packline/data/machines/<machine>/<suite>/`` (made by
    ``packline.tracegen --generator`` with seeds fixed before any training).
    """
    data = importlib.resources.files("packline") / "data"
    return data / suite if machine == "reference" else data / "machines" / machine / suite


def suite_trace_paths(suite: str = "validation", machine: str = "reference") -> list[pathlib.Path]:
    """Lists a packaged trace set, sorted by trace number.

    Args:
        suite: a key of :data:`SUITES` (``validation`` or ``stoppages``).
        machine: whose set (a shipped machine's name; see :func:`suite_folder`).

    Returns:
        Paths of ``<suite folder>/<name>_<n>.csv``, by ascending ``n``.

    Raises:
        ValueError: for an unknown suite.
        FileNotFoundError: If the package data is missing or not on a file system.
    """
    if suite not in SUITES:
        raise ValueError(f"unknown trace set {suite!r}: use one of {', '.join(SUITES)}")
    folder = suite_folder(suite, machine)
    found = []
    for entry in folder.iterdir() if folder.is_dir() else ():
        match = _SCENARIO.fullmatch(pathlib.PurePath(entry.name).stem)
        if match and entry.name.endswith(".csv"):
            if not isinstance(entry, pathlib.Path):
                raise FileNotFoundError(f"{suite} trace {entry} is not on a file system")
            found.append((int(match.group(1)), entry))
    if not found:
        raise FileNotFoundError(f"no {suite} traces of machine {machine!r} in {folder}")
    return [entry for _, entry in sorted(found)]


def load_suite(
    suite: str = "validation", machine: str = "reference", n_lanes: int = 2
) -> list[Trace]:
    """Loads a packaged trace set (see :func:`suite_trace_paths`) of ``n_lanes`` lanes."""
    return [load_trace(path, n_lanes) for path in suite_trace_paths(suite, machine)]


def validation_trace_paths() -> list[pathlib.Path]:
    """Lists the packaged validation traces, sorted by scenario number.

    Returns:
        Paths of ``packline/data/validation/scenario_<n>.csv``, by ascending ``n``.

    Raises:
        FileNotFoundError: If the package data is missing or not on a file system.
    """
    return suite_trace_paths("validation")


def load_validation_traces() -> list[Trace]:
    """Loads the packaged validation traces, sorted by scenario number.

    Returns:
        One :class:`Trace` per file of :func:`validation_trace_paths`.
    """
    return load_suite("validation")
