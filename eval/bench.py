"""Throughput benchmark: simulated seconds per wall second for N parallel lines.

Usage:
    python -m eval.bench [--lines 1024] [--steps 30] [--repeats 3] [--devices N]
    python -m eval.bench --trainer [--repeats 5]

Every step is one control second (20 ticks at the default dt) with the
observation computed. The lines are split over the host's XLA devices (one per
core by default). Compilation is excluded; the median of the repeats is printed.
``--trainer`` times whole PPO updates of `train.ppo`'s default config instead
(rollout, GAE, SGD epochs; lines split as `train.ppo` splits them) and prints env
steps per second and the wall time that makes for the default training length.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "jax" not in sys.modules:
    _n = next((a.split("=")[1] for a in sys.argv if a.startswith("--devices=")), None)
    os.environ.setdefault(
        "XLA_FLAGS", f"--xla_force_host_platform_device_count={_n or os.cpu_count() or 1}"
    )

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from packline import env


def _roll(params, steps: int):
    step = jax.vmap(env.step, in_axes=(0, 0, None))

    def roll(state, actions):
        def body(s, a):
            s, obs, r, *_ = step(s, a, params)
            return s, jnp.sum(obs) + jnp.sum(r)

        return jax.lax.scan(body, state, actions)

    return jax.jit(roll)


def _median_wall(step, carry, repeats: int) -> float:
    """Median wall seconds of `carry = step(carry)` over `repeats` calls (after one to compile)."""
    carry = jax.block_until_ready(step(carry))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(step(carry))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def benchmark(lines: int, steps: int, repeats: int, dt: float = 0.05) -> dict:
    """Median simulated seconds per wall second (and line-ticks per second)."""
    params = env.make_params(dt=dt)
    devices = jax.devices()
    if lines % len(devices):
        raise ValueError(f"--lines {lines} must divide over {len(devices)} devices")
    sharding = NamedSharding(Mesh(devices, ("lines",)), P("lines"))
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), lines), sharding)
    state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    actions = jax.device_put(
        jax.random.uniform(jax.random.PRNGKey(1), (steps, lines), minval=-0.2, maxval=0.1),
        NamedSharding(Mesh(devices, ("lines",)), P(None, "lines")),
    )
    roll = _roll(params, steps)
    wall = _median_wall(lambda s: roll(s, actions)[0], state, repeats)
    sim_s = lines * steps * params.cfg.control_s
    return dict(
        lines=lines,
        devices=len(devices),
        dt=dt,
        wall_s=wall,
        sim_s_per_wall_s=sim_s / wall,
        line_ticks_per_s=sim_s / params.cfg.dt / wall,
    )


def trainer_benchmark(repeats: int, config=None) -> dict:
    """Median wall time of one PPO update (`train.ppo.update_step`), compilation excluded.

    Args:
        repeats: timed updates after the compiling one.
        config: `PPOConfig` (default: the trainer's defaults).
    """
    import functools

    from train import ppo
    from train.config import PPOConfig

    config = config or PPOConfig()
    params = env.make_params(**config.env_kwargs)
    shards = ppo.line_shards(config)
    state = ppo.shard_state(jax.jit(lambda: ppo.init_train_state(config, env, params))(), config)
    update = functools.partial(ppo.update_step, env=env, config=config, shards=shards)
    wall = _median_wall(lambda s: update(s, params)[0], state, repeats)
    return dict(
        devices=shards,
        update_s=wall,
        env_steps_per_s=config.batch_size / wall,
        training_s=config.num_updates * wall,
        total_env_steps=config.num_updates * config.batch_size,
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.split("\n")[1])
    p.add_argument("--lines", type=int, default=1024)
    p.add_argument("--steps", type=int, default=30, help="control steps (s) per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--devices", type=int, default=None, help="XLA host devices (default: cores)")
    p.add_argument("--trainer", action="store_true", help="time PPO updates of the defaults")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.trainer:
        r = trainer_benchmark(args.repeats)
        print(
            f"PPO update of the defaults on {r['devices']} device(s): {r['update_s']:.2f} s "
            f"(median of {args.repeats}), {r['env_steps_per_s']:,.0f} env steps/s; "
            f"{r['total_env_steps'] / 1e6:.1f} M steps would train in "
            f"{r['training_s'] / 60:.1f} min (compilation excluded)"
        )
        return 0
    r = benchmark(args.lines, args.steps, args.repeats, args.dt)
    print(
        f"{r['lines']} lines on {r['devices']} device(s), dt={r['dt']} s: "
        f"{r['sim_s_per_wall_s']:,.0f} simulated s per wall s "
        f"({r['line_ticks_per_s']:,.0f} line-ticks/s; median of {args.repeats} x "
        f"{args.steps} s: {r['wall_s']:.2f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
