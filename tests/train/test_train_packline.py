"""PPO on the real packaging line: a short run beats the constant nominal speed."""

from __future__ import annotations

import jax
import pytest

from train import ppo
from train.config import PPOConfig
from train.evaluate import constant_action, evaluate_each
from train.policy import make_policy

penv = pytest.importorskip("packline.env")

EPISODE_S = 300
NOMINAL_ACTION = 2.0 * 0.142 / 0.30 - 1.0  # 0.142 m/s on [0, 0.30] m/s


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
    acts = [lambda obs: policy.act(obs, params), constant_action(NOMINAL_ACTION)]
    trained, nominal = evaluate_each(penv, params, acts, keys, EPISODE_S)  # one program
    print(
        f"mean return trained {trained['return'].mean():.1f} "
        f"nominal {nominal['return'].mean():.1f}; lost boxes {trained['lost_boxes'].mean()} "
        f"vs {nominal['lost_boxes'].mean()}"
    )
    assert trained["return"].mean() > nominal["return"].mean()
