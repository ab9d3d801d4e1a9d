"""The penalty reward of the spec (and the paper's eq. 3, plus partly filled boxes)."""

from __future__ import annotations

import jax.numpy as jnp

from packline.config import EnvParams


def reward(lost_products, lost_empty, lost_partial, dv, params: EnvParams) -> jnp.ndarray:
    """-mu_prod P_l - mu_box B_le - mu_partial B_lp - zeta |v_B[k] - v_B[k-1]|
    - mu_accel max(|v_B[k] - v_B[k-1]| - a_max dk, 0).

    The last term is not the spec's (``mu_accel`` 0 by default): the zeta term prices
    a ramp by its height whatever its steepness, so nothing in the spec's reward sees
    the acceleration limit; this hinge prices each step's command change beyond what
    the belt may do in a control step (``results/stops_study.md``).

    Args:
        lost_products, lost_empty, lost_partial: int32 [] this control step.
        dv: float32 [] change of the agent's committed speed, m/s.
        params: machine parameters (weights).

    Returns:
        float32 [] reward.
    """
    return (
        -params.mu_prod * lost_products
        - params.mu_box * lost_empty
        - params.mu_partial * lost_partial
        - params.zeta * jnp.abs(dv)
        - params.mu_accel * jnp.maximum(jnp.abs(dv) - params.a_max * params.cfg.control_s, 0.0)
    ).astype(jnp.float32)
