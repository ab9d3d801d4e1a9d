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


def test_table_has_every_peer_ratio_and_target():
    r = {
        "sim_seconds_per_wall_second": {
            "1": 900.0,
            "64": 20_000.0,
            "1024": 50_000.0,
            "4096": 60_000.0,
        },
        "ms_per_sim_s": {"baseline": 0.5, "rl": 0.8},
        "compile_s": {"lines 1": 3.0},
        "simpy_ms_per_sim_s": 2.0,
        "train_env_steps_per_s": 10_000.0,
        "brax_train_env_steps_per_s": 5_000.0,
        "gymnasium_sb3_env_steps_per_s": None,  # a peer not run
    }
    r["ratios"] = bench.ratios(r)
    assert r["ratios"]["ms_per_sim_s_ours_over_simpy"] == pytest.approx(0.25)
    assert r["ratios"]["train_env_steps_per_s_ours_over_brax"] == pytest.approx(2.0)
    assert r["ratios"]["train_env_steps_per_s_ours_over_sb3"] is None
    text = bench.format_table(r)
    assert "60,000" in text and "not met: 60% of it" in text and "8.0x over" in text
    assert "SB3" in text and "not run" in text and "compilation, apart: lines 1 3.0 s" in text


def test_one_line_runs_on_one_device():
    r = bench.benchmark(1, 2, 1)
    assert r["devices"] == 1 and r["sim_s_per_wall_s"] > 0 and r["compile_s"] >= 0


def test_computation_time_writes_the_log_simpy_reads(tmp_path):
    trace = tmp_path / "short.csv"
    trace.write_text("time_s,lane\n" + "".join(f"{0.5 * i:.3f},{i % 2}\n" for i in range(40)))
    r = bench.computation_time("baseline", str(trace), 1, str(tmp_path / "log"))
    assert r["ms_per_sim_s"] > 0 and r["compile_s"] >= 0
    assert (tmp_path / "log" / "short.profile.csv").is_file()
