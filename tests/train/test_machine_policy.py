"""A policy records the machine it was trained on; another layout is refused with the
difference; a file without a record reads as the reference (issue 39, items 1 and 6)."""

from __future__ import annotations

import json

import jax
import pytest

from eval import controller_specs as ec
from eval import replay
from packline import env
from packline.machine import MACHINES_DIR as MACHINES
from train import ppo
from train.config import PPOConfig, config_from_args
from train.normalize import init_norm
from train.policy import check_machine, load_policy, reference_record, save_policy


def test_the_delays_default_to_the_machines():
    ref = PPOConfig()
    assert (ref.gamma_s, ref.delta_s) == (1.0, 8.0)
    assert "machine" not in ref.to_dict()  # a late option: the default file is unchanged
    assert "machine" not in ref.env_kwargs
    tray = ref.replace(machine="tray")
    assert (tray.gamma_s, tray.delta_s) == (1.0, 3.0)
    assert tray.to_dict()["machine"] == "tray" and tray.env_kwargs["machine"] == "tray"
    assert PPOConfig.from_dict(tray.to_dict()) == tray
    assert ref.replace(machine="tray", delta_s=5.0).delta_s == 5.0  # given: kept
    parser = ppo.build_parser()
    args = parser.parse_args(["--machine", "wide"])
    assert config_from_args(args).delta_s == 13.0


def _untrained_policy(tmp_path, machine: str):
    config = PPOConfig(machine=machine, hidden_sizes=(4,), history=2, prior_frames=1)
    params_env = env.make_params(**config.env_kwargs)
    actor, full = ppo.input_dims(env, params_env, config)
    net = ppo.make_network(config, actor)
    from train import networks

    params = networks.init_params(net, jax.random.PRNGKey(0), full)
    path = save_policy(str(tmp_path / f"{machine}.msgpack"), params, init_norm(full), config)
    return path, actor


def test_a_policy_records_its_machine_and_is_refused_on_another(tmp_path):
    path, actor = _untrained_policy(tmp_path, "tray")
    policy = load_policy(path)
    record = policy.machine
    assert record["name"] == "tray" and record["layout"]["n_lanes"] == 1
    assert len(record["sha256"]) == 64
    assert actor == 2 * (8 + 1 + 1)  # history 2, one lane, the slot balance (the default)
    check_machine(record, "tray")
    with pytest.raises(ValueError) as err:
        check_machine(record, "reference")
    msg = str(err.value)
    assert "machine 'tray'" in msg and "machine 'reference'" in msg
    assert "n_lanes 1 vs 2" in msg and "n_robots 2 vs 4" in msg and "n_layers 1 vs 2" in msg
    spec = ec.parse(f"rl:{path}")
    with pytest.raises(ValueError, match="n_lanes 1 vs 2"):
        replay.controller_overrides(spec, replay.ReplayOptions())
    over = replay.controller_overrides(spec, replay.ReplayOptions(machine="tray"))
    assert over["machine"] == "tray" and over["delta_s"] == 3.0


def test_a_file_without_a_record_reads_as_the_reference(tmp_path):
    path, _ = _untrained_policy(tmp_path, "reference")
    from flax import serialization

    payload = serialization.msgpack_restore(open(path, "rb").read())
    assert "machine" not in json.loads(payload["meta"])
    assert load_policy(path).machine == reference_record()
    shipped = load_policy(str(ec.shipped_policy_path()))
    assert shipped.machine["name"] == "reference"


def test_train_refuses_a_bad_machine_file_by_name(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((MACHINES / "reference.toml").read_text().replace("pitch_m", "pitch_mm"))
    with pytest.raises(SystemExit) as err:
        ppo.main(["--machine", str(bad), "--out", str(tmp_path / "run")])
    assert err.value.code == 2
    assert "boxes.pitch_mm: wrong unit" in capsys.readouterr().err
