"""The log of a run (``eval.run --log DIR``) and the speed profile it replays.

Per trace ``NAME`` a run writes three files:

* ``NAME.detections.csv`` (``time_s,lane``): every product the vision detected,
  the warm-up's included (negative times; they are tagged and left out of every
  metric). The traces' own format, at whole ticks.
* ``NAME.profile.csv`` (``step,time_s,action,command_m_per_s,executing_m_per_s,
  speed_m_per_s``): one row per control step k from the warm-up's first: the
  controller's action at k (raw, before the env clips it; in the warm-up the action
  of its speed), the speed commanded at k (it executes at k + d, d = (gamma +
  delta) / dk), the command executing in [k, k + 1) (the drive ramps towards it at
  a_drive, then holds) and the executed speed at the instant k.
* ``NAME.run.json``: the run's options and Table I metrics (a row of ``--json``).

``--controller profile:NAME.profile.csv`` replays the actions of k >= 0 open-loop,
with the delays of the ``run.json`` beside it: the same run, bit for bit.
Numbers are written as the shortest decimal that reads back as the same float32.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from packline import env
from packline.config import EnvConfig

PROFILE_COLUMNS = (
    "step", "time_s", "action", "command_m_per_s", "executing_m_per_s", "speed_m_per_s",
)  # fmt: skip


class ProfileError(ValueError):
    """A speed profile that cannot be replayed (names the file and the row)."""


def _f32(x) -> str:
    """Shortest text that reads back as the same float32."""
    return repr(float(np.float32(x)))


def detection_ticks(log: dict) -> tuple[np.ndarray, np.ndarray]:
    """Tick and lane of every detection of a run log, warm-up first, sorted.

    Args:
        log: ``eval.replay.RunResult.log``: ``detections`` int [n, T, 2] and
            ``warmup["detections"]`` int [W, T, 2].

    Returns:
        (ticks, lanes): int64 [P] each; tick 0 is t = 0, the warm-up's are negative.
    """
    warm, run = log["warmup"]["detections"], log["detections"]
    both = np.concatenate([warm, run], axis=0)  # [W + n, T, 2]
    w, t = warm.shape[0], both.shape[1]
    steps, sub, lanes = np.nonzero(both)
    if np.any(both > 1):
        raise ValueError("more than one detection per tick and lane in a run log")
    ticks = (steps - w) * t + sub
    order = np.lexsort((lanes, ticks))
    return ticks[order], lanes[order]


def write_detections(path: Path, log: dict, dt: float) -> Path:
    """``time_s,lane`` of every detection of ``log`` (see :func:`detection_ticks`)."""
    ticks, lanes = detection_ticks(log)
    with open(path, "w", newline="") as f:
        f.write("time_s,lane\n")
        f.writelines(f"{tk * dt:.6f},{ln}\n" for tk, ln in zip(ticks, lanes))
    return path


def write_profile(path: Path, log: dict, control_s: float, action_of_speed) -> Path:
    """The speed profile of ``log``, warm-up rows first (see the module docstring).

    Args:
        path: CSV file to write.
        log: a run log (``eval.replay.RunResult.log``).
        control_s: the control step dk [s].
        action_of_speed: maps a speed [m/s] to its action (the warm-up's rows).
    """
    warm = log["warmup"]
    w = len(warm["executing"])
    rows = []
    for i in range(w):  # the warm-up commands and executes its matched speed
        v = warm["executing"][i]
        rows.append((i - w, _f32(action_of_speed(v)), _f32(v), _f32(v), _f32(warm["speed"][i])))
    for k in range(len(log["action"])):
        rows.append(
            (
                k,
                _f32(log["action"][k]),
                _f32(log["command"][k]),
                _f32(log["executing"][k]),
                _f32(log["speed_at_k"][k]),
            )
        )
    with open(path, "w", newline="") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow(PROFILE_COLUMNS)
        for k, *rest in rows:
            out.writerow([k, f"{k * control_s:g}", *rest])
    return path


def write_run_log(folder: Path, row: dict, log: dict, params, action_of_speed) -> list[Path]:
    """The three files of one trace's run in ``folder`` (made if missing)."""
    folder.mkdir(parents=True, exist_ok=True)
    name = row["name"]
    cfg = params.cfg
    meta = folder / f"{name}.run.json"
    meta.write_text(json.dumps(row, indent=2))
    return [
        write_detections(folder / f"{name}.detections.csv", log, cfg.dt),
        write_profile(folder / f"{name}.profile.csv", log, cfg.control_s, action_of_speed),
        meta,
    ]


def write_run_logs(
    folder: Path,
    rows: list[dict],
    logs: list[dict],
    dt: float,
    warmup_s: float,
    machine: str = "reference",
):
    """The run log of every replayed trace (:func:`write_run_log`), on ``machine`` (a file
    or shipped name) at tick ``dt`` and warm-up ``warmup_s`` (its speed limits map speeds
    to actions)."""
    params = env.make_params(EnvConfig(dt=dt, warmup_s=warmup_s), machine=machine)
    for row, log in zip(rows, logs):
        write_run_log(folder, row, log, params, lambda v: env.action_of_speed(v, params))


@dataclasses.dataclass(frozen=True)
class Profile:
    """The actions of a profile from t = 0, and the run options it was made with.

    Attributes:
        path: the CSV read.
        values: float32 [n] the action (or, for a profile of speeds alone, the
            commanded speed in m/s) of each control step k = 0 .. n-1.
        is_speed: whether ``values`` are speeds (the file has no ``action`` column).
        options: the ``run.json`` beside it (``{}`` when there is none).
    """

    path: Path
    values: np.ndarray
    is_speed: bool
    options: dict


def _rows(path: Path) -> list[dict]:
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            names = set(reader.fieldnames or ())
            if "step" not in names or not names & {"action", "command_m_per_s"}:
                raise ProfileError(
                    f"{path}: needs a column step and a column action or command_m_per_s, "
                    f"has {', '.join(sorted(names)) or 'none'}"
                )
            return list(reader)
    except OSError as err:
        raise ProfileError(f"profile {path}: {err.strerror}") from None


def read_profile(path: str | Path) -> Profile:
    """Read a speed profile written by :func:`write_profile`, or by hand (``step,action``
    or ``step,command_m_per_s``).

    Rows with step < 0 (the warm-up's) are skipped; the steps from 0 must be
    consecutive. The ``action`` column is read when there is one (exact: the env
    maps it to a speed as it did in the run); a non-finite or out-of-range action
    is kept, and the env counts it as it did in the run.

    Raises:
        ProfileError: a missing file or column, a bad number (with its line), or
            steps that do not run 0, 1, 2, ...
    """
    path = Path(path)
    rows = _rows(path)
    column = "action" if rows and "action" in rows[0] else "command_m_per_s"
    values, expect = [], 0
    for line, r in enumerate(rows, start=2):
        try:
            step, value = int(r["step"]), float(r[column])
        except (TypeError, ValueError):
            raise ProfileError(f"{path}, line {line}: bad step or {column}") from None
        if step < 0:
            continue
        if step != expect:
            raise ProfileError(f"{path}, line {line}: step {step}, expected {expect}")
        values.append(value)
        expect += 1
    if not values:
        raise ProfileError(f"{path}: no control step at or after t = 0")
    meta = path.with_name(path.name.removesuffix(".profile.csv") + ".run.json")
    options = json.loads(meta.read_text()) if meta.is_file() else {}
    return Profile(path, np.asarray(values, np.float32), column != "action", options)
