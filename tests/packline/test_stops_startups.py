"""Stops of one lane or both with their catch-up surges, and start-ups from an empty line.

Issue 27 item 3: options of the randomised scenario with their own rates
(``stop_prob``/``stop_max_s``, ``both_stop_prob``, ``surge_lo``/``surge_hi``,
``startup_prob``), all off by default (the default bits are pinned by
``tests/test_golden.py``).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline import products as pr
from packline import robots as rbt
from packline import scenarios as sc
from packline.config import EnvConfig, make_params
from tests.packline.helpers import TRACE_CAPACITY, run

QUIET = dict(event_prob=0.0, drift_amp=0.0, osc_amp=0.0, step_amp=0.0)
# The lines below at the replays' config (room for a 2048-product trace, which a
# randomised inflow leaves unused), run by helpers.run: one program for every line of
# this file, the one test_scenarios' randomised lines run.
LINE = EnvConfig(trace_capacity=TRACE_CAPACITY)
DRAWS = 200  # keys per call of _draws: test_scenarios' vmapped draw, the same program
_draws = jax.jit(jax.vmap(sc.draw, in_axes=(0, None)))
_kinds = jax.jit(jax.vmap(sc.episode_kind, in_axes=(0, None)))  # one trace per seed count


@functools.partial(jax.jit, static_argnums=2)
def _source_scan(state, params, n_ticks):
    per = params.cfg.ticks_per_step

    def body(s, tick):
        s = jax.lax.cond(tick % per == 0, lambda x: sc.update_rate(x, tick, params), lambda x: x, s)
        s, emit = sc._source(s, tick, params)
        return s, (emit, s.backlog)

    return jax.lax.scan(body, state, jnp.arange(n_ticks, dtype=jnp.int32))[1]


def _source_run(state, params, seconds):
    """The source alone from tick 0: (emit bool [T, 2], backlog float32 [T, 2]); one
    program for every run of a length (the params an argument)."""
    emit, backlog = _source_scan(state, params, round(seconds / params.cfg.dt))
    return np.asarray(emit), np.asarray(backlog)


def test_defaults_draw_no_new_kind():
    p = make_params()
    seeds = jnp.arange(500, dtype=jnp.uint32)
    kind = _kinds(seeds, p)
    assert not np.asarray(kind.startup).any() and not np.asarray(kind.use_rec).any()
    assert (np.asarray(kind.surge) == 0).all()
    assert (np.asarray(kind.window_s) == 1800).all()


def test_one_and_both_lane_stops_appear_at_their_rates():
    e = make_params().cfg.scenario_events
    p = make_params(stop_prob=0.25, both_stop_prob=0.5, stop_max_s=20.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 400)
    # the 400 draws in two calls of DRAWS keys (each key's draw is its own)
    parts = [_draws(keys[i : i + DRAWS], p) for i in range(0, len(keys), DRAWS)]
    d = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
    start = np.asarray(d.stop_start)[:, :, e:]
    end = np.asarray(d.stop_end)[:, :, e:]
    on = start < 2**29
    length = (end - start) * p.cfg.dt
    both = on[:, 0] & on[:, 1] & (length[:, 0] == length[:, 1])
    both &= np.abs(start[:, 0] - start[:, 1]) * p.cfg.dt <= sc.BOTH_LAG_S + 1e-6
    # lane 0: 0.25 of 8 slots; half of them stop both lanes; lane 1 also its own.
    assert on[:, 0].sum(axis=1).mean() == pytest.approx(2.0, abs=0.25)
    assert both.sum(axis=1).mean() == pytest.approx(1.0, abs=0.2)
    assert on[:, 1].sum(axis=1).mean() == pytest.approx(2.0 + 0.75 * 1.0, abs=0.3)
    assert length[on].min() >= 2.0 - 1e-6 and length[on].max() <= 20.0 + 1e-6
    assert length[on].max() > 18.0
    for name in ("both_stop_prob", "startup_prob"):
        with pytest.raises(ValueError, match=name):
            make_params(**{name: 1.5})
    with pytest.raises(ValueError, match="surge"):
        make_params(surge_lo=0.9, surge_hi=1.2)


@pytest.mark.parametrize("surge", [1.2, 0.0])
def test_a_stop_is_caught_up_at_the_surge_rate_until_the_backlog_clears(surge):
    """A 15-s stop of lane 0: the held-back products come after it at 1.2 x the rate
    (or at the minimum headway with surge 0), every one of them, and the backlog clears."""
    p = make_params(surge_lo=surge, surge_hi=surge, **QUIET)
    state = sc.draw(jax.random.PRNGKey(3), p)
    t0, t1 = sc.to_ticks(100.0, p.cfg.dt), sc.to_ticks(115.0, p.cfg.dt)
    big = jnp.int32(sc.BIG_TICK)
    start = jnp.full_like(state.stop_start, big).at[0, -1].set(t0)
    end = jnp.full_like(state.stop_end, big).at[0, -1].set(t1)
    catchup = jnp.ones_like(state.stop_catchup)
    stopped = state.replace(stop_start=start, stop_end=end, stop_catchup=catchup)
    emit, backlog = _source_run(stopped, p, 600.0)
    ref, _ = _source_run(state.replace(stop_start=jnp.full_like(start, big)), p, 600.0)
    dt, rate = p.cfg.dt, float(state.base[0])
    lane0 = np.flatnonzero(emit[:, 0])
    assert not ((lane0 >= int(t0)) & (lane0 < int(t1))).any()
    held = backlog[int(t1) - 1, 0]
    assert held == pytest.approx(15.0 * rate, rel=0.02)
    cleared = int(t1) + np.argmax(backlog[int(t1) :, 0] < 1.0)
    assert backlog[-1, 0] < 1.0 and cleared > int(t1)
    surge_n = np.count_nonzero((lane0 >= int(t1)) & (lane0 < cleared))
    surge_rate = surge_n / ((cleared - int(t1)) * dt)
    if surge:
        assert surge_rate == pytest.approx(surge * rate, rel=0.06)
        # backlog / (surge - 1) x rate: about 5 x the stop
        assert (cleared - int(t1)) * dt == pytest.approx(15.0 / (surge - 1.0), rel=0.15)
    else:
        assert surge_rate > 0.9 / (1.15 * float(p.product_headway_s))
    # every product held back comes: the surge brings the lane's own rate and the
    # backlog (the backlog's account is exact: 1 - rate x gap per surge product)
    assert surge_n == pytest.approx(rate * (cleared - int(t1)) * dt + held, abs=2.0)
    assert abs(np.count_nonzero(ref[: int(t0), 0]) - np.count_nonzero(lane0 < int(t0))) == 0
    assert (np.diff(lane0) * dt >= float(p.product_headway_s) - dt).all()
    # lane 1 never stopped
    assert emit[int(t0) : int(t1), 1].sum() == pytest.approx(15.0 * float(state.base[1]), abs=4)


def _startup_params(**over):
    return make_params(LINE, startup_prob=1.0, ramp_lo_s=40.0, ramp_hi_s=40.0, **over)


def test_start_up_starts_empty_and_ramps_from_zero():
    p = _startup_params(**QUIET)
    for seed in range(4):
        # helpers.run of no step: the reset (of the first half of the key's split)
        state = run(p, jax.random.PRNGKey(seed), "constant", 0)
        kind = sc.episode_kind(state.inflow.seed, p)
        assert bool(kind.startup)
        assert int(jnp.sum(pr.count(state.products) + rbt.count(state.robots))) == 0
        assert int(jnp.sum(sc.on_infeed(state.inflow))) == 0
        assert int(jnp.sum(state.counters.detected)) == 0
        assert int(jnp.sum(state.counters.counted)) == 0
        assert int(jnp.sum(state.counts)) == 0 and int(jnp.sum(state.buckets)) == 0
        v = float(state.v)
        want = float(p.v_nominal) if bool(kind.belt_moving) else 0.0
        assert v == pytest.approx(want)
    # The vision: nothing for counter_lead_s, then a linear ramp over 40 s.
    times, lanes = sc.sample_trace(jax.random.PRNGKey(1), p, 300.0)
    lead, base = float(p.counter_lead_s), sc.draw(jax.random.PRNGKey(1), p).base
    assert times.min() >= lead
    full = float(jnp.sum(base))
    in_ramp = np.count_nonzero(times < lead + 40.0)
    assert in_ramp == pytest.approx(0.5 * full * 40.0, rel=0.25)
    first_half = np.count_nonzero(times < lead + 20.0)
    assert first_half == pytest.approx(0.25 * full * 20.0 * 2.0 / 2.0, rel=0.5)
    assert first_half < 0.4 * in_ramp
    late = np.count_nonzero((times >= 200.0) & (times < 300.0))
    assert late == pytest.approx(full * 100.0, rel=0.08)


def test_start_ups_appear_at_their_rate():
    p = make_params(startup_prob=0.3)
    kind = _kinds(jnp.arange(4000, dtype=jnp.uint32), p)
    startup = np.asarray(kind.startup)
    assert startup.mean() == pytest.approx(0.3, abs=0.03)
    ramp = np.asarray(kind.ramp_s)[startup]
    assert ramp.min() >= 30.0 and ramp.max() <= 60.0
    assert 0.4 < np.asarray(kind.belt_moving)[startup].mean() < 0.6


@pytest.mark.parametrize("startup", [0.0, 1.0])
def test_conservation_holds_with_stops_surges_and_start_ups(startup):
    p = make_params(
        LINE,
        stop_prob=0.5,
        both_stop_prob=0.5,
        stop_max_s=20.0,
        surge_lo=1.2,
        surge_hi=2.0,
        startup_prob=startup,
        episode_s=300.0,
    )
    for seed in range(2):  # 300 steps at a constant 0.142 m/s
        final = run(p, jax.random.PRNGKey(seed), "constant", 300, 0.142)
        prod, boxes = env.balance(final)
        assert (np.asarray(prod) == 0).all() and (np.asarray(boxes) == 0).all()
        assert (np.asarray(env.infeed_balance(final)) == 0).all()
        assert int(final.counters.detected[0]) > 400
