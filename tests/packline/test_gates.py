"""packline.gates: a stage skipped on a tick with nothing to do leaves the bits of running it."""

import jax
import jax.numpy as jnp
import numpy as np

from packline import env, gates, products, robots, scenarios, scheduler
from packline.config import EnvConfig
from tests.packline.helpers import TRACE_CAPACITY, run

GATED = (robots, scheduler, products, scenarios)  # every module that skips through when_any


def test_when_any_decides_per_line_alone_and_per_batch_under_vmap():
    def fn(x):
        return x + 1

    def idle(x):
        return x

    assert int(gates.when_any(jnp.bool_(True), fn, idle, jnp.int32(1))) == 2
    assert int(gates.when_any(jnp.bool_(False), fn, idle, jnp.int32(1))) == 1
    batched = jax.vmap(lambda a, x: gates.when_any(a, fn, idle, x))
    xs = jnp.array([1, 5])
    # one active line runs fn on every line (by contract fn is idle where it has no work)
    np.testing.assert_array_equal(batched(jnp.array([False, True]), xs), [2, 6])
    np.testing.assert_array_equal(batched(jnp.array([False, False]), xs), [1, 5])
    above = jax.vmap(lambda a, x: gates.when_any(a, fn, idle, x, max_batch=1))
    np.testing.assert_array_equal(above(jnp.array([False, False]), xs), [2, 6])  # no cond


def _roll(n: int):
    """A new jitted ``roll(params, key)`` (a new function: traced afresh): one line
    from a reset, ``n`` steps of random actions (``helpers.run``'s ``"random"`` kind's
    draws), the final state."""

    def roll(params, key):
        k_reset, k_act = jax.random.split(key)

        def body(k, s):
            a = jax.random.uniform(jax.random.fold_in(k_act, k), (), minval=-1.0, maxval=1.0)
            return env.step(s, a, params)[0]

        return jax.lax.fori_loop(0, n, body, env.reset(k_reset, params))

    return jax.jit(roll)


def test_every_skip_gives_the_bits_of_running_the_stage(monkeypatch):
    """One line (where every gate is a real branch) against the same line with every
    stage run on every tick: places, picks, re-plans, plan attempts, inserts and the
    inflow's gap draws. Cycle jitter and stops make invalidated places, re-plans and
    bounced picks happen, so every idle branch stands in for its stage somewhere."""
    # The gated line is helpers.run's (traced here before the gates are replaced): at
    # TRACE_CAPACITY its program is the one test_scenarios and test_stops_startups
    # compile for their randomised lines (which never read the padded trace).
    params = env.make_params(EnvConfig(trace_capacity=TRACE_CAPACITY), cycle_cv=0.08, stop_prob=0.5)
    key, n = jax.random.PRNGKey(5), 120
    gated = run(params, key, "random", n)

    def always(active, fn, idle, *operands, max_batch=None):
        return fn(*operands)

    for module in GATED:
        monkeypatch.setattr(module, "when_any", always)
    ungated = _roll(n)(params, key)
    c = gated.counters
    assert int(jnp.sum(c.invalidated)) > 0 and int(jnp.sum(c.replanned)) > 0
    assert int(jnp.sum(c.packed)) > 0
    for (path, a), b in zip(
        jax.tree_util.tree_flatten_with_path(gated)[0], jax.tree_util.tree_leaves(ungated)
    ):
        a, b = np.asarray(a), np.asarray(b)
        assert a.tobytes() == b.tobytes(), jax.tree_util.keystr(path)
