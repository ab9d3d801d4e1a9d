"""PPO on the real packaging line: a short run beats the constant nominal speed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from train import ppo
from train.config import PPOConfig
from train.evaluate import _episode
from train.policy import make_policy

penv = pytest.importorskip("packline.env")

EPISODE_S = 300
NOMINAL_ACTION = 2.0 * 0.142 / 0.30 - 1.0  # 0.142 m/s on [0, 0.30] m/s


def _evaluate_both(params, trained_act, keys):
    """`train.evaluate.evaluate`'s episodes (its `_episode`: reset, then EPISODE_S steps,
    vmapped over `keys`) of the trained policy and of the constant nominal action, on
    the same scenarios, in one program (one compile in place of two): a loop over which
    policy acts (`lax.map`), its body the keys' vmapped episodes. The nominal episodes
    act the constant exactly (a select of it), as `constant_action(NOMINAL_ACTION)` does.

    Returns:
        (trained, nominal): dicts of numpy [K] as `evaluate` returns them.
    """

    def run(use_trained, key):
        def act(obs):
            return jnp.where(use_trained, trained_act(obs), jnp.float32(NOMINAL_ACTION))

        return _episode(key, act, EPISODE_S, env=penv, env_params=params)

    def both(flags, keys):
        return jax.lax.map(lambda flag: jax.vmap(lambda k: run(flag, k))(keys), flags)

    out = jax.device_get(jax.jit(both)(jnp.array([True, False]), keys))
    return ({n: v[i] for n, v in out.items()} for i in (0, 1))


def test_short_training_beats_nominal_speed():
    cfg = PPOConfig(
        episode_s=float(EPISODE_S),
        num_envs=8,
        rollout_len=128,
        num_minibatches=4,
        update_epochs=4,
        total_env_steps=8 * 128 * 80,
        hidden_sizes=(64, 64),
        lr=3e-4,
        seed=0,
        log_every=10,
        init_log_std=-0.5,  # a short run needs more exploration than the default
        mu_box=20.0,
        mu_partial=20.0,
        zeta=5.0,
    )
    result = ppo.train(cfg, env=penv, save=False, progress=False)
    params = penv.make_params(**cfg.env_kwargs)
    keys = jax.random.split(jax.random.PRNGKey(20240), 16)  # 16 fixed scenarios
    policy = make_policy(result.state.params, result.state.norm, cfg)
    trained, nominal = _evaluate_both(params, lambda obs: policy.act(obs, params), keys)
    print(
        f"mean return trained {trained['return'].mean():.1f} "
        f"nominal {nominal['return'].mean():.1f}; lost boxes {trained['lost_boxes'].mean()} "
        f"vs {nominal['lost_boxes'].mean()}"
    )
    assert trained["return"].mean() > nominal["return"].mean()
