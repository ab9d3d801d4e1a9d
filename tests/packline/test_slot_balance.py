"""The slot balance in the observation (``EnvConfig.obs_imbalance``) and the prior that
feeds back on it: the frame's last feature is ``counterff:fb``'s imbalance, the other
features are the spec's frame bit for bit, and the prior is ``counterff:fb``'s target."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from packline import engineered, env
from packline.config import EnvConfig
from tests.packline.helpers import synthetic_trace, trace_params

CFG = EnvConfig(warmup_s=5.0, history=5)


@pytest.fixture(scope="module")
def lines():
    times, lanes = synthetic_trace([(200.0, 127.5)], 60.0, seed=3)
    plain = trace_params(times, lanes, CFG)
    with_balance = trace_params(times, lanes, dataclasses.replace(CFG, obs_imbalance=True))
    return plain, with_balance


def _steps(p, n, speed=0.142):
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    step = jax.jit(env.step)
    out = [state]
    for k in range(n):
        # a belt a little slow, then a little fast: the balance moves both ways
        v = speed * (0.97 if k < n // 2 else 1.03)
        state, *_ = step(state, env.action_of_speed(jnp.float32(v), p), p)
        out.append(state)
    return out


def test_the_frame_ends_with_the_imbalance_and_keeps_the_spec_frame(lines):
    plain, with_balance = lines
    assert plain.cfg.n_features == 10 and with_balance.cfg.n_features == 11
    assert env.obs_dim(with_balance) == 5 * 11
    a, b = _steps(plain, 16), _steps(with_balance, 16)
    seen = set()
    for sa, sb in zip(a, b):
        assert jnp.array_equal(sb.history[:, :10], sa.history)  # the same line, bit for bit
        want = float(engineered.imbalance(sb, with_balance))
        got = float(sb.history[-1, -1] * with_balance.box_capacity_products)
        assert got == pytest.approx(want, abs=1e-4)
        seen.add(round(want, 3))
    assert len(seen) > 3  # it moves with the line


def test_the_feedback_prior_is_counterff_fb_without_its_filter(lines):
    _, p = lines
    kp, ref = 0.05, 50.0
    fb = engineered.feedback(kp=kp, ref=ref)  # tau 0: no filter
    for state in _steps(p, 12)[1:]:
        obs = env.observe(state, p)
        prior = float(env.feed_forward_action(obs, p, 1, kp, ref))
        assert prior == pytest.approx(float(fb(state, p)), abs=1e-5)
        plain = float(env.feed_forward_action(obs, p, 1))
        assert plain == pytest.approx(float(engineered.feedback(kp=0.0)(state, p)), abs=1e-5)
        if abs(float(engineered.imbalance(state, p)) - ref) > 1.0:
            assert prior != pytest.approx(plain, abs=1e-6)


def test_a_feedback_prior_needs_the_balance_in_the_observation(lines):
    plain, _ = lines
    obs = jnp.zeros(env.obs_dim(plain))
    with pytest.raises(ValueError, match="obs_imbalance"):
        env.feed_forward_action(obs, plain, 1, 0.005, 56.0)
