"""Hand-built scenarios with known outcomes, delays, and the tick's resolution."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline import scenarios as sc
from packline import trace_scenario as ts
from packline.config import EnvConfig, default_scenario, make_params, matched_speed
from packline.traces import load_validation_traces
from tests.packline.helpers import TRACE_CAPACITY, run, summary, synthetic_trace, trace_params

# Steady 127.5/min per lane with two dips; interarrival spread like the recorded traces.
DIP = [(150.0, 127.5), (60.0, 95.0), (90.0, 127.5), (40.0, 90.0), (160.0, 127.5)]


# The randomised lines below at the replays' config (room for a 2048-product trace,
# which a randomised inflow leaves unused): every run at a tick shares one program of
# helpers.run.
RANDOMISED = EnvConfig(trace_capacity=TRACE_CAPACITY)


@pytest.fixture(scope="module")
def dip():
    return synthetic_trace(DIP, 500.0, seed=1, jitter=0.2)


def test_inflow_dip_constant_speed_lets_unfilled_boxes_out(dip):
    p = trace_params(*dip)
    v = 0.998 * float(matched_speed(2 * 127.5 / 60.0, p))
    n = ts.replay_steps(dip[0], p.cfg)
    m = summary(run(p, jax.random.PRNGKey(0), "constant", n, v))
    assert m["products_detected"] == len(dip[0])
    assert m["lost_partial_boxes"] + m["lost_empty_boxes"] >= 3


def test_inflow_dip_baseline_fills_boxes_but_loses_products_and_brakes(dip):
    p = trace_params(*dip, delta_s=0.0)
    m = summary(run(p, jax.random.PRNGKey(0), "baseline", ts.replay_steps(dip[0], p.cfg)))
    assert m["lost_partial_boxes"] <= 1 and m["lost_empty_boxes"] == 0
    assert m["products_lost"] > 0
    assert m["max_abs_accel"] > float(p.a_max)


def test_speed_changes_without_planned_delay_invalidate_places():
    p = env.make_params(RANDOMISED, delta_s=0.0)
    m = summary(run(p, jax.random.PRNGKey(1), "random", 200))
    assert m["places_invalidated"] > 0


@pytest.mark.parametrize("seed", [2, 3])
def test_planned_delay_keeps_committed_plans_valid(seed):
    """Jitter off, default delta: no place planned up to creation + gamma + delta fails."""
    p = env.make_params(RANDOMISED)
    final = run(p, jax.random.PRNGKey(seed), "random", 300)
    m = summary(final)
    assert int(final.counters.invalidated_committed.sum()) == 0
    assert m["products_packed"] > 1000


def test_jitter_on_can_invalidate_committed_plans():
    """The counter above is able to fail: cycle jitter breaks the guarantee."""
    p = env.make_params(RANDOMISED, cycle_cv=0.3)
    final = run(p, jax.random.PRNGKey(4), "random", 300)
    assert int(final.counters.invalidated.sum()) > 0


@pytest.mark.parametrize("index", [4])
def test_halving_the_tick(index):
    """dt 0.05 -> 0.025: lost products within max(2, 10 %), boxes out within 1.

    Checked for the constant speed, on one validation trace (each is a 45-s test;
    scenario_1, index 0, passed too until it was dropped to keep the suite short).
    The baseline's lost products are chaotic on the validation set of 2026-12-16:
    one critical box more or less sets off a 30 % slow-down, so its count moves as
    much between two warm-up seeds at one tick as between the two ticks
    (scenario_2: 30 and 14 at 0.05 s, 19 and 31 at 0.025 s); for it only the boxes
    out are compared.
    """
    trace = load_validation_traces()[index]
    out = {}
    kinds = (("constant", 8.0), ("baseline", 0.0))
    for dt in (0.05, 0.025):
        for kind, delta in kinds:
            p = trace_params(trace.times_s, trace.lanes, EnvConfig(dt=dt), delta_s=delta)
            n = ts.replay_steps(trace.times_s, p.cfg)
            out[dt, kind] = summary(run(p, jax.random.PRNGKey(0), kind, n, float(p.v_nominal)))
    for kind, _ in kinds:
        a, b = out[0.05, kind], out[0.025, kind]
        assert a["products_detected"] == b["products_detected"] == len(trace)
        assert abs(a["boxes_out"] - b["boxes_out"]) <= 1, kind
        if kind != "baseline":
            tol = max(2, 0.1 * max(a["products_lost"], b["products_lost"]))
            assert abs(a["products_lost"] - b["products_lost"]) <= tol, (kind, a, b)


def test_matched_observation_ignores_later_arrivals():
    """Two runs differing only in arrivals after k observe the same line at k."""
    times, lanes = synthetic_trace([(200.0, 127.5)], 200.0, seed=3)
    cut = 90.0
    # what passes the infeed counter (8 s ahead of the vision) after k = 90 s differs
    keep = times < cut + 8.0
    other_t = np.concatenate([times[keep], cut + 8.5 + np.arange(40) * 0.4])
    other_l = np.concatenate([lanes[keep], np.arange(40) % 2])
    obs = []
    for t, ln in ((times, lanes), (other_t, other_l)):
        for matching in (True, False):
            p = trace_params(t, ln, obs_matching=matching)
            state = run(p, jax.random.PRNGKey(0), "constant", int(cut), float(p.v_nominal))
            obs.append(np.asarray(env.observe(state, p)))
    np.testing.assert_array_equal(obs[0], obs[2])
    np.testing.assert_array_equal(obs[1], obs[3])
    assert not np.array_equal(obs[0], obs[1])  # matching changes what is seen
    for o in obs:
        assert np.all(o >= -1.0 - 1e-6) and np.all(o <= 1.0 + 1e-6)


def test_matched_observation_sees_the_future_line():
    """The matched frame is the plain frame of gamma + delta later, when nothing arrives."""
    times, lanes = synthetic_trace([(120.0, 127.5)], 100.0, seed=4)
    p_m = trace_params(times, lanes)
    p_p = trace_params(times, lanes, obs_matching=False)
    k = 105  # no arrivals after 100 s: the prediction is exact
    m = run(p_m, jax.random.PRNGKey(0), "constant", k, 0.14)
    later = run(p_p, jax.random.PRNGKey(0), "constant", k + 9, 0.14)
    fm = np.asarray(m.history[-1])
    fp = np.asarray(later.history[-1])
    # inflow (2, 3) and speeds differ by definition; products (5, 6, 8, 9) match
    np.testing.assert_allclose(fm[[5, 6, 8, 9]], fp[[5, 6, 8, 9]], atol=1e-5)
    assert jnp.isfinite(jnp.asarray(fm)).all()


def test_a_detection_on_the_last_tick_is_replayed():
    times = np.array([0.5, 1.0, 59.0, 120.0])
    lanes = np.array([0, 1, 0, 1])
    p = trace_params(times, lanes)
    n = ts.replay_steps(times, p.cfg)
    assert n == 121
    m = summary(run(p, jax.random.PRNGKey(0), "constant", n, 0.14))
    assert m["products_detected"] == 4


def _randomised_detections(params, key, seconds: float):
    """Detection ticks per lane of one randomised episode, from the inflow alone."""
    times, lanes = sc.sample_trace(key, params, seconds)
    ticks = np.rint(times / params.cfg.dt).astype(int)
    return sc.draw(key, params), [ticks[lanes == lane] for lane in (0, 1)]


def test_randomised_gaps_keep_the_drawn_rate_and_spread():
    """Without events the gaps keep the base rate; their CV is spread (m - h) / m."""
    scen = default_scenario(EnvConfig()).replace(
        event_prob=jnp.float32(0.0),
        drift_amp=jnp.float32(0.0),
        osc_amp=jnp.float32(0.0),
        step_amp=jnp.float32(0.0),
        cv_lo=jnp.float32(0.35),
        cv_hi=jnp.float32(0.35),
    )
    p = make_params(scenario=scen)
    first, ticks = _randomised_detections(p, jax.random.PRNGKey(3), 900.0)
    h = float(p.product_headway_s)
    for lane in (0, 1):
        gaps = np.diff(ticks[lane]) * p.cfg.dt
        mean = 1.0 / float(first.base[lane])
        assert abs(gaps.mean() / mean - 1.0) < 0.02
        expected_cv = 0.35 * (mean - h) / mean  # 0.08-0.10: smoother than the traces' 0.24
        assert abs(gaps.std() / gaps.mean() - expected_cv) < 0.03
        assert gaps.min() >= h - p.cfg.dt


def test_event_and_stop_probabilities_set_how_often_lanes_pause_and_stop():
    # 8 gap slots and 8 stoppage slots per lane: event_prob 0.5 draws about 8 short
    # gaps per episode over both lanes, stop_prob (0 by default: the judged kind) the
    # stoppages; a probability outside [0, 1] is refused.
    e = EnvConfig().scenario_events
    draw = jax.jit(jax.vmap(sc.draw, in_axes=(0, None)))  # one trace for the three

    def draws(**over):
        p = make_params(**over)
        keys = jax.random.split(jax.random.PRNGKey(5), 200)
        d = draw(keys, p)
        on = np.asarray(d.stop_start < 2**29)
        length = np.asarray(d.stop_end - d.stop_start) * p.cfg.dt
        return on[:, :, :e], on[:, :, e:], length[:, :, :e], np.asarray(d.stop_catchup)

    gaps, stops, gap_len, catchup = draws()
    assert make_params(event_prob=0.1).scenario.event_prob.dtype == jnp.float32
    assert gaps.sum(axis=(1, 2)).mean() == pytest.approx(8.0, abs=0.6)
    assert stops.sum() == 0
    assert gap_len[gaps].min() >= 1.0 - 1e-6 and gap_len[gaps].max() <= 2.0 + 1e-6
    assert not catchup[:, :, :e].any() and catchup[:, :, e:].all()
    gaps, stops, _, _ = draws(event_prob=0.1, stop_prob=0.25)
    assert gaps.sum(axis=(1, 2)).mean() == pytest.approx(1.6, abs=0.4)
    assert stops.sum(axis=(1, 2)).mean() == pytest.approx(4.0, abs=0.5)
    gaps, stops, _, _ = draws(event_prob=0.0)
    assert gaps.sum() == 0 and stops.sum() == 0
    for name in ("event_prob", "stop_prob"):
        with pytest.raises(ValueError, match=name):
            make_params(**{name: 1.5})


def _separate_calls(key, params):
    """The scenario's draws as separate ``jax.random`` calls on their keys (what
    ``sc._draws`` computes at once), by name."""
    sp, cfg = params.scenario, params.cfg
    e, horizon, n = cfg.scenario_events, params.episode_s, cfg.n_lanes
    u = lambda k, shape, lo=0.0, hi=1.0: jax.random.uniform(k, shape, jnp.float32, lo, hi)  # noqa: E731
    ks = jax.random.split(key, 13)
    k_stop = jax.random.split(ks[11], 3)
    k_int = jax.random.fold_in(key, 11)
    k = jax.random.split(k_int, 5)
    kb = jax.random.split(jax.random.fold_in(k_int, 5), 2)
    return {
        "on": u(ks[0], (n, 3, e)),
        "drift_amp": u(ks[1], (n,), 0, sp.drift_amp),
        "drift_period": u(ks[2], (n,), 300, 1200),
        "osc_amp": u(ks[3], (n,), 0, sp.osc_amp),
        "osc_period": u(ks[4], (n,), 20, 120),
        "phase": u(ks[5], (n, 2, 1), 0, 2 * jnp.pi),
        "step_at": u(ks[6], (n, 2), 0, horizon),
        "step_size": u(ks[7], (n, 2), -sp.step_amp, sp.step_amp),
        "dip_at": u(ks[8], (n, e), 0, horizon),
        "dip_len": u(ks[9], (n, e), 5, 30),
        "dip_depth": u(ks[10], (n, e), 0.05, 1.0),
        "base": u(k_stop[2], (n,), sp.rate_lo, sp.rate_hi),
        "spread": u(ks[12], (n,), sp.cv_lo, sp.cv_hi),
        "gap_start": u(k[0], (n, e), 0, horizon),
        "gap_len": u(k[1], (n, e), sp.gap_min_s, jnp.maximum(sp.gap_max_s, sp.gap_min_s)),
        "stop_start": u(k[2], (n, e), 0, horizon),
        "stop_len": u(k[3], (n, e), 2.0, jnp.maximum(sp.stop_max_s, 2.0)),
        "stop_on": u(k[4], (n, e)),
        "both_on": u(kb[0], (e,)),
        "both_lag": u(kb[1], (e,), -sc.BOTH_LAG_S, sc.BOTH_LAG_S),
        "seed": jax.random.bits(jax.random.fold_in(key, 7), (), jnp.uint32),
    }


def test_the_draws_at_once_give_the_bits_of_separate_calls():
    """``sc._draws`` draws in 6 Threefry calls what 28 separate calls drew: the same
    bits on every key (three lanes, the stop set's options on; the reference's two
    lanes: the golden files)."""
    p = make_params(machine="wide")
    p = p.replace(scenario=p.scenario.replace(stop_max_s=jnp.float32(30.0)))
    both = jax.jit(lambda k: (sc._draws(k, p), _separate_calls(k, p)))
    for key in jax.random.split(jax.random.PRNGKey(3), 4):
        got, want = both(key)
        assert got.keys() == want.keys()
        for name in want:
            assert got[name].shape == want[name].shape, name
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
