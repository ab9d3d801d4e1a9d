"""The travel table: the segments' sequential sums, bit for bit, one trace under vmap."""

import jax
import jax.numpy as jnp
import numpy as np

from packline import belts, env


def _unrolled(x0, v0, commands, params):
    """The table as the segments unrolled in Python (``belts.travel_table`` before its
    scan): the reference of the order of the sums."""
    cfg = params.cfg
    seg_s = jnp.float32(cfg.control_s)
    rows, x, v = [], x0, v0
    for j in range(commands.shape[0]):
        tau, sgn, v_end, full = belts._segment(v, commands[j], params.a_drive, seg_s)
        rows.append((x, v, tau, sgn, v_end))
        x, v = x + full, v_end
    x_s, v_s, tau, sgn, v_e = (jnp.stack(r)[:, None] for r in zip(*rows))
    s = jnp.arange(cfg.ticks_per_step, dtype=jnp.float32)[None, :] * jnp.float32(cfg.dt)
    s1 = jnp.minimum(s, tau)
    inner = v_s * s1 + 0.5 * sgn * params.a_drive * s1 * s1 + v_e * (s - s1)
    return jnp.concatenate([(x_s + inner).reshape(-1), x[None]]), rows[0][4]


def _inputs(seed, n_segments):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    x0 = jax.random.uniform(k1, (), minval=0.0, maxval=500.0)
    v0 = jax.random.uniform(k2, (), minval=0.0, maxval=0.3)
    commands = jax.random.uniform(k3, (n_segments,), minval=0.0, maxval=0.3)
    return x0, v0, commands


def test_table_is_the_unrolled_sums_bit_for_bit_and_ramps_at_the_drive_limit():
    params = env.make_params()
    n = params.cfg.max_delay_steps + 4
    scan = jax.jit(belts.travel_table)
    unrolled = jax.jit(_unrolled)
    for seed in range(4):
        x0, v0, commands = _inputs(seed, n)
        table, v_next = scan(x0, v0, commands, params)
        ref, ref_v = unrolled(x0, v0, commands, params)
        np.testing.assert_array_equal(np.asarray(table), np.asarray(ref))
        assert float(v_next) == float(ref_v)
        assert table.shape == (n * params.cfg.ticks_per_step + 1,)
        assert float(table[0]) == float(x0)
        # the belt never runs backwards, and a tick's travel is within the speeds' range
        step = np.diff(np.asarray(table, np.float64))
        assert (step >= -1e-4).all() and step.max() <= 0.3 * params.cfg.dt + 1e-4
    # the first segment ramps from v0 towards its command at a_drive at most
    ramp = abs(float(commands[0]) - float(v0))
    expect = min(ramp, float(params.a_drive) * params.cfg.control_s)
    assert np.isclose(abs(float(v_next) - float(v0)), expect, rtol=1e-5, atol=1e-7)


def test_vmap_equals_a_loop():
    params = env.make_params()
    n = params.cfg.max_delay_steps + 4
    x0, v0, commands = jax.vmap(lambda s: _inputs(s, n))(jnp.arange(5))
    tables, v_next = jax.jit(jax.vmap(belts.travel_table, in_axes=(0, 0, 0, None)))(
        x0, v0, commands, params
    )
    one = jax.jit(belts.travel_table)
    for i in range(5):
        t, v = one(x0[i], v0[i], commands[i], params)
        np.testing.assert_array_equal(np.asarray(tables[i]), np.asarray(t))
        assert float(v_next[i]) == float(v)
