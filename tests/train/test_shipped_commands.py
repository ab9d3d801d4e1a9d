"""Each shipped policy's documented training command gives the config its file records.

The commands are the ones docs/machines.md and docs/results.md quote: with the defaults
of today, so that a default that moves (2026-12-25: issue 40's recipe) cannot leave a
shipped file whose command no longer trains it. A planted change of a default that a
command does not pin fails here.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import packline
from train import ppo
from train.config import config_from_args
from train.policy import load_policy

POLICIES = Path(packline.__file__).parent / "data" / "policies"
COMMANDS = {
    "ppo_default": "",
    "ppo_tray": "--machine tray --mu-box 5 --mu-partial 60 --total-steps 10000000 "
    "--no-obs-imbalance --prior-kp 0",
    "ppo_tall": "--machine tall --zeta 20 --mu-prod 2 --mu-box 5 --mu-partial 25 "
    "--no-obs-imbalance --prior-kp 0",
    # The ablation of 2026-12-16 (the defaults of then, before stops in training).
    "ppo_vision": "--inflow-source vision --stop-prob 0 --stop-max-s 8 --both-stop-prob 0 "
    "--surge-lo 0 --surge-hi 0 --startup-prob 0 --mu-box 5 --mu-partial 5 --zeta 5 "
    "--no-env-one-at-a-time --total-steps 10000000 --prior-frames 1 --no-obs-imbalance "
    "--prior-kp 0",
}


def test_every_shipped_policy_has_a_command():
    assert sorted(p.stem for p in POLICIES.glob("ppo_*.msgpack")) == sorted(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_the_command_trains_the_recorded_config(name):
    args = ppo.build_parser().parse_args(COMMANDS[name].split())
    assert config_from_args(args) == load_policy(str(POLICIES / f"{name}.msgpack")).config
