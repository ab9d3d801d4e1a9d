"""The penalty reward of the spec (and the paper's eq. 3, plus partly filled boxes)."""

from __future__ import annotations

import jax.numpy as jnp

from packline.config import EnvParams


def reward(lost_products, lost_empty, lost_partial, dv, params: EnvParams) -> jnp.ndarray:
    """-mu_prod P_l - mu_box B_le - mu_partial B_lp - zeta |v_B[k] - v_B[k-1]|.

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
    ).astype(jnp.float32)
