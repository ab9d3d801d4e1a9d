"""The reward: the spec's penalties, and the optional hinge on the acceleration limit."""

import jax.numpy as jnp
import pytest

from packline import env
from packline.reward import reward


def _r(dv, **weights):
    p = env.make_params(mu_prod=1.0, mu_box=5.0, mu_partial=7.0, zeta=5.0, **weights)
    return float(reward(jnp.int32(2), jnp.int32(1), jnp.int32(3), jnp.float32(dv), p))


def test_the_spec_reward_by_default():
    assert _r(0.02) == pytest.approx(-(2 + 5 + 21 + 5 * 0.02))
    assert _r(0.08) == pytest.approx(-(2 + 5 + 21 + 5 * 0.08))  # the spec: no limit seen


@pytest.mark.parametrize("dv, over", [(0.08, 0.03), (-0.08, 0.03), (0.04, 0.0), (0.05, 0.0)])
def test_the_hinge_prices_a_change_beyond_a_max_per_step(dv, over):
    spec = _r(dv)
    assert _r(dv, mu_accel=100.0) == pytest.approx(spec - 100.0 * over, abs=1e-5)
