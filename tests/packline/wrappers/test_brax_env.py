"""The brax adapter equals packline.env; fresh scenarios at truncation."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from packline import env
from packline.config import EnvConfig
from packline.wrappers.brax_env import (
    RESET_STREAM,
    VALUE_OBS_KEY,
    FreshResetWrapper,
    PacklineEnv,
    wrap_for_training,
)

EPISODE_STEPS = 3
LINES = 2


@pytest.fixture(scope="module")
def params():
    # One planning attempt per tick (the default 3): a quarter less to compile.
    cfg = EnvConfig(warmup_s=10.0, history=5, plan_attempts=1)
    return env.make_params(cfg, episode_s=float(EPISODE_STEPS))


@pytest.fixture(scope="module")
def line(params):
    return PacklineEnv(params, privileged=True)


@pytest.fixture(scope="module")
def single(line, params):
    """Jitted (adapter, packline.env) pairs: reset(key) and step(state, action [1])."""

    def reset(key):
        return line.reset(key), env.reset(key, params)

    def step(state, action):
        ref = env.step(state.pipeline_state, action[0], params)
        return line.step(state, action), ref, env.critic_extra(ref[0], params)

    return jax.jit(reset), jax.jit(step)


def test_reset_and_step_equal_packline_env(line, params, single):
    reset, step = single
    assert isinstance(line, Env) and line.action_size == 1 and line.backend == "packline"
    d = env.obs_dim(params)
    assert line.observation_size["state"] == (d,)
    state, ref = reset(jax.random.PRNGKey(3))
    assert isinstance(state, State)
    chex.assert_trees_all_equal(state.pipeline_state, ref)
    np.testing.assert_array_equal(state.obs["state"], env.observe(ref, params))
    assert float(state.done) == 0.0 and float(state.info["truncation"]) == 0.0
    for a in (0.2, -0.4):
        before = state
        state, (s_ref, obs, r, term, trunc, info), extra = step(state, jnp.array([a], jnp.float32))
        chex.assert_trees_all_equal(state.pipeline_state, s_ref)
        np.testing.assert_array_equal(state.obs["state"], obs)
        np.testing.assert_array_equal(state.obs[VALUE_OBS_KEY], jnp.concatenate([obs, extra]))
        assert float(state.reward) == float(r)
        assert not bool(term) and not bool(trunc) and float(state.done) == 0.0
        for k in ("lost_products", "lost_empty_boxes", "packed_products"):
            assert float(state.metrics[k]) == float(info[k])
        assert float(state.info["steps"]) == float(before.info["steps"]) + 1.0
        np.testing.assert_array_equal(state.info["reset_key"], before.info["reset_key"])


def test_fresh_scenario_at_truncation(line, params, single):
    reset, step = single
    wrapped = wrap_for_training(line)
    assert isinstance(wrapped, FreshResetWrapper)
    keys = jax.random.split(jax.random.PRNGKey(5), LINES)
    # The wrapper's reset is brax's VmapWrapper of the adapter's: the stacked lines.
    state = jax.tree.map(lambda *x: jnp.stack(x), *[reset(k)[0] for k in keys])
    shapes = jax.tree.map(lambda x: (x.shape, x.dtype), jax.eval_shape(wrapped.reset, keys))
    assert shapes == jax.tree.map(lambda x: (x.shape, x.dtype), state)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def wstep(s, a):
        return wrapped.step(s, a)

    def take(tree, i):  # line i, indexed on the host: no program to compile per tree
        return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[i]), tree)

    first = state.pipeline_state
    actions = jnp.array([[0.1], [-0.3]], jnp.float32)
    for k in range(1, EPISODE_STEPS + 2):
        prev, state = state, wstep(state, actions)
        done = k == EPISODE_STEPS
        np.testing.assert_array_equal(state.done, float(done))
        np.testing.assert_array_equal(state.info["truncation"], float(done))
        np.testing.assert_array_equal(state.info["steps"], float(k if done else k % EPISODE_STEPS))
        for i in range(LINES):  # each line: the adapter's own step (vmap equals a loop)
            solo, _, _ = step(take(prev, i), actions[i])
            assert float(state.reward[i]) == float(solo.reward)
            if not done:
                chex.assert_trees_all_equal(take(state, i), solo)
                continue
            # The fresh line: packline's reset from the key the ended episode carried.
            fresh, ref = reset(jax.random.fold_in(keys[i], RESET_STREAM))
            line_i = take(state.pipeline_state, i)
            chex.assert_trees_all_equal(line_i, ref)
            np.testing.assert_array_equal(state.info["reset_key"][i], fresh.info["reset_key"])
            assert float(state.info["episode_metrics"]["length"][i]) == EPISODE_STEPS
            assert int(line_i.step) == 0
        if done:  # a new scenario, not the first one replayed (brax's AutoResetWrapper)
            assert not np.array_equal(state.pipeline_state.inflow.rate, first.inflow.rate)
            assert not np.array_equal(state.pipeline_state.key, first.key)
    np.testing.assert_array_equal(state.info["episode_metrics"]["length"], 1.0)


def test_wrap_for_training_refuses_what_it_cannot_do(line):
    with pytest.raises(ValueError, match="episode_length"):
        wrap_for_training(line, episode_length=line.episode_length + 1)
    with pytest.raises(ValueError, match="action_repeat"):
        wrap_for_training(line, action_repeat=2)
    assert wrap_for_training(line, episode_length=line.episode_length).unwrapped is line


def test_the_machine_comes_as_a_make_params_keyword_as_for_gymnasium():
    """``PacklineEnv(machine="tray")``: the tray packer's line (one lane, 8 + 1 features a
    frame); params and keywords together, or a bad machine, are refused (no compiling)."""
    tray = PacklineEnv(machine="tray", privileged=True, delta_s=2.0)
    cfg = tray.params.cfg
    assert (cfg.n_lanes, cfg.n_robots, cfg.n_layers) == (1, 2, 1)
    assert float(tray.params.delta_s) == 2.0 and tray.privileged
    assert tray.observation_size["state"] == (cfg.history * 9,)
    assert float(PacklineEnv(machine="tray").params.delta_s) == 3.0  # the file's delta
    with pytest.raises(ValueError, match="not both"):
        PacklineEnv(tray.params, machine="tray")
    with pytest.raises(ValueError, match="no such machine file"):
        PacklineEnv(machine="no_such_line")
