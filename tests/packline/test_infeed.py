"""The infeed counter: 8 s ahead of the vision, its own exact account, and the
observation's inflow features reading it (machine.md, revised 2026-12-16)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import controller_specs as ec
from eval.replay import replay_setup
from eval.replay import trace_params as eval_trace_params
from packline import controllers, env
from packline import infeed as ifd
from packline import scenarios as sc
from packline import trace_scenario as ts
from packline.config import EnvConfig
from packline.traces import load_validation_traces
from tests.packline.helpers import TRACE_CAPACITY, synthetic_trace, trace_params

K = 90  # the control instant compared (s)
INFLOW = [2, 3]  # newest frame: inflow features of lane 0 and lane 1
PRODUCTS = [5, 6, 8, 9]  # newest frame: product distances and their presence flags


# The line tests of this file (but the counterff one) run one program, _logged_run: the
# trace config (helpers.trace_params' padding, which a randomised line leaves unused)
# with the warm-up as an array (``warmup_array``, bit-equal to the static loop:
# tests/packline/test_env.py), so the randomised and the replayed lines, the constant
# speed and action 0, and the warm-ups of 2, 5, 9 and 60 s share it (the vision's
# features are a config of their own). None of them is about the static warm-up loop
# (the refusals of too-short warm-ups are make_params checks of the static config,
# kept as such).
ARRAY_CFG = EnvConfig(warmup_array=True)
STEPS = 150  # control steps of every _logged_run


@jax.jit
def _logged_run(key, p, actions):
    """The line at t = 0 and its warm-up's log (``env.reset_logged``), the line after
    one step per action (float32 [STEPS]), and after each step: the infeed's residual
    and what is on it (int32 [2] per lane each), the counts (int32 [2] per lane) and
    the observation."""
    state, log = env.reset_logged(key, p)

    def body(s, a):
        s, obs, *_ = env.step(s, a, p)
        counts = jnp.sum(s.counts, axis=0)
        return s, (env.infeed_balance(s), sc.on_infeed(s.inflow), counts, obs)

    final, per_step = jax.lax.scan(body, state, actions)
    return state, log, final, per_step


def _observe_at(times, lanes, k=K, source="counter", **over):
    """The observation (a frame a row) at k of a replay at the nominal speed."""
    cfg = dataclasses.replace(ARRAY_CFG, inflow_source=source)
    p = trace_params(times, lanes, cfg, **over)
    actions = jnp.full((STEPS,), env.action_of_speed(p.v_nominal, p), jnp.float32)
    obs = _logged_run(jax.random.PRNGKey(0), p, actions)[3][3]
    return np.asarray(obs[k - 1]).reshape(p.cfg.history, -1)  # after k steps


def _base():
    return synthetic_trace([(200.0, 127.5)], 200.0, seed=3)


def test_matched_observation_does_not_see_what_passes_the_counter_after_k():
    times, lanes = _base()
    keep = times < K + 8.0  # passed the counter before k
    later_t = np.concatenate([times[keep], K + 8.05 + np.arange(60) * 0.36])
    later_l = np.concatenate([lanes[keep], np.arange(60) % 2])
    for matching in (True, False):
        a = _observe_at(times, lanes, obs_matching=matching)
        b = _observe_at(later_t, later_l, obs_matching=matching)
        np.testing.assert_array_equal(a, b)


def test_what_passed_the_counter_before_k_moves_only_the_inflow_feature():
    times, lanes = _base()
    # Products detected in [k, k + 8) are on the infeed at k: counted, not yet detected.
    on_infeed = (times >= K + 1.0) & (times < K + 7.0) & (lanes == 1)
    a = _observe_at(times, lanes)
    b = _observe_at(times[~on_infeed], lanes[~on_infeed])
    assert a[-1, INFLOW[1]] > b[-1, INFLOW[1]]  # lane 1 counted fewer
    assert a[-1, INFLOW[0]] == b[-1, INFLOW[0]]
    # ... and products on the infeed never reach the product-distance features.
    np.testing.assert_array_equal(a[:, PRODUCTS], b[:, PRODUCTS])
    np.testing.assert_array_equal(a[:, [0, 1, 4, 7]], b[:, [0, 1, 4, 7]])


def test_vision_source_counts_detections_instead():
    times, lanes = _base()
    on_infeed = (times >= K + 1.0) & (times < K + 7.0) & (lanes == 1)
    a = _observe_at(times, lanes, source="vision")
    b = _observe_at(times[~on_infeed], lanes[~on_infeed], source="vision")
    np.testing.assert_array_equal(a, b)  # not detected yet: the vision has not seen them
    with pytest.raises(ValueError, match="inflow_source"):
        EnvConfig(inflow_source="camera")


def test_the_counter_leads_the_vision_by_its_lead():
    """Counted features at k equal the vision's count over [k - 2, k + 8)."""
    times, lanes = _base()
    obs = _observe_at(times, lanes)
    for lane in (0, 1):
        n = np.count_nonzero((lanes == lane) & (times >= K - 2) & (times < K + 8))
        expected = 2.0 * (n * 6.0) / 200.0 - 1.0  # per min over 10 s, mapped to [-1, 1]
        assert obs[-1, INFLOW[lane]] == pytest.approx(expected, abs=1e-6)


@jax.jit
def _replayed(p, first, lead, ticks):
    """The counts of ``sc.fill_infeed`` and, at each of ``ticks``, the lanes' products
    passing the counter and detected (``sc.arrivals``): one program for every lead
    (``lead``, ``first`` traced, as ``env.reset`` runs them)."""
    state, counted = sc.fill_infeed(sc.draw(jax.random.PRNGKey(1), p), first, lead, p)

    def body(s, tick):
        s, passed, arrive = sc.arrivals(s, tick, lead, p)
        return s, (passed, arrive)

    return counted, jax.lax.scan(body, state, ticks)[1]


@pytest.mark.parametrize("lead_s", [8.0, 3.0, 0.0])
def test_a_replayed_trace_is_detected_at_its_recorded_instants(lead_s):
    times, lanes = synthetic_trace([(60.0, 130.0), (60.0, 110.0)], 120.0, seed=5)
    p = trace_params(times, lanes, counter_lead_s=lead_s, warmup_s=20.0)
    lead = round(lead_s / p.cfg.dt)
    first = -p.cfg.warmup_steps * p.cfg.ticks_per_step
    ticks = jnp.arange(first, round(125.0 / p.cfg.dt))
    counted, (passed, arrive) = _replayed(p, jnp.int32(first), jnp.int32(lead), ticks)
    ticks = np.asarray(ticks)
    for lane in (0, 1):
        recorded = np.rint(times[lanes == lane] / p.cfg.dt).astype(int)
        seen = ticks[np.asarray(arrive[:, lane])]
        np.testing.assert_array_equal(seen[seen >= 0], recorded)
        counted_at = ticks[np.asarray(passed[:, lane])]
        np.testing.assert_array_equal(counted_at[counted_at + lead >= 0], recorded - lead)
    assert int(counted[0]) == 0  # the full infeed is warm-up (empty when lead is 0)
    assert (int(counted[1]) > 0) == (lead > 0)


def test_the_infeed_keeps_an_exact_account_every_step():
    """counted = detected + on the infeed, by tag, randomised and replayed, every step."""
    times, lanes = _base()
    randomised = EnvConfig(warmup_array=True, trace_capacity=TRACE_CAPACITY)
    for p in (env.make_params(randomised), trace_params(times, lanes, ARRAY_CFG)):
        assert p.cfg == randomised and int(p.warmup_steps) == 60  # one program, 60-s warm-up
        zero = jnp.zeros((STEPS,), jnp.float32)
        _, _, final, (residual, on, _, _) = _logged_run(jax.random.PRNGKey(2), p, zero)
        np.testing.assert_array_equal(np.asarray(residual), 0)
        assert int(np.asarray(on).sum(axis=1).min()) > 20  # the infeed is never empty
        assert int(final.counters.counted[0]) > int(final.counters.detected[0]) > 500


@pytest.mark.parametrize("warmup_s", [2.0, 5.0, 9.0])
def test_the_counts_at_reset_are_those_of_a_full_infeed(warmup_s):
    """At every allowed warm-up, the count at k (0..3) is the vision's detections in
    [k - 2, k + 8): the warm-up's (as its log holds them) and the trace's, counted
    by hand. Lane 1 misses its first 5 s, so the lanes' counts differ."""
    times, lanes = _base()
    keep = (lanes == 0) | (times >= 5.0)
    times, lanes = times[keep], lanes[keep]
    n_warm = round(warmup_s / ARRAY_CFG.control_s)
    p = trace_params(times, lanes, ARRAY_CFG, warmup_steps=n_warm)  # the array warm-up
    zero = jnp.zeros((STEPS,), jnp.float32)
    state, log, _, (_, _, later, _) = _logged_run(jax.random.PRNGKey(4), p, zero)
    # The counts at t = 0 and after steps 1..3, the newest frame at 0 and the warm-up's
    # detections (its log's first n_warm rows; the rows past them stay zero).
    counts = np.concatenate([np.asarray(state.counts).sum(axis=0)[None], np.asarray(later)[:3]])
    newest, warm_det = np.asarray(state.history[-1]), np.asarray(log["detections"])
    per, dt = p.cfg.ticks_per_step, p.cfg.dt
    first = -n_warm * per
    for lane in (0, 1):
        warm = first + np.flatnonzero(warm_det.reshape(-1, 2)[:, lane])
        ticks = np.concatenate([warm, np.rint(times[lanes == lane] / dt).astype(int)])
        want = [
            np.count_nonzero((ticks >= (k - 2) * per) & (ticks < (k + 8) * per)) for k in range(4)
        ]
        np.testing.assert_array_equal(counts[:, lane], want, err_msg=f"lane {lane}")
        assert newest[INFLOW[lane]] == pytest.approx(2.0 * want[0] * 6.0 / 200.0 - 1.0, abs=1e-6)
    assert counts[0, 0] > counts[0, 1] + 5  # lane 1's gap is counted where it is
    with pytest.raises(ValueError, match="warmup_s=1 is too short"):
        trace_params(times, lanes, warmup_s=1.0)
    with pytest.raises(ValueError, match="at least inflow_window_s - counter_lead_s = 10 s"):
        trace_params(times, lanes, warmup_s=9.0, counter_lead_s=0.0)


def test_infeed_capacity_is_checked():
    times = np.round(np.arange(0.0, 30.0, 0.1), 3)  # 10 products/s in lane 0
    lanes = np.zeros_like(times, dtype=int)
    with pytest.raises(ValueError, match="infeed_capacity"):
        trace_params(times, lanes)
    with pytest.raises(ValueError, match="counter_lead_s"):
        env.make_params(counter_lead_s=0.123)


def test_the_ring_is_first_in_first_out_and_never_overwrites():
    """A push into a full lane is dropped and counted by tag; the ring keeps the rest."""
    q = ifd.init(2, 2)
    both, lane0 = jnp.array([True, True]), jnp.array([True, False])
    q, dropped = ifd.push(q, both, jnp.int32(5))
    q, _ = ifd.push(q, lane0, jnp.int32(7))
    assert not np.asarray(dropped).any()
    q, dropped = ifd.push(q, lane0, jnp.int32(-3))  # lane 0 full: a warm-up product dropped
    np.testing.assert_array_equal(np.asarray(dropped), [True, False])
    np.testing.assert_array_equal(np.asarray(q.dropped), [0, 1])  # by tag: the warm-up's
    q, dropped = ifd.push(q, both, jnp.int32(9))  # lane 0 still full, lane 1 has room
    np.testing.assert_array_equal(np.asarray(dropped), [True, False])
    np.testing.assert_array_equal(np.asarray(q.dropped), [1, 1])
    np.testing.assert_array_equal(np.asarray(ifd.size(q)), [2, 2])
    arrivals = []
    for tick in range(4, 11):
        q, arrive = ifd.pop_due(q, jnp.int32(tick))
        arrivals += [(tick, lane) for lane in np.flatnonzero(np.asarray(arrive))]
    # lane 0 kept its first two (5, 7): the dropped products never arrive
    assert arrivals == [(5, 0), (5, 1), (7, 0), (9, 1)]
    np.testing.assert_array_equal(np.asarray(ifd.on_infeed(q)), [0, 0])
    q, dropped = ifd.push(q, lane0, jnp.int32(12))  # room again after the pops
    assert not np.asarray(dropped).any() and int(ifd.on_infeed(q)[0]) == 1


def test_counterff_commands_what_the_oracle_reads_from_every_validation_trace():
    """counterff (causal) = oracle:6:1 (clairvoyant) at every step k >= 2 s."""
    traces = load_validation_traces()
    cfg, over, cap = replay_setup(traces, {"delta_s": 8.0}, 0.05, 60.0)
    ff, orc = controllers.counter_feed_forward(), controllers.oracle(6.0, factor=1.0)

    @jax.jit
    def actions(p):
        s = env.reset(jax.random.PRNGKey(0), p)

        def body(s, _):
            a, b = ff(s, p), orc(s, p)
            s, *_ = env.step(s, a, p)
            return s, (a, b)

        return jax.lax.scan(body, s, None, length=800)[1]

    for trace in traces:
        p = eval_trace_params(trace, cfg, cap, **over)
        n = ts.replay_steps(trace.times_s, p.cfg)
        a, b = (np.asarray(x)[2:n] for x in actions(p))
        np.testing.assert_array_equal(a, b, err_msg=trace.name)
        assert np.ptp(a) > 0.1  # the inflow moved: the equality is not of constants
    assert ec.parse("counterff").kind == "counterff"
