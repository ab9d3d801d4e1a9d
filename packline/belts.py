"""Product and box belt kinematics, in closed form.

The product belt runs at constant v_P, so a product's position is a function of its
detection tick. The box belt follows the executing command with the drive's
acceleration limit: in control segment j it ramps from its speed at the segment's
start towards the command at a_drive, then holds. Its travel over the committed
segments is tabulated once per control step (the *travel table*); the executed
position at any tick and every plan's prediction read the same table, so a plan made
with committed speeds is exact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from packline.batching import batched_like
from packline.config import EnvParams


def _segment(v0, target, accel, seg_s):
    """Ramp time, end speed and full travel of one segment (all float32)."""
    diff = target - v0
    tau = jnp.minimum(jnp.abs(diff) / accel, seg_s)
    sgn = jnp.sign(diff)
    v_end = v0 + sgn * accel * tau
    full = v0 * tau + 0.5 * sgn * accel * tau * tau + v_end * (seg_s - tau)
    return tau, sgn, v_end, full


def travel_table(x0, v0, commands, params: EnvParams):
    """Cumulative box-belt travel at every tick of the committed segments.

    Args:
        x0: float32 [] travel at the start of the current control step, m.
        v0: float32 [] executed speed at that instant, m/s.
        commands: float32 [S] command executing in each segment from now on.
        params: machine parameters.

    Returns:
        (table, v_next): float32 [S * T + 1] travel at ticks 0..S*T from now, and the
        executed speed at the next control instant, float32 [].
    """
    cfg = params.cfg
    n_ticks = cfg.ticks_per_step
    seg_s = jnp.float32(cfg.control_s)

    def segment(carry, command):  # sequential sums, in order: identical bits every step
        x, v = carry
        tau, sgn, v_end, full = _segment(v, command, params.a_drive, seg_s)
        return (x + full, v_end), (x, v, tau, sgn, v_end)

    start = batched_like((x0, v0), (x0, v0, commands, params.a_drive))  # one trace under vmap
    (x, _), rows = jax.lax.scan(segment, start, commands)
    x_s, v_s, tau, sgn, v_e = (r[:, None] for r in rows)
    s = jnp.arange(n_ticks, dtype=jnp.float32)[None, :] * jnp.float32(cfg.dt)
    s1 = jnp.minimum(s, tau)
    inner = v_s * s1 + 0.5 * sgn * params.a_drive * s1 * s1 + v_e * (s - s1)
    table = (x_s + inner).reshape(-1)
    table = jnp.concatenate([table, x[None]])
    return table, v_e[0, 0]


def travel_at(table: jnp.ndarray, offset) -> jnp.ndarray:
    """Travel at ``offset`` ticks from the table's start (clipped to its end)."""
    return table[jnp.clip(offset, 0, table.shape[0] - 1)]


def product_x(det_tick, tick, params: EnvParams) -> jnp.ndarray:
    """Position of a product detected at ``det_tick`` (x = 0), at ``tick``."""
    return params.v_product * ((tick - det_tick).astype(jnp.float32) * params.cfg.dt)


def box_x(box_index, travel, params: EnvParams) -> jnp.ndarray:
    """Position of box number ``box_index`` when the belt has travelled ``travel``.

    Box n enters at the box infeed when the travel reaches n * pitch.
    """
    return params.box_infeed_x + travel - box_index.astype(jnp.float32) * params.box_pitch
