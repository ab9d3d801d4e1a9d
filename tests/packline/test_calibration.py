"""The calibration of machine.md ("What the simulator must show"), as tests."""

import jax
import numpy as np
import pytest

from packline import env
from packline import scenarios as sc
from packline.config import EnvConfig, matched_speed
from packline.traces import load_validation_traces
from tests.packline.helpers import run, summary

CAPACITY = 2048


@pytest.fixture(scope="module")
def traces():
    return load_validation_traces()


def _trace_params(trace, **over):
    scen, cfg = sc.trace_scenario(trace.times_s, trace.lanes, EnvConfig(), trace.name, CAPACITY)
    return env.make_params(cfg, scen, **over)


@pytest.fixture(scope="module")
def constant_runs(traces):
    out = []
    for t in traces:
        p = _trace_params(t)
        out.append(
            summary(
                run(p, jax.random.PRNGKey(0), "constant", int(t.duration_s), float(p.v_nominal))
            )
        )
    return out


@pytest.fixture(scope="module")
def baseline_runs(traces):
    out = []
    for t in traces:
        p = _trace_params(t, delta_s=0.0)
        out.append(summary(run(p, jax.random.PRNGKey(0), "baseline", int(t.duration_s))))
    return out


def test_traces_replayed_exactly(traces, constant_runs):
    for t, m in zip(traces, constant_runs):
        assert m["products_detected"] == len(t)


def test_constant_nominal_lets_partly_filled_boxes_out(constant_runs):
    partial = [m["lost_partial_boxes"] for m in constant_runs]
    assert sum(p > 0 for p in partial) >= 5, partial


def test_baseline_keeps_boxes_full_but_loses_products_and_brakes_hard(baseline_runs):
    partial = [m["lost_partial_boxes"] for m in baseline_runs]
    perf = [m["performance_pct"] for m in baseline_runs]
    accel = [m["max_abs_accel"] for m in baseline_runs]
    assert max(partial) <= 3, partial
    assert sum(p < 99.8 for p in perf) >= 5, perf
    assert sum(a > 0.05 for a in accel) >= 5, accel
    assert all(m["lost_empty_boxes"] == 0 for m in baseline_runs)
    # Nearly every invalidated place of the baseline is re-planned (machine.md).
    inval = sum(m["places_invalidated"] for m in baseline_runs)
    replanned = sum(m["products_replanned"] for m in baseline_runs)
    assert inval > 0 and replanned >= 0.9 * inval


def test_counter_feed_forward_packs_998_with_full_boxes(traces):
    """With the counter, the feed-forward of the counted inflow at the default delays:
    >= 99.8 % and no partly filled box on most validation traces (machine.md)."""
    met = []
    for t in traces:
        m = summary(run(_trace_params(t), jax.random.PRNGKey(0), "counterff", int(t.duration_s)))
        assert m["products_detected"] == len(t)
        met.append(m["performance_pct"] >= 99.8 and m["lost_partial_boxes"] == 0)
    assert sum(met) >= 5, met


@pytest.mark.parametrize("rate", [120.0, 127.5, 135.0])
def test_steady_inflow_at_0998_matched(rate):
    """Steady inflow (3 % jitter), constant 0.998 x matched speed, 600 s.

    The box slots fall 0.2 % short of the products, so the loss sits at the 99.8 %
    line: over three seeds the mean performance must reach it, no seed may fall
    under 99.75 % (about one product beyond the deficit), and no box may leave
    unfilled.
    """
    cfg = EnvConfig()
    p = env.make_params(cfg, sc.steady_scenario(rate, 0.03, cfg))
    v = 0.998 * float(matched_speed(2 * rate / 60.0, p))
    runs = [summary(run(p, jax.random.PRNGKey(s), "constant", 600, v)) for s in range(3)]
    for m in runs:
        assert m["lost_partial_boxes"] == 0 and m["lost_empty_boxes"] == 0
        assert m["products_detected"] == pytest.approx(2 * rate * 10, rel=0.01)
    perf = [m["performance_pct"] for m in runs]
    assert np.mean(perf) >= 99.8, perf
    assert min(perf) >= 99.75, perf
