"""The critic's privileged features: shapes, what each block holds, trace mode."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import critic_features as pv
from packline import env
from packline.config import EnvConfig
from tests.packline.helpers import TRACE_CAPACITY, trace_params

# trace_params' capacity: the random line's params have the trace line's shapes, so both
# reset in one compiled program (a random line never reads the padded trace: its state
# is bit for bit the one of the default capacity).
CFG = EnvConfig(warmup_s=20.0, history=5, trace_capacity=TRACE_CAPACITY)


@pytest.fixture(scope="module")
def params():
    return env.make_params(CFG)


@pytest.fixture(scope="module")
def state(params):
    s = jax.jit(env.reset)(jax.random.PRNGKey(11), params)
    step = jax.jit(env.step)
    for a in (0.0, -0.2, 0.1):
        s = step(s, jnp.float32(a), params)[0]
    return s


def _blocks(f, cfg: EnvConfig):
    sizes = [cfg.box_capacity * pv.box_features(cfg), pv.PRODUCT_BINS, 8, cfg.max_delay_steps + 1]
    sizes += [2 * pv.FUTURE_S, 2 * pv.FUTURE_S, 2]
    return np.split(np.asarray(f), np.cumsum(sizes)[:-1])


def test_shape_finite_jit_equals_eager(state, params):
    eager = env.critic_extra(state, params)
    jitted = jax.jit(env.critic_extra)(state, params)
    assert eager.shape == (env.critic_extra_dim(params),) and eager.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(eager)))
    chex.assert_trees_all_close(eager, jitted)


def test_boxes_oldest_first_with_their_fill(state, params):
    boxes, _, _, commands, *_ = _blocks(env.critic_extra(state, params), CFG)
    rows = boxes.reshape(CFG.box_capacity, pv.box_features(CFG))
    b = state.boxes
    tail = int(b.tail) % CFG.box_capacity
    done = np.asarray(b.placed + b.reserved)[tail] / 6.0
    assert rows[0, 0] == 1.0 and np.allclose(rows[0, 2:4], done)
    assert rows[0, 4] == int(b.index[tail]) % 2
    on = rows[:, 0] == 1.0
    assert on.sum() == int(b.active.sum())
    assert np.all(np.diff(rows[on, 1]) < 0)  # oldest (most downstream) first
    assert np.all(rows[~on] == 0.0)
    # Chosen at steps 0, 1, 2, they execute at 9, 10, 11: offsets 6..8 from k = 3.
    warm = 2.0 * float(state.commands[0]) / 0.30 - 1.0
    speeds = [float(env.speed_of_action(a, params)) / 0.15 - 1.0 for a in (0.0, -0.2, 0.1)]
    np.testing.assert_allclose(commands, [warm] * 6 + speeds + speeds[-1:] * 4, atol=1e-6)


def test_future_inflow_shows_a_coming_stoppage(state, params):
    tick = int(state.step) * CFG.ticks_per_step
    start, end = tick + 5 * 20, tick + 9 * 20  # lane 1 stops from +5 s to +9 s
    inflow = state.inflow.replace(
        stop_start=state.inflow.stop_start.at[1, 0].set(start),
        stop_end=state.inflow.stop_end.at[1, 0].set(end),
    )
    blocks = _blocks(env.critic_extra(state.replace(inflow=inflow), params), CFG)
    stopped = blocks[5].reshape(2, pv.FUTURE_S)
    assert stopped[0].sum() == 0.0
    assert list(np.nonzero(stopped[1])[0]) == [5, 6, 7, 8]
    rates = blocks[4].reshape(2, pv.FUTURE_S)
    assert np.all(rates > -1.0) and np.all(rates < 1.0)


def test_trace_mode_has_no_future_inflow():
    times = np.arange(0.0, 60.0, 0.45)
    p = trace_params(times, np.arange(times.size) % 2, CFG)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    blocks = _blocks(env.critic_extra(s, p), CFG)
    assert np.all(blocks[4] == 0.0) and np.all(blocks[5] == 0.0) and np.all(blocks[6] == 0.0)
    assert blocks[0].sum() > 0.0  # the line itself is still shown


def test_actor_extra_is_the_hidden_line_the_critic_sees_first(state, params):
    n = env.actor_extra_dim(params)
    assert n == env.critic_extra_dim(params) - (4 * pv.FUTURE_S + 2)
    actor = jax.jit(env.actor_extra)(state, params)
    assert actor.shape == (n,) and actor.dtype == jnp.float32
    np.testing.assert_array_equal(actor, env.critic_extra(state, params)[:n])
