"""Machine times converted to integer ticks (time is always tick x dt)."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from packline.config import EnvParams


@struct.dataclass
class Ticks:
    """Integer tick counts derived from :class:`EnvParams` (int32 unless noted)."""

    enter: jnp.ndarray  # [4] detection -> product enters robot r's pick window
    exit: jnp.ndarray  # [4] detection -> product leaves robot r's pick window
    plan: jnp.ndarray  # [] detection -> planning point
    checkout: jnp.ndarray  # [] detection -> product checkout (lost if unassigned)
    pick: jnp.ndarray  # [] cycle start -> pick
    place: jnp.ndarray  # [] pick -> place (nominal)
    cycle: jnp.ndarray  # [] nominal cycle
    cycle_min: jnp.ndarray  # [] shortest jittered cycle
    hold: jnp.ndarray  # [] longest hold after the planned place
    delay_steps: jnp.ndarray  # [] (gamma + delta) / dk, control steps
    gamma_steps: jnp.ndarray  # [] gamma / dk, control steps
    lead: jnp.ndarray  # [] infeed counter -> vision (detection)


def to_ticks(seconds, dt: float) -> jnp.ndarray:
    """Round seconds to whole ticks (int32)."""
    return jnp.round(jnp.asarray(seconds) / dt).astype(jnp.int32)


def ticks(params: EnvParams) -> Ticks:
    """Derive every tick count the simulator needs from ``params``."""
    dt, dk = params.cfg.dt, params.cfg.control_s
    vp = params.v_product
    cycle = to_ticks(params.cycle_s, dt)
    pick = to_ticks(params.pick_at_s, dt)
    return Ticks(
        enter=to_ticks((params.robot_x - params.pick_half) / vp, dt),
        exit=to_ticks((params.robot_x + params.pick_half) / vp, dt),
        plan=to_ticks(params.plan_x / vp, dt),
        checkout=to_ticks(params.product_checkout_x / vp, dt),
        pick=pick,
        place=cycle - pick,
        cycle=cycle,
        cycle_min=to_ticks(params.cycle_min_s, dt),
        hold=to_ticks(params.hold_s, dt),
        delay_steps=jnp.round((params.gamma_s + params.delta_s) / dk).astype(jnp.int32),
        gamma_steps=jnp.round(params.gamma_s / dk).astype(jnp.int32),
        lead=to_ticks(params.counter_lead_s, dt),
    )
