"""Conservation of products and boxes, exact in integers, at every tick."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline.config import EnvConfig

# One control step per tick, so the state is inspected after every tick.
TICK_CFG = EnvConfig(control_s=0.05, max_delay_steps=24, inflow_window_s=10.0, warmup_s=30.0)


@jax.jit
def _per_tick(key, params, actions):
    state = env.reset(key, params)

    def body(s, a):
        s, *_ = env.step(s, a, params)
        p, b = env.balance(s)
        return s, (p, b, s.counters.detected, s.counters.box_overflow, s.counters.overflow_lost)

    return jax.lax.scan(body, state, actions)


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
        else:
            actions = jnp.where(jnp.arange(n) // 40 % 2 == 0, -1.0, 1.0)
        _, (p, b, detected, box_over, prod_over) = _per_tick(key, params, actions)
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
