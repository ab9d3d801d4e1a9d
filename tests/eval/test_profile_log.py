"""The run log (eval.run --log) and the open-loop replay of its profile (profile:FILE).

A profile with the planned delay (delta 8) replays exactly too: the bound's profile in
tests/eval/test_profile_search.py.
"""

import csv
import json

import numpy as np
import pytest

from eval import controller_specs as ec
from eval import profile_log, replay
from eval import run as er
from packline import traces as tr
from packline.config import EnvConfig


@pytest.fixture(scope="module")
def short_trace(tmp_path_factory):
    """The first 80 s of validation scenario 1, as a trace file."""
    rows = tr.load_suite("validation")[0]
    keep = rows.times_s < 80.0
    path = tmp_path_factory.mktemp("trace") / "short.csv"
    with open(path, "w") as f:
        f.write("time_s,lane\n")
        f.writelines(f"{t:.3f},{ln}\n" for t, ln in zip(rows.times_s[keep], rows.lanes[keep]))
    return path


def _run(trace, controller, warmup_s: float = EnvConfig.warmup_s):
    opts = replay.ReplayOptions(warmup_s=warmup_s)
    ev = replay.evaluate(ec.parse(controller), [tr.load_trace(trace)], opts)
    return ev.rows[0], ev.logs[0], opts


@pytest.fixture(scope="module")
def baseline_log(tmp_path_factory, short_trace):
    """The baseline's run of the short trace after a 20-s warm-up, and its log folder."""
    folder = tmp_path_factory.mktemp("log")
    row, log, opts = _run(short_trace, "baseline", 20.0)
    profile_log.write_run_logs(folder, [row], [log], opts.dt, opts.warmup_s)
    return row, log, opts, folder


def _same_run(a: dict, b: dict) -> None:
    skip = {"controller", "ms_per_sim_s"}
    assert {k: v for k, v in a.items() if k not in skip} == {
        k: v for k, v in b.items() if k not in skip
    }


def test_logged_profile_replays_the_baseline_exactly(short_trace, baseline_log):
    row, _, _, folder = baseline_log
    again, _, _ = _run(short_trace, f"profile:{folder / 'short.profile.csv'}", 20.0)
    assert again["delta_s"] == row["delta_s"] == 0.0  # the delays of the run.json beside it
    _same_run(again, row)
    assert row["products_replanned"] > 0  # a run whose speed changes moved planned places


def test_log_holds_every_detection_warmup_included(short_trace, baseline_log):
    row, log, args, folder = baseline_log
    with open(folder / "short.detections.csv") as f:
        det = np.array(
            [(round(float(r["time_s"]) / args.dt), int(r["lane"])) for r in csv.DictReader(f)]
        )
    trace = tr.load_trace(str(short_trace))
    run = det[:, 0] >= 0
    want = np.stack([np.round(trace.times_s / args.dt).astype(int), trace.lanes], axis=1)
    want = want[np.lexsort((want[:, 1], want[:, 0]))]
    np.testing.assert_array_equal(det[run], want)  # the trace, tick for tick
    assert det[:, 0].min() >= -20 / args.dt and (~run).sum() > 60  # ~2 per s of 20-s warm-up
    meta = json.loads((folder / "short.run.json").read_text())
    assert meta["products_detected"] == int(run.sum()) and meta["warmup_s"] == 20
    with open(folder / "short.profile.csv") as f:
        prof = list(csv.DictReader(f))
    assert [int(r["step"]) for r in prof] == list(range(-20, len(log["action"])))
    # Executing at k is the command of k - d (d = 1 s for the baseline, delta 0).
    assert [r["executing_m_per_s"] for r in prof[21:]] == [
        r["command_m_per_s"] for r in prof[20:-1]
    ]


def test_short_or_bad_profiles_are_refused(tmp_path, short_trace, capsys):
    bad = tmp_path / "bad.profile.csv"
    bad.write_text("step,action\n0,0.1\n2,0.1\n")
    with pytest.raises(ValueError, match="line 3: step 2, expected 1"):
        ec.parse(f"profile:{bad}")
    bad.write_text("step,speed\n0,0.1\n")
    with pytest.raises(ValueError, match="needs a column"):
        ec.parse(f"profile:{bad}")
    with pytest.raises(ValueError, match="not found|No such file"):
        ec.parse(f"profile:{tmp_path / 'none.csv'}")
    short = tmp_path / "short.profile.csv"
    short.write_text("step,command_m_per_s\n-1,0.14\n0,0.14\n1,0.14\n")
    prof = profile_log.read_profile(short)
    assert prof.is_speed and prof.values.tolist() == pytest.approx([0.14, 0.14])
    code = er.main(["--controller", f"profile:{short}", "--trace", str(short_trace)])
    assert code == 2 and "holds 2 control steps" in capsys.readouterr().err
