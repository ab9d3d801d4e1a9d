"""eval.bench: the trainer benchmark's figures and the CLI's refusals."""

from __future__ import annotations

import pytest

from eval import bench
from train.config import PPOConfig


def test_trainer_benchmark_times_whole_updates():
    cfg = PPOConfig(
        history=3,
        num_envs=2,
        rollout_len=2,
        num_minibatches=1,
        update_epochs=1,
        hidden_sizes=(8,),
        total_env_steps=3 * 4,
    )
    r = bench.trainer_benchmark(2, cfg)
    assert r["update_s"] > 0
    assert r["env_steps_per_s"] == pytest.approx(cfg.batch_size / r["update_s"])
    assert r["training_s"] == pytest.approx(cfg.num_updates * r["update_s"])
    assert r["total_env_steps"] == 12 and r["devices"] >= 1


def test_cli_refuses_no_repeats(capsys):
    with pytest.raises(SystemExit) as err:
        bench.main(["--trainer", "--repeats", "0"])
    assert err.value.code == 2
    assert "--repeats must be >= 1" in capsys.readouterr().err
