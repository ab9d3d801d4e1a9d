"""The opt-in slot balance and the prior that feeds back on it, as the trainer carries
them: late options (every earlier file and config unchanged), refused where they cannot
work, recorded in the policy file and acted on by ``Policy.act`` as the rollout does."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import env
from packline.deploy.runtime import PolicyRuntime
from train import networks, ppo, rollout
from train.config import PPOConfig
from train.normalize import init_norm
from train.policy import load_policy, save_policy

FEEDBACK = dict(obs_imbalance=True, prior_kp=0.005, prior_ref=56.0)


def test_the_options_are_late_and_the_defaults_unchanged():
    ref = PPOConfig()
    for key in ("obs_imbalance", "prior_kp", "prior_ref"):
        assert key not in ref.to_dict()
    assert "obs_imbalance" not in ref.env_kwargs and "obs_imbalance" not in ref.env_overrides
    fb = ref.replace(**FEEDBACK)
    assert fb.env_kwargs["obs_imbalance"] is True and fb.env_overrides["obs_imbalance"] is True
    assert PPOConfig.from_dict(fb.to_dict()) == fb
    assert PPOConfig.from_dict(ref.to_dict()) == ref


@pytest.mark.parametrize(
    "bad", [dict(prior_kp=0.005), dict(prior_kp=0.005, obs_imbalance=True, ff_prior=False)]
)
def test_a_feedback_prior_without_the_balance_or_a_prior_is_refused(bad):
    with pytest.raises(ValueError, match="prior_kp"):
        PPOConfig(**bad)


def _untrained(tmp_path, **changes):
    config = PPOConfig(hidden_sizes=(4,), history=2, prior_frames=1, **changes)
    p = env.make_params(**config.env_kwargs)
    actor, full = ppo.input_dims(env, p, config)
    net = ppo.make_network(config, actor)
    params = networks.init_params(net, jax.random.PRNGKey(0), full)
    path = save_policy(str(tmp_path / "policy.msgpack"), params, init_norm(full), config)
    return config, p, actor, path


def test_the_policy_acts_around_the_feedback_prior_as_the_rollout(tmp_path):
    config, p, actor, path = _untrained(tmp_path, **FEEDBACK)
    assert actor == 2 * 11  # ten features and the balance
    policy = load_policy(path)
    assert (policy.prior_kp, policy.prior_ref) == (0.005, 56.0)
    assert load_policy(path).env_overrides["obs_imbalance"] is True
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (6, actor)), jnp.float32)
    obs = obs.at[:, -1].set(jnp.linspace(1.5, 3.0, 6))  # balances of 36-72 products
    prior = rollout.prior_action(obs, env, p, config)
    plain = rollout.prior_action(obs, env, p, config.replace(prior_kp=0.0))
    per_slot = float(p.box_pitch / p.box_capacity_products)
    slow = 0.005 * (np.asarray(obs[:, -1]) * float(p.box_capacity_products) - 56.0) * per_slot
    dv = (np.asarray(plain) - np.asarray(prior)) * float(p.v_max - p.v_min) / 2
    assert dv == pytest.approx(slow, abs=1e-6)  # unclipped here: the speeds stay in range
    mean = policy.act(obs, p) - prior  # the actor's own part: the same with either prior
    without = load_policy(_untrained(tmp_path, obs_imbalance=True)[3])
    assert np.asarray(mean) == pytest.approx(np.asarray(without.act(obs, p) - plain), abs=1e-6)


def test_the_numpy_runtime_refuses_a_file_with_the_balance(tmp_path):
    *_, path = _untrained(tmp_path, **FEEDBACK)
    with pytest.raises(ValueError, match="obs_imbalance"):
        PolicyRuntime.load(path)
