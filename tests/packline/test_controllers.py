"""The reference controllers on hand-built traces: what the oracle knows, and when."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import controllers, env
from packline.config import EnvConfig
from tests.packline.helpers import trace_params

CFG = EnvConfig(warmup_s=5.0, history=5)


def _lanes(t0, t1):
    times = np.repeat(np.arange(0.0, 120.0, 0.5), 2)  # 2 products/s per lane
    lanes = np.tile([0, 1], times.size // 2)
    keep = ~((lanes == 1) & (times >= t0) & (times < t1))
    return times[keep], lanes[keep]


def _oracle_speed(times, lanes, step, lead_s=8.0, factor=1.0):
    p = trace_params(times, lanes, CFG)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p).replace(step=jnp.int32(step))
    action = jax.jit(controllers.oracle(lead_s, factor=factor))(state, p)
    return float(env.speed_of_action(action, p))


def test_oracle_matches_a_steady_trace():
    # 4 products/s, 12 per box, 0.4 m pitch: 0.1333 m/s; one product of the 10 s
    # window more or less is 0.0033 m/s.
    speed = _oracle_speed(*_lanes(0.0, 0.0), step=40)
    assert abs(speed - 4.0 / 12.0 * 0.4) <= 0.0034


def test_oracle_speed_factor_scales_its_command():
    steady = _oracle_speed(*_lanes(0.0, 0.0), step=40)
    slow = _oracle_speed(*_lanes(0.0, 0.0), step=40, factor=0.9)
    assert abs(slow - 0.9 * steady) <= 1e-6


def test_oracle_reads_the_trace_ahead():
    # Lane 1 stops from t = 30 s. At k = 28 the command executes at 37 s and the
    # oracle counts detections in [24, 34) s: it sees the stop 2 s before it happens,
    # although both traces are identical up to then.
    steady = _oracle_speed(*_lanes(0.0, 0.0), step=28)
    stopped = _oracle_speed(*_lanes(30.0, 120.0), step=28)
    assert stopped < steady - 0.01
    assert _oracle_speed(*_lanes(60.0, 120.0), step=28) == steady  # a later stop: unseen


def test_oracle_counts_the_warm_up_before_t0():
    # At k = 0 the default window is [-4, 6) s and the lead-14 one [-10, 0) s: the
    # part before t = 0 is the steady warm-up (here 4 products/s, as the trace),
    # not an empty stretch of the recording that would halve or stop the belt.
    matched = 4.0 / 12.0 * 0.4
    assert abs(_oracle_speed(*_lanes(0.0, 0.0), step=0) - matched) <= 0.0034
    assert abs(_oracle_speed(*_lanes(0.0, 0.0), step=0, lead_s=14.0) - matched) <= 1e-5


def _feed_forward_against_oracle(ff, oracle, from_step: int, steps: int = 45):
    """Run ``ff`` on lane 1 stopping for 8 s from t = 30 s; check it equals ``oracle``
    from ``from_step`` on (once the window has left the warm-up); its speeds."""
    times, lanes = _lanes(30.0, 38.0)
    p = trace_params(times, lanes, CFG)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    ff, oracle, step = jax.jit(ff), jax.jit(oracle), jax.jit(env.step)
    speeds = []
    for k in range(steps):
        a = ff(state, p)
        if k >= from_step:
            assert float(a) == float(oracle(state, p)), k
        speeds.append(float(env.speed_of_action(a, p)))
        state, *_ = step(state, a, p)
    return speeds


def test_feed_forward_equals_the_lead_14_oracle_after_the_warm_up():
    # Both command the matched speed of the detections in [k - 10, k): the
    # feed-forward from its measured buckets, the oracle from the recording.
    speeds = _feed_forward_against_oracle(controllers.feed_forward(), controllers.oracle(14.0), 10)
    assert min(speeds[31:45]) < speeds[29] - 0.02  # it follows the stop once it is measured


def test_short_window_feed_forward_equals_its_causal_oracle():
    # The newest 3 s of detections, [k - 3, k): the oracle whose window ends at k
    # (lead 9 + 1.5 s, width 3 s) reads the same products from the recording.
    oracle = controllers.oracle(10.5, width_s=3.0)
    speeds = _feed_forward_against_oracle(controllers.feed_forward(3.0), oracle, 3)
    # Half the inflow from the stop: it halves the speed within 3 s, where the 10-s
    # window takes 10.
    assert abs(speeds[34] - 0.5 * speeds[29]) <= 1e-6


def test_feed_forward_window_is_whole_steps_of_the_inflow_window():
    p = trace_params(*_lanes(0.0, 0.0), CFG)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    assert controllers.window_steps_of(10.0, p) == p.cfg.inflow_steps
    for bad in (0.0, 2.5, 11.0):
        with pytest.raises(ValueError, match="whole number of control steps"):
            controllers.feed_forward(bad)(state, p)
