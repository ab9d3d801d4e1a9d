"""eval.bench: the trainer benchmark's figures and the CLI's refusals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from eval import bench
from packline import env
from train.config import PPOConfig


def test_trainer_benchmark_times_whole_updates():
    cfg = PPOConfig(
        history=3,
        prior_frames=3,
        num_envs=2,
        rollout_len=2,
        num_minibatches=1,
        update_epochs=1,
        hidden_sizes=(8,),
        total_env_steps=3 * 4,
    )
    r = bench.trainer_benchmark(2, cfg, bare=False)  # the bare roll: one compile more
    assert r["update_s"] > 0 and r["env_s"] > 0 and r["bare_env_s"] is None
    assert r["beyond_env_s"] == pytest.approx(r["update_s"] - r["env_s"])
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
        "train_update_s": 1.0,  # a batch of 10,000 env steps
        "train_env_s": 0.8,
        "train_beyond_env_s": 0.2,
        "brax_train_env_steps_per_s": 5_000.0,  # so 2 s an update, 1.2 s beyond the env
        "gymnasium_sb3_env_steps_per_s": None,  # a peer not run
        "deploy": {
            "action_us": {"numpy": {"median_us": 40.0, "p99_us": 90.0}},
            "round_trip_ms": {"median": 6.0, "p99": 12.0},
        },
        "fraction_of_tick_limit": 60_000.0 / bench.TICK_LIMIT_SIM_S_PER_S,
    }
    r["ratios"] = bench.ratios(r)
    rt = r["ratios"]
    assert rt["ms_per_sim_s_ours_over_simpy"] == pytest.approx(0.25)
    assert rt["simpy_over_ours_baseline"] == pytest.approx(4.0)
    assert rt["simpy_over_ours_rl"] == pytest.approx(2.5)
    assert rt["train_env_steps_per_s_ours_over_brax"] == pytest.approx(2.0)
    assert rt["train_env_steps_per_s_ours_over_sb3"] is None
    assert rt["brax_beyond_env_s"] == pytest.approx(1.2)
    assert rt["beyond_env_ours_over_brax"] == pytest.approx(0.2 / 1.2)
    r["targets"] = bench.targets(r)
    met = {t["name"]: t["met"] for t in r["targets"]}
    assert met["sim_s_per_wall_s_1024"] is True  # 60 k at 4096 lines
    assert met["ms_per_sim_s_baseline"] is False and met["simpy_over_ours_rl"] is True
    assert met["train_ours_over_brax"] is True and met["beyond_env_ours_over_brax"] is True
    assert met["deploy_numpy_action_us"] is True and met["deploy_round_trip_median_ms"] is False
    assert met["deploy_round_trip_p99_ms"] is True
    text = bench.format_table(r)
    assert "60,000" in text and "NOT met" in text and "fraction of the recounted tick limit" in text
    assert "SB3" in text and "not run" in text and "compilation, apart: lines 1 3.0 s" in text
    assert "40.0 / 90.0" in text and "6.00 / 12.00" in text


def test_paired_timings_judge_the_trainer_ratio():
    """With ours and brax's updates timed in turns, the ratio and the work beyond the
    env come from those turns, not from the lone trainer stage's timing."""
    r = {
        "ms_per_sim_s": {"baseline": 0.5, "rl": 0.5},
        "train_env_steps_per_s": 1_000.0,  # the lone stage, at another minute: ignored
        "train_update_s": 10.0,
        "train_env_s": 9.0,
        "train_beyond_env_s": 1.0,
        "brax_train_env_steps_per_s": 8_000.0,
        "trainer_paired": {
            "ours_s": 1.0,
            "brax_s": 1.25,
            "env_median_s": 0.6,
            "ours_env_steps_per_s": 10_000.0,
            "brax_env_steps_per_s": 8_000.0,
            "bare_env_median_s": 0.5,  # the same lines one at a time, no trainer input
        },
        "trainer_paired_one_at_a_time": {"ours_s": 1.0, "brax_s": 1.1},  # brax's lines mapped
        "compile_s": {"trainer": 30.0},
    }
    rt = bench.ratios(r)
    assert rt["train_env_steps_per_s_ours_over_brax"] == pytest.approx(1.25)
    assert rt["brax_update_s"] == pytest.approx(1.25)
    assert rt["brax_beyond_env_s"] == pytest.approx(0.65)
    assert rt["beyond_env_ours_over_brax"] == pytest.approx(0.4 / 0.65)
    assert rt["train_ours_over_brax_one_at_a_time"] == pytest.approx(1.1)
    assert rt["rollout_env_over_bare_env"] == pytest.approx(1.2)
    r["ratios"] = rt
    r["sim_seconds_per_wall_second"] = {"1024": 1.0}
    met = {t["name"]: (t["value"], t["met"]) for t in bench.targets(r)}
    assert met["train_ours_over_brax"] == (pytest.approx(1.25), False)  # 1.5 wanted
    assert met["train_ours_over_brax_each"] == (pytest.approx(1.1), True)
    assert met["rollout_env_over_bare_env"] == (pytest.approx(1.2), True)
    minutes = (PPOConfig().num_updates * 1.0 + 30.0) / 60.0  # 610 updates of 1 s
    assert met["default_training_min"] == (pytest.approx(minutes), False)
    assert met["tick_limit_fraction_1024"] == (None, None)  # not run one at a time


def test_paired_timing_refuses_too_few_updates(capsys):
    with pytest.raises(ValueError, match="at least 3 updates"):
        bench.paired_trainer_benchmark(2)
    with pytest.raises(SystemExit) as err:
        bench.main(["--paired", "2"])
    assert err.value.code == 2 and "--paired must be >= 3" in capsys.readouterr().err


def test_the_batched_target_reads_the_faster_layout():
    r = {
        "sim_seconds_per_wall_second": {
            "1": 900.0,
            "64": 9_000.0,
            "1024": 25_000.0,
            "4096": 26_000.0,
        },
        "sim_seconds_per_wall_second_one_at_a_time": {"1024": 70_000.0},
        "ms_per_sim_s": {"baseline": 0.04, "rl": 0.09},
        "compile_s": {},
        "train_env_steps_per_s": None,
    }
    r["fraction_of_tick_limit"] = 0.0
    r["ratios"] = bench.ratios(r)
    r["targets"] = bench.targets(r)
    batched = next(t for t in r["targets"] if t["name"] == "sim_s_per_wall_s_1024")
    assert batched["value"] == 70_000.0 and batched["met"] is True
    assert bench._best_batched({"sim_seconds_per_wall_second": {"1024": 5.0, "4096": 7.0}}) == 7.0
    text = bench.format_table(r)
    assert "1024 lines, one at a time" in text and "70,000" in text


def test_one_at_a_time_gives_the_bits_of_the_vmapped_lines():
    params = env.make_params()
    mesh = Mesh(jax.devices()[:1], ("lines",))
    # The two lines' start states, each from the one-line reset that bench.benchmark(1, ...)
    # compiles (the same program, keys placed alike: test_one_line_runs_on_one_device
    # finds it compiled); a line's reset does not depend on the other lines.
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    one = NamedSharding(mesh, P("lines"))
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    halves = [reset(jax.device_put(keys[i : i + 1], one), params) for i in range(2)]
    state = jax.jit(
        lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)
    )(*halves)
    actions = jnp.array([[-0.2, 0.1, 0.0], [0.05, -0.1, 0.1]])
    vmapped = bench._roll(params, 3)(state, actions)
    each = bench._roll(params, 3, mesh)(state, actions)
    # The lines' states bit for bit; the checksum (a float32 sum over each observation)
    # to its rounding: XLA may order that reduction otherwise under vmap, and did on one
    # 2-core machine (152.95247 against 152.95241) while every state leaf was the same.
    for a, b in zip(jax.tree_util.tree_leaves(vmapped[0]), jax.tree_util.tree_leaves(each[0])):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    np.testing.assert_allclose(np.asarray(vmapped[1]), np.asarray(each[1]), rtol=2e-6)


def test_one_line_runs_on_one_device():
    r = bench.benchmark(1, 2, 1)
    assert r["devices"] == 1 and r["sim_s_per_wall_s"] > 0 and r["compile_s"] >= 0


def test_computation_time_writes_the_log_simpy_reads(tmp_path):
    trace = tmp_path / "short.csv"
    trace.write_text("time_s,lane\n" + "".join(f"{0.5 * i:.3f},{i % 2}\n" for i in range(40)))
    r = bench.computation_time("baseline", str(trace), 1, str(tmp_path / "log"))
    assert r["ms_per_sim_s"] > 0 and r["compile_s"] >= 0
    assert (tmp_path / "log" / "short.profile.csv").is_file()


def test_devices_is_read_in_both_forms_before_jax_starts():
    """``--devices N`` and ``--devices=N`` set XLA's host-device count when the module
    runs as a program (the count is read when JAX starts, before argparse)."""
    import os
    import subprocess
    import sys

    code = (
        "import os, runpy, sys\n"
        "sys.argv = ['eval.bench', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('eval.bench', run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "import jax\nprint(len(jax.devices('cpu')))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for argv in (["--devices", "3", "--help"], ["--devices=3", "--help"]):
        out = subprocess.run(
            [sys.executable, "-c", code, *argv], env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip().splitlines()[-1] == "3", argv


def test_devices_other_than_this_processs_are_refused(capsys):
    with pytest.raises(SystemExit) as err:
        bench.main(["--devices", str(len(jax.devices("cpu")) + 2), "--repeats", "1"])
    assert err.value.code == 2 and "JAX already runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--devices", "0"])
    assert "--devices must be >= 1" in capsys.readouterr().err
