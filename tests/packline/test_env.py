"""The env API: jit equals eager, vmap equals a loop, no retracing, determinism."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline.config import N_FEATURES, EnvConfig

CFG = EnvConfig(warmup_s=10.0, history=5)


@pytest.fixture(scope="module")
def params():
    return env.make_params(CFG)


def _steps(state, actions, params, step_fn):
    out = []
    for a in actions:
        state, obs, r, term, trunc, info = step_fn(state, a, params)
        out.append((obs, r, term, trunc))
    return state, out


def test_jit_equals_eager(params):
    key = jax.random.PRNGKey(0)
    actions = [jnp.float32(a) for a in (-0.1, 0.3, -0.5)]
    s_eager = env.reset(key, params)
    s_jit = jax.jit(env.reset)(key, params)
    chex.assert_trees_all_close(s_eager, s_jit)
    s_eager, out_e = _steps(s_eager, actions, params, env.step)
    s_jit, out_j = _steps(s_jit, actions, params, jax.jit(env.step))
    chex.assert_trees_all_close(s_eager, s_jit)
    chex.assert_trees_all_close(out_e, out_j)


def test_vmap_equals_loop(params):
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    actions = jnp.array([-0.2, 0.0, 0.4])
    reset_v = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step_v = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)))
    batched = step_v(reset_v(keys, params), actions, params)
    reset_j, step_j = jax.jit(env.reset), jax.jit(env.step)
    for i in range(3):
        single = step_j(reset_j(keys[i], params), actions[i], params)
        chex.assert_trees_all_close(jax.tree.map(lambda x, i=i: x[i], batched), single)


def test_no_retracing(params):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, action, p):
        return env.step(state, action, p)

    state = jax.jit(env.reset)(jax.random.PRNGKey(2), params)
    for a in (0.1, -0.3, 0.7, 0.0):
        state = step(state, jnp.float32(a), params)[0]
    chex.clear_trace_counter()


def test_determinism_and_keys(params):
    reset = jax.jit(env.reset)
    a = reset(jax.random.PRNGKey(3), params)
    b = reset(jax.random.PRNGKey(3), params)
    c = reset(jax.random.PRNGKey(4), params)
    chex.assert_trees_all_equal(a, b)
    assert not np.array_equal(np.asarray(a.products.det), np.asarray(c.products.det))
    assert not np.array_equal(np.asarray(a.inflow.base), np.asarray(c.inflow.base))


def test_leaves_finite_and_integer_time(params):
    state = jax.jit(env.reset)(jax.random.PRNGKey(5), params)
    step = jax.jit(env.step)
    for a in (1.0, -1.0, 0.2):
        state, obs, r, term, trunc, info = step(state, jnp.float32(a), params)
    for leaf in jax.tree.leaves(state):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    assert bool(jnp.all(jnp.isfinite(obs))) and obs.shape == (env.obs_dim(params),)
    assert state.step.dtype == jnp.int32 and int(state.step) == 3
    assert state.products.det.dtype == jnp.int32
    assert not bool(term) and not bool(trunc)


def test_truncation_at_episode_end():
    p = env.make_params(CFG, episode_s=3.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    step = jax.jit(env.step)
    flags = []
    for _ in range(3):
        state, _, _, term, trunc, _ = step(state, jnp.float32(0.0), p)
        flags.append((bool(term), bool(trunc)))
    assert flags == [(False, False), (False, False), (False, True)]


def test_action_handling(params):
    state = jax.jit(env.reset)(jax.random.PRNGKey(6), params)
    step = jax.jit(env.step)
    s1, *_ = step(state, jnp.float32(jnp.nan), params)
    assert int(s1.counters.actions_nonfinite) == 1 and int(s1.counters.actions_clipped) == 0
    held = env.delays.latest(s1.commands, s1.step - 1 + 9)
    prev = env.delays.latest(state.commands, state.step - 1 + 9)
    assert float(held) == pytest.approx(float(prev))  # previous command held
    s2, *_ = step(s1, jnp.float32(3.0), params)
    assert int(s2.counters.actions_clipped) == 1
    newest = env.delays.latest(s2.commands, s2.step - 1 + 9)
    assert float(newest) == pytest.approx(float(params.v_max))
    s3, *_ = step(s2, jnp.float32(-jnp.inf), params)
    assert int(s3.counters.actions_nonfinite) == 2


def test_the_warm_up_as_an_array_gives_the_static_one(params):
    """With ``warmup_array``, ``warmup_steps`` sets the warm-up in one program for every
    length: a line warmed 10 steps in a config that says 13 s equals, bit for bit, the
    static loop of a config that says 10 s (the module's ``CFG``, whose program the
    other tests compile too), and a batch mixes lengths."""
    key = jax.random.PRNGKey(3)
    reset = jax.jit(env.reset)
    cfg = dataclasses.replace(CFG, warmup_array=True, warmup_s=13.0)
    short, longer = env.make_params(cfg, warmup_steps=10), env.make_params(cfg)
    assert int(short.warmup_steps) == 10 and int(longer.warmup_steps) == 13
    want = reset(key, params)  # the static 10-s loop
    chex.assert_trees_all_equal(reset(key, short), want)
    assert int(want.step) == 0
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), short, longer)
    batch = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))(key, both)
    # Batched parameters round some float ops of the generator differently (as in
    # test_vmap_equals_loop); the counts are exact.
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[0], batch), want)
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[1], batch), reset(key, longer))
    warm_boxes = batch.counters.boxes_entered[:, 1]  # tag 1: entered in the warm-up
    assert int(warm_boxes[1]) > int(warm_boxes[0])
    with pytest.raises(ValueError, match="needs a step"):
        env.make_params(cfg, warmup_steps=0)
    with pytest.raises(ValueError, match="warmup_array=True"):
        env.make_params(CFG, warmup_steps=13)  # the static loop cannot run it


def test_bad_params_refused():
    with pytest.raises(ValueError, match="gamma \\+ delta"):
        env.make_params(delta_s=0.5)
    with pytest.raises(ValueError, match="unknown machine parameter"):
        env.make_params(belt_colour=1.0)
    with pytest.raises(ValueError, match="max_delay_steps"):
        env.make_params(delta_s=20.0)
    with pytest.raises(ValueError, match="whole multiple"):
        EnvConfig(dt=0.03)


@pytest.mark.parametrize("source", ["counter", "vision"])
def test_feed_forward_action_reads_the_measured_inflow(source):
    # The prior of an ff_prior policy, read off the flat observation, is the
    # feed-forward of what the inflow features count: counterff with the counter
    # (the default), the baseline's feed-forward of the detections with the vision.
    from packline import controllers

    params = env.make_params(EnvConfig(inflow_source=source))
    state = jax.jit(env.reset)(jax.random.PRNGKey(11), params)
    step, ff = jax.jit(env.step), jax.jit(env.feed_forward_action)
    counter = source == "counter"
    for _ in range(12):
        state, obs, *_ = step(state, jnp.float32(0.0), params)
        speed = controllers.feed_forward_speed(state, params, counter=counter)
        want = env.action_of_speed(jnp.clip(speed, params.v_min, params.v_max), params)
        np.testing.assert_allclose(ff(obs, params), want, atol=1e-5)
        extra = jnp.concatenate([obs, jnp.ones((7,))])  # trailing critic inputs are ignored
        np.testing.assert_allclose(ff(extra, params), want, atol=1e-5)
    assert ff(obs[None].repeat(3, 0), params).shape == (3,)
    other = controllers.feed_forward_speed(state, params, counter=not counter)
    assert float(other) != float(speed)  # the two counts differ: the test can tell them apart


def test_feed_forward_prior_averages_the_newest_frames():
    # prior_frames F: the matched speed of the inflow features' mean over the newest F
    # frames, built here from a hand-made history of known rates.
    params = env.make_params(EnvConfig(history=4))
    rates = np.array([[100.0, 120.0], [110.0, 130.0], [90.0, 125.0], [130.0, 60.0]])
    frames = np.zeros((4, N_FEATURES), np.float32)
    frames[:, 2:4] = 2.0 * rates / float(params.inflow_hi) - 1.0
    obs = jnp.asarray(frames.reshape(-1))
    ff = jax.jit(env.feed_forward_action, static_argnums=2)
    for n in (1, 2, 4):
        speed = env.matched_speed(jnp.float32(rates[-n:].sum(axis=1).mean() / 60.0), params)
        want = env.action_of_speed(jnp.clip(speed, params.v_min, params.v_max), params)
        np.testing.assert_allclose(ff(obs, params, n), want, atol=1e-5)
    assert float(ff(obs, params, 2)) != float(ff(obs, params, 1))
    np.testing.assert_array_equal(ff(obs, params, 1), jax.jit(env.feed_forward_action)(obs, params))
    with pytest.raises(ValueError, match="prior frames"):
        env.feed_forward_action(obs, params, 5)
