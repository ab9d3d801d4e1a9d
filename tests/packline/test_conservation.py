"""Conservation of products and boxes, exact in integers, at every tick."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline import metrics as mt
from packline import scenarios as sc
from packline.config import EnvConfig
from tests.packline.helpers import TRACE_CAPACITY, per_tick, trace_params

# One control step per tick, so the state is inspected after every tick.
TICK_CFG = EnvConfig(control_s=0.05, max_delay_steps=24, inflow_window_s=10.0, warmup_s=30.0)


@pytest.mark.parametrize("pattern", ["random", "stop", "full", "flip"])
def test_conservation_every_tick(pattern):
    params = env.make_params(TICK_CFG, gamma_s=1.0, delta_s=0.0)
    n = 2400  # 120 s of ticks
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        if pattern == "random":
            actions = jax.random.uniform(jax.random.fold_in(key, 1), (n,), minval=-1, maxval=1)
        elif pattern == "stop":
            actions = -jnp.ones((n,))
        elif pattern == "full":
            actions = jnp.ones((n,))
        else:  # strong float32 like the others (``where`` of Python floats is weak-typed):
            # one per_tick program for all four patterns
            actions = jnp.where(jnp.arange(n) // 40 % 2 == 0, -1.0, 1.0).astype(jnp.float32)
        _, out = per_tick(key, params, actions)
        p, b, detected = out["products"], out["boxes"], out["detected"]
        box_over, prod_over = out["box_overflow"], out["overflow_lost"]
        assert p.dtype == jnp.int32 and b.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(p), 0)
        np.testing.assert_array_equal(np.asarray(b), 0)
        assert int(detected[-1, 0]) > 400  # products kept coming in
        assert int(box_over[-1]) == 0 and int(np.asarray(prod_over[-1]).sum()) == 0


def test_conservation_default_tick_many_seeds():
    """Default control step, vmapped over 16 seeds, random and extreme actions."""
    params = env.make_params()
    keys = jax.random.split(jax.random.PRNGKey(7), 16)

    @jax.jit
    def run(keys, actions):
        def one(key, acts):
            s = env.reset(key, params)

            def body(s, a):
                s, *_ = env.step(s, a, params)
                return s, env.balance(s)

            return jax.lax.scan(body, s, acts)

        return jax.vmap(one)(keys, actions)

    acts = jax.random.uniform(jax.random.PRNGKey(3), (16, 300), minval=-1.5, maxval=1.5)
    acts = acts.at[:4].set(-1.0).at[4:8].set(1.0)
    final, (p, b) = run(keys, acts)
    np.testing.assert_array_equal(np.asarray(p), 0)
    np.testing.assert_array_equal(np.asarray(b), 0)
    c = final.counters
    assert int(jnp.sum(c.box_overflow)) == 0
    assert int(jnp.sum(c.overflow_lost)) == 0
    assert int(jnp.sum(c.actions_clipped)) > 0  # the out-of-range ones were flagged


def _tiny_infeed(params, capacity):
    """``params`` with an infeed ring of ``capacity``: past the host check, as by replace."""
    return params.replace(cfg=dataclasses.replace(params.cfg, infeed_capacity=capacity))


@jax.jit
def _per_step(params):
    state = env.reset(jax.random.PRNGKey(0), params)

    def body(s, _):
        s, *_ = env.step(s, jnp.float32(0.0), params)
        c = s.counters
        direct = c.counted - c.detected - sc.on_infeed(s.inflow)  # what the ring lacks
        return s, (env.balance(s), env.infeed_balance(s), direct, c.infeed_overflow)

    return jax.lax.scan(body, state, None, length=40)


def test_a_full_infeed_drops_and_counts_every_product_it_cannot_hold():
    """Lane 0 brings four products within 0.3 s to a ring of two: two are dropped.

    With a 1 s lead the warm-up's products (one every 2 s) never fill the ring; the
    four pass the counter at 9.0-9.3 s onto an empty infeed, the first two are
    stored and detected, the last two counted, dropped and never detected. The
    products' conservation holds (they never entered the machine), and so does the
    infeed's account with them.
    """
    times = np.array([10.0, 10.1, 10.2, 10.3, 20.0])
    lanes = np.array([0, 0, 0, 0, 1])
    p = _tiny_infeed(trace_params(times, lanes, counter_lead_s=1.0), 2)
    assert p.cfg.trace_capacity == TRACE_CAPACITY  # the next test's config
    final, ((p_res, b_res), infeed_res, direct, overflow) = _per_step(p)
    np.testing.assert_array_equal(np.asarray(p_res), 0)
    np.testing.assert_array_equal(np.asarray(b_res), 0)
    np.testing.assert_array_equal(np.asarray(infeed_res), 0)
    np.testing.assert_array_equal(np.asarray(direct), np.asarray(overflow))
    c = final.counters
    np.testing.assert_array_equal(np.asarray(c.infeed_overflow), [2, 0])
    np.testing.assert_array_equal(np.asarray(final.inflow.infeed.dropped), [2, 0])
    assert int(c.counted[0]) == 5 and int(c.detected[0]) == 3
    assert int(mt.summary(c)["infeed_overflow"]) == 2


def test_conservation_holds_with_a_randomised_infeed_overflowing():
    """A randomised episode on a ring of 2 (17 products of a lane are on the infeed):
    every product the ring cannot hold is counted, warm-up and run, never lost silently.

    The config is the previous test's (a ring of 2, room for a 2048-product trace that
    the randomised inflow leaves unused), so both run one compiled ``_per_step``."""
    cfg = EnvConfig(trace_capacity=TRACE_CAPACITY)
    final, ((p_res, b_res), infeed_res, direct, overflow) = _per_step(
        _tiny_infeed(env.make_params(cfg), 2)
    )
    np.testing.assert_array_equal(np.asarray(p_res), 0)
    np.testing.assert_array_equal(np.asarray(b_res), 0)
    np.testing.assert_array_equal(np.asarray(infeed_res), 0)
    np.testing.assert_array_equal(np.asarray(direct), np.asarray(overflow))
    assert int(overflow[-1, 0]) > 50 and int(overflow[-1, 1]) > 10
    assert np.all(np.diff(np.asarray(overflow), axis=0) >= 0)
