"""eval.peers.brax_ppo: brax's own ppo.train runs on the adapter (a smoke test, tiny budget)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.peers import brax_ppo as bp
from packline import env
from packline.config import EnvConfig
from packline.wrappers.brax_env import PacklineEnv
from train.config import PPOConfig

# 8 lines x 16 steps per update, 4 updates (brax: 4 epochs of one training step).
CONFIG = PPOConfig(
    num_envs=8,
    rollout_len=16,
    num_minibatches=2,
    update_epochs=2,
    total_env_steps=8 * 16 * 4,
    log_every=1,
)
EPISODE_S = 24.0  # episodes end (and lines reset to new scenarios) within the run


def test_brax_ppo_train_runs_on_the_adapter(tmp_path):
    params = env.make_params(
        EnvConfig(warmup_s=5.0, history=5, plan_attempts=1), episode_s=EPISODE_S
    )
    line = PacklineEnv(params, privileged=True)
    seen = []  # after_epoch runs after each epoch, with its report (eval.bench's turns)
    res = bp.run_brax(line, CONFIG, progress=False, after_epoch=seen.append)
    assert seen == res["epochs"]
    assert res["env_steps"] == CONFIG.num_updates * CONFIG.batch_size
    assert [e["env_steps"] for e in res["epochs"]] == [128, 256, 384, 512]
    assert res["env_steps_per_s"] > 0 and res["compile_s"] > 0
    # The training epoch compiles once, in the first epoch (see replicate_on_pmap_axis).
    assert res["later_compile_s"] < 0.25 * res["compile_s"]
    assert res["wall_s"] >= res["train_s"] >= res["first_epoch_s"] > 0
    leaves = jax.tree_util.tree_leaves(res["params"])
    assert leaves and all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in leaves)
    # Training episodes ended (24 steps each) and brax's episode logger saw them.
    assert res["episode"]["episode/length"] == EPISODE_S
    obs = jax.jit(lambda k: line.reset(k).obs["state"])(jax.random.PRNGKey(7))
    for x in (obs, obs + 50.0, -obs - 50.0):  # also far outside the observed range
        a = float(res["act"](x))
        assert np.isfinite(a) and -1.0 <= a <= 1.0
    path = tmp_path / bp.PARAMS_FILE
    bp.save_params(path, res["params"])
    back = bp.load_params(path, res["params"])
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), back, res["params"]))


def test_brax_kwargs_map_our_defaults():
    cfg = PPOConfig()
    kw = bp.brax_kwargs(cfg, 1800)
    assert kw["num_envs"] == cfg.num_envs and kw["unroll_length"] == cfg.rollout_len
    # One brax training step collects exactly one of our updates' batches.
    steps = kw["batch_size"] * kw["unroll_length"] * kw["num_minibatches"]
    assert steps == cfg.batch_size
    assert kw["num_timesteps"] == cfg.num_updates * cfg.batch_size
    # The epochs split the updates evenly (610 updates: 10 epochs of 61).
    assert cfg.num_updates % (kw["num_evals"] - 1) == 0 and kw["num_evals"] == 11
    assert (kw["learning_rate"], kw["discounting"], kw["gae_lambda"]) == (3e-4, 0.99, 0.95)
    assert kw["wrap_env"] is False and kw["run_evals"] is False
    with pytest.raises(ValueError, match="num_envs"):
        bp.brax_kwargs(cfg.replace(num_envs=12, num_minibatches=8), 1800)
    with pytest.raises(ValueError, match="unknown"):
        bp.make_config(bogus=1)


def test_cli_refuses_bad_input(capsys):
    assert bp.main(["--total-steps", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: total_steps")
