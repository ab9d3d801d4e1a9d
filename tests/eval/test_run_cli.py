"""The evaluation command: refusals, JSON output, controller options."""

import json

import pytest

from eval import controller_specs as ec
from eval import replay
from eval import run as er
from packline import env


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "body, needle",
    [
        ("time_s,lane\n0.1,0\nabc,1\n", "line 3"),
        ("time_s,lane\n0.1,0\n0.05,1\n", "line 3"),
        ("time_s\n0.1\n", "lane"),
        ("time_s,lane\n0.1,2\n", "line 2"),
        ("time_s,lane\n", "no"),
        ("time_s,lane\n-1.0,0\n", "line 2"),
        ("time_s,lane\nnan,0\n", "line 2"),
    ],
)
def test_bad_trace_is_refused_with_file_row_and_column(tmp_path, capsys, body, needle):
    path = _write(tmp_path / "bad.csv", body)
    code = er.main(["--controller", "constant", "--trace", path, "--no-progress", "--repeats", "0"])
    msg = capsys.readouterr().err
    assert code == 2 and msg.startswith("error: ")
    assert "bad.csv" in msg and needle in msg


def test_two_products_in_one_tick_are_refused(tmp_path, capsys):
    path = _write(tmp_path / "dense.csv", "time_s,lane\n0.100,0\n0.110,0\n")
    assert er.main(["--trace", path, "--no-progress", "--repeats", "0"]) == 2
    msg = capsys.readouterr().err
    assert "dense.csv" in msg and "smaller --dt" in msg


def test_controller_specs():
    assert ec.parse("baseline").delta_s == 0.0
    assert ec.parse("constant").kind == "constant"
    assert ec.parse("constant:0.15").name == "constant:0.15"
    with pytest.raises(ValueError, match="not a number"):
        ec.parse("constant:fast")
    # None: the machine's planned delay (8 s on the reference), as rl; the baseline's is 0
    assert ec.parse("feedforward").delta_s is None
    over = replay.controller_overrides(ec.parse("feedforward"), replay.ReplayOptions())
    assert "delta_s" not in over and float(env.make_params(**over).delta_s) == 8.0
    tray = replay.controller_overrides(ec.parse("counterff"), replay.ReplayOptions(machine="tray"))
    assert float(env.make_params(**tray).delta_s) == 3.0
    with pytest.raises(ValueError, match="unknown controller"):
        ec.parse("pid")
    assert ec.parse("feedforward:3").name == "feedforward:3"
    for bad in ("feedforward:soon", "feedforward:-1"):
        with pytest.raises(ValueError, match="feed-forward window"):
            ec.parse(bad)
    with pytest.raises(ValueError, match="not found"):
        ec.parse("rl:/no/such/policy.msgpack")
    with pytest.raises(ValueError, match="no policy is shipped for machine 'wide': give rl:FILE"):
        ec.parse("rl", machine="wide")
    assert ec.parse("oracle").name == "oracle:8" and ec.parse("oracle:6").delta_s is None
    for bad in ("oracle:soon", "oracle:-1", "oracle:nan"):
        with pytest.raises(ValueError, match="oracle lead"):
            ec.parse(bad)
    assert ec.parse("oracle:6:0.999").name == "oracle:6:0.999"
    cff = ec.parse("counterff")
    assert (cff.name, cff.kind, cff.delta_s) == ("counterff", "counterff", None)
    with pytest.raises(ValueError, match="unknown controller"):
        ec.parse("counterff:3")
    for bad in ("oracle:6:slow", "oracle:6:0", "oracle:8:nan"):
        with pytest.raises(ValueError, match="oracle speed factor"):
            ec.parse(bad)


def test_feed_forward_window_must_be_whole_steps_of_the_inflow_window(tmp_path, capsys):
    times = "\n".join(f"{0.5 * i:.3f},{i % 2}" for i in range(100))
    trace = _write(tmp_path / "tiny.csv", "time_s,lane\n" + times + "\n")
    for bad in ("feedforward:2.5", "feedforward:11"):
        argv = ["--controller", bad, "--trace", trace, "--no-progress", "--repeats", "0"]
        assert er.main(argv) == 2
        assert "whole number of control steps" in capsys.readouterr().err


def test_nominal_constant_runs(tmp_path, capsys):
    times = "\n".join(f"{0.5 * i:.3f},{i % 2}" for i in range(100))
    trace = _write(tmp_path / "tiny.csv", "time_s,lane\n" + times + "\n")
    assert (
        er.main(["--controller", "constant", "--trace", trace, "--no-progress", "--repeats", "0"])
        == 0
    )
    assert "tiny" in capsys.readouterr().out


def test_json_output(tmp_path, capsys):
    # The nominal constant on the 50-s trace of the tests beside it: eval.run's program
    # of theirs (the same controller, log length and warm-up).
    times = "\n".join(f"{0.5 * i:.3f},{i % 2}" for i in range(100))
    trace = _write(tmp_path / "short.csv", "time_s,lane\n" + times + "\n")
    out = tmp_path / "res.json"
    code = er.main(
        [
            "--controller",
            "constant",
            "--trace",
            trace,
            "--json",
            str(out),
            "--no-progress",
            "--repeats",
            "1",
            "--plot",
            str(tmp_path / "plots"),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "short" in printed and "mean (std)" in printed
    data = json.loads(out.read_text())
    row = data["scenarios"][0]
    for key in (
        "name",
        "controller",
        "gamma_s",
        "delta_s",
        "dt_s",
        "obs_matching",
        "seed",
        "duration_s",
        "products_detected",
        "products_packed",
        "products_lost",
        "products_in_machine",
        "products_rejected",
        "products_replanned",
        "places_invalidated",
        "performance_pct",
        "quality_pct",
        "boxes_entered",
        "boxes_out",
        "boxes_in_machine",
        "full_boxes_out",
        "lost_empty_boxes",
        "lost_partial_boxes",
        "mean_abs_accel",
        "max_abs_accel",
        "accel_violations",
        "overflow_count",
        "actions_clipped",
        "actions_nonfinite",
        "ms_per_sim_s",
    ):
        assert key in row, key
    assert row["name"] == "short" and row["products_detected"] == 100
    assert row["duration_s"] == 50.0
    assert row["products_detected"] == (
        row["products_packed"] + row["products_lost"] + row["products_in_machine"]
    )
    summary = data["summary"]
    assert summary["products_lost"]["mean"] == row["products_lost"]
    assert "products_lost_total" in summary and "all_constraints_met" in summary
    assert (tmp_path / "plots" / "short.png").stat().st_size > 1000


def test_warmup_is_an_option_and_is_refused_off_the_step(tmp_path, capsys):
    times = "\n".join(f"{0.5 * i:.3f},{i % 2}" for i in range(100))
    trace = _write(tmp_path / "tiny.csv", "time_s,lane\n" + times + "\n")
    base = ["--controller", "constant", "--trace", trace, "--no-progress", "--repeats", "0"]
    out = {}
    for warm in ("60", "61"):
        assert er.main([*base, "--warmup", warm, "--json", str(tmp_path / f"{warm}.json")]) == 0
        out[warm] = json.loads((tmp_path / f"{warm}.json").read_text())["scenarios"][0]
    assert "warm-up=61 s" in capsys.readouterr().out
    assert out["60"]["warmup_s"] == 60.0 and out["61"]["warmup_s"] == 61.0
    assert out["60"]["inflow_window_s"] == 10.0  # printed in the title only when not 10
    assert out["61"]["products_detected"] == 100  # the warm-up is left out of every metric
    assert er.main([*base, "--warmup", "0.5"]) == 2
    assert "warmup_s=0.5 must be a whole multiple" in capsys.readouterr().err


def test_actor_state_policy_reads_the_hidden_line(tmp_path):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from packline import env
    from packline.config import EnvConfig
    from train import ppo
    from train.config import PPOConfig
    from train.normalize import init_norm
    from train.policy import load_policy, save_policy

    cfg = PPOConfig(actor_state=True, hidden_sizes=(8,), history=3, prior_frames=3)
    p = env.make_params(EnvConfig(history=3, warmup_s=10.0), **cfg.env_kwargs)
    actor_dim, input_dim = ppo.input_dims(env, p, cfg)
    assert actor_dim == env.obs_dim(p) + env.actor_extra_dim(p) < input_dim
    net = ppo.make_network(cfg, actor_dim)
    params = ppo.networks.init_params(net, jax.random.PRNGKey(0), input_dim)
    path = save_policy(str(tmp_path / "state.msgpack"), params, init_norm(input_dim), cfg)
    act = ec.parse(f"rl:{path}").make(p)
    state = jax.jit(env.reset)(jax.random.PRNGKey(3), p)
    state = jax.jit(env.step)(state, jnp.float32(0.2), p)[0]
    pol = load_policy(path)
    full = jnp.concatenate([env.observe(state, p), env.actor_extra(state, p)])
    np.testing.assert_allclose(act(state, p), pol.act(full, p), rtol=1e-6)
    with pytest.raises(ValueError, match="expects observations"):
        pol.act(env.observe(state, p), p)


def test_shipped_policies_carry_their_inflow_source():
    """rl:PATH evaluates a policy with the inflow features it was trained on."""
    shipped = ec.parse("rl")
    assert shipped.name == "rl" and shipped.env_overrides["inflow_source"] == "counter"
    vision = ec.shipped_policy_path().with_name("ppo_vision.msgpack")
    assert ec.parse(f"rl:{vision}").env_overrides["inflow_source"] == "vision"
    p = env.make_params(**ec.parse(f"rl:{vision}").env_overrides)
    assert p.cfg.inflow_source == "vision"
