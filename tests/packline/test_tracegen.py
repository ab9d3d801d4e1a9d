"""Hand-built traces: rate, irregularity, headway, and a stoppage that moves products only."""

import dataclasses
import re

import numpy as np
import pytest

from packline import tracegen as tg
from packline import traces as tr


def _lane(trace, lane):
    return trace.times_s[trace.lanes == lane]


def test_steady_trace_has_the_asked_rate_cv_and_headway():
    spec = tg.TraceSpec(rate_per_min=127.5, cv=0.24, duration_s=1800.0)
    trace = tg.make_trace(3, spec)
    assert trace.name == "stop0s_seed3"
    assert np.all(np.diff(trace.times_s) >= 0)
    for lane in (0, 1):
        gaps = np.diff(_lane(trace, lane))
        assert gaps.min() >= 0.34 - 1e-9
        assert 60.0 / gaps.mean() == pytest.approx(127.5, rel=0.03)
        assert gaps.std() / gaps.mean() == pytest.approx(0.24, abs=0.02)
    # whole milliseconds
    assert np.allclose(trace.times_s * 1000.0, np.rint(trace.times_s * 1000.0))


def test_a_regular_stream_has_equal_gaps():
    trace = tg.make_trace(0, tg.TraceSpec(rate_per_min=120.0, cv=0.0, duration_s=60.0))
    gaps = np.diff(_lane(trace, 1))
    assert np.all(gaps == pytest.approx(0.5))


@pytest.mark.parametrize("catchup", [0.0, 1.15])
def test_a_stoppage_holds_one_lane_then_catches_up(catchup):
    base = tg.TraceSpec(duration_s=420.0, stop_at_s=240.0, stop_lane=0, catchup=catchup)
    steady = tg.make_trace(1, base)
    stopped = tg.make_trace(1, dataclasses.replace(base, stop_s=8.0))
    a0, b0 = _lane(steady, 0), _lane(stopped, 0)
    assert len(a0) == len(b0)  # nothing dropped
    assert not np.any((b0 >= 240.0) & (b0 < 248.0))  # nothing detected while stopped
    assert np.array_equal(_lane(steady, 1), _lane(stopped, 1))  # the other lane untouched
    assert np.array_equal(a0[a0 < 240.0], b0[b0 < 240.0])
    moved = np.flatnonzero(a0 != b0)
    first, last = moved[0], moved[-1]
    assert b0[first] == pytest.approx(248.0)
    surge = np.diff(b0[first : last + 1])
    if catchup == 0:
        assert np.allclose(surge, 0.34)  # the held products follow at the headway
    else:
        gaps_ms = np.rint(np.diff(a0[first : last + 1]) * 1000)
        want = np.maximum(0.34, np.floor(gaps_ms / catchup) / 1000)
        assert np.allclose(surge, want)  # ... or their own gaps shortened
        surplus = np.sum((b0 >= 248.0) & (b0 < 278.0)) - np.sum((a0 >= 248.0) & (a0 < 278.0))
        assert 6 <= surplus <= 12  # like the validation traces' 8-10 in 30 s
    assert len(moved) > 8 * 127.5 / 60  # the surge outlasts the stoppage
    assert np.array_equal(a0[last + 1 :], b0[last + 1 :])  # caught up
    assert np.diff(b0).min() >= 0.34 - 1e-9


def test_same_seed_same_trace_and_the_csv_round_trips(tmp_path):
    spec = tg.TraceSpec(stop_s=5.0)
    a, b = tg.make_trace(7, spec), tg.make_trace(7, spec)
    assert np.array_equal(a.times_s, b.times_s) and np.array_equal(a.lanes, b.lanes)
    assert not np.array_equal(a.times_s, tg.make_trace(8, spec).times_s)
    back = tr.load_trace(tg.write_trace(a, tmp_path / "x" / "t.csv"))
    assert np.array_equal(back.times_s, a.times_s) and np.array_equal(back.lanes, a.lanes)


@pytest.mark.parametrize(
    "field, value, needle",
    [
        ("cv", 0.4, "cv must be in [0, 0.2"),
        ("cv", -0.1, "cv must be"),
        ("rate_per_min", 200.0, "rate_per_min must be in (0, 176.5)"),
        ("rate_per_min", 0.0, "rate_per_min"),
        ("stop_lane", 2, "stop_lane"),
        ("stop_at_s", 415.0, "must lie inside the trace"),
        ("stop_s", -1.0, "must lie inside"),
        ("stop_s", float("nan"), "must lie inside"),
        ("duration_s", 0.0, "duration_s"),
        ("headway_s", 0.0, "headway_s"),
        ("catchup", 0.9, "catchup must be 0"),
    ],
)
def test_impossible_specs_are_refused(field, value, needle):
    spec = tg.TraceSpec(**{"stop_s": 8.0, field: value})
    with pytest.raises(ValueError, match=re.escape(needle)):
        tg.make_trace(0, spec)


def test_cli_writes_one_folder_per_stoppage_length(tmp_path, capsys):
    out = tmp_path / "t"
    argv = ["--out", str(out), "--stop-s", "0,4", "--seeds", "2", "--duration", "300"]
    assert tg.main([*argv, "--stop-at", "100"]) == 0
    assert "stop_4s: 2 traces" in capsys.readouterr().out
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.csv"))
    assert files == [
        "stop_0s/stop0s_seed0.csv",
        "stop_0s/stop0s_seed1.csv",
        "stop_4s/stop4s_seed0.csv",
        "stop_4s/stop4s_seed1.csv",
    ]
    assert tg.main([*argv, "--stop-at", "299"]) == 2
    assert "must lie inside the trace" in capsys.readouterr().err
    assert tg.main(["--out", str(out), "--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err
    assert tg.main(["--out", str(out), "--stop-s", ","]) == 2
    assert "--stop-s name a length" in capsys.readouterr().err


def test_generator_traces_are_the_generators_scenarios_and_round_trip(tmp_path, capsys):
    import jax

    from packline import env
    from packline import scenarios as sc

    out = tmp_path / "g"
    assert tg.main(["--out", str(out), "--generator", "7", "--durations", "40,30"]) == 0
    assert (
        "2 validation-kind generator traces of machine reference (seed 7)"
        in capsys.readouterr().out
    )
    first = tr.load_trace(out / "generated_1.csv")
    second = tr.load_trace(out / "generated_2.csv")
    key = jax.random.split(jax.random.PRNGKey(7), 2)[1]
    times, lanes = sc.sample_trace(key, env.make_params(), 30.0)
    np.testing.assert_allclose(second.times_s, times, atol=5e-4)  # the CSV's milliseconds
    np.testing.assert_array_equal(second.lanes, lanes)
    assert first.times_s.max() < 40.0 and second.times_s.max() < 30.0
    assert len(first) > 2 * 40 * 100 / 60  # both lanes at over 100 products/min
    assert tg.main(["--out", str(out), "--generator", "7", "--durations", "0"]) == 2
    assert "durations must be positive" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--generator", "7", "--stop-s", "5"], "--stop-s shape hand-built traces"),
        (["--generator", "7", "--seeds", "2", "--rate", "100"], "--seeds, --rate"),
        (["--durations", "40"], "give --duration instead"),
    ],
)
def test_flags_of_the_two_kinds_of_trace_are_not_mixed(tmp_path, capsys, argv, needle):
    assert tg.main(["--out", str(tmp_path / "x"), *argv]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing written
