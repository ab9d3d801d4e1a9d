"""The trainer's hash of 3 default updates: the bits a change of the trainer or the env
must keep (or explain).

    python results/trainer_hash.py [--machine NAME]

Trains ``PPOConfig()`` (on ``--machine``) for 3 updates in memory and prints the first
16 hex digits of the sha256 of every leaf of the TrainState
(``train.distributed.fingerprint``). 6bad4bb32a16a07a on the reference, 2026-12-23,
before and after machine files (issue 39), on the host of the sessions until then;
since the default recipe moved on 2026-12-25 (issue 40's re-ship: the slot balance,
the feedback prior, both box weights, one line at a time) 1f76dc8a43aff190 on the AMD
EPYC host below, where the old recipe's options (``obs_imbalance=False, prior_kp=0,
mu_box=5, mu_partial=15, env_one_at_a_time=False, total_env_steps=10_000_000``) still
give its 8c8bc0473d2a9110.
The hash depends on the host's CPU as well as on the code: on an AMD EPYC host with
AVX-512 (2026-12-24, seventh session; ``results/machine_speed.py`` names the CPU) the
same commit gives 8c8bc0473d2a9110, and the default command trains another file than
the shipped one, while every env golden test passes there. Compare hashes on one host.
"""

import argparse

from train import distributed, ppo
from train.config import PPOConfig


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--machine", default="reference")
    args = p.parse_args()
    config = PPOConfig().replace(machine=args.machine)
    res = ppo.train(config, save=False, progress=False, stop_at_update=3, tensorboard=False)
    print("hash3", distributed.fingerprint(res.state).tobytes().hex()[:16])


if __name__ == "__main__":
    main()
