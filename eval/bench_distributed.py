"""The trainer's env steps per second as two local processes, beside one process.

`two_process_env_steps_per_s` launches the PPO update (`train.ppo.update_step` on
`packline.env`) as two processes on jax's distributed runtime (loopback
coordinator, gloo collectives, one host device each), then as one process with two
host devices: the same global batch and seed, the same lines per device. Each
figure is measured as `eval.bench.trainer_benchmark` measures it: the first
(compiling) update timed apart, then the median wall time of `updates` updates,
each waited for. The two runs are launched one after the other, never together.

Usage:
    python -m eval.bench_distributed [--updates 3] [--num-envs N] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import statistics
import subprocess
import sys
import time

from train import distributed
from train.config import PPOConfig

_RESULT = "BENCH_RESULT "
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def measure_update(updates: int, config: PPOConfig) -> dict:
    """Env steps per second of `update_step` in this process (and its peers, if any).

    Call after `train.distributed.initialize`; every process of a run calls it.

    Args:
        updates: timed updates after the compiling one.
        config: the PPO config (default config: `PPOConfig()`).

    Returns:
        dict: devices, processes, update_s (median), compile_s (the first update
        less the median), env_steps_per_s (global batch / median).
    """

    import jax

    from packline import env  # makes arrays at import: after `distributed.initialize`
    from train import ppo

    params = env.make_params(**config.env_kwargs)
    shards = ppo.line_shards(config)
    if shards != jax.device_count():
        raise ValueError(f"{config.num_envs} lines do not split over {jax.device_count()} devices")
    state = ppo.shard_state(jax.jit(lambda: ppo.init_train_state(config, env, params))(), config)
    update = ppo.compiled_update(params, env=env, config=config, shards=shards)
    t0 = time.perf_counter()
    state = jax.block_until_ready(update(state)[0])
    first = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        state = jax.block_until_ready(update(state)[0])
        times.append(time.perf_counter() - t0)
    wall = statistics.median(times)
    return dict(
        devices=jax.device_count(),
        processes=jax.process_count(),
        update_s=wall,
        compile_s=max(first - wall, 0.0),
        env_steps_per_s=config.batch_size / wall,
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(
    runtimes: list[distributed.Runtime], updates: int, config: PPOConfig, timeout_s: float
) -> dict:
    """Runs the worker once per runtime, together; process 0's result."""
    env = {
        k: v for k, v in os.environ.items() if k != "XLA_FLAGS" and not k.startswith("PACKLINE_")
    }
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([_ROOT, env.get("PYTHONPATH", "")]))
    procs = []
    for rt in runtimes:
        args = ["--worker", "--updates", str(updates), "--config-json", config.to_json()]
        args += ["--local-devices", str(rt.local_devices)]
        if rt.distributed:
            args += ["--coordinator", rt.coordinator, "--num-processes", str(rt.num_processes)]
            args += ["--process-id", str(rt.process_id)]
        cmd = [sys.executable, "-m", "eval.bench_distributed", *args]
        procs.append(
            subprocess.Popen(
                cmd, cwd=_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout_s)
            if p.returncode != 0:
                raise RuntimeError(f"benchmark process exited {p.returncode}:\n{err[-3000:]}")
            outs.append(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    line = next(x for x in outs[0].splitlines() if x.startswith(_RESULT))
    return json.loads(line[len(_RESULT) :])


def two_process_env_steps_per_s(
    updates: int = 3, config: PPOConfig | None = None, timeout_s: float = 1200.0
) -> dict:
    """Env steps per second of two local processes and of one process with two devices.

    Args:
        updates: timed updates after the compiling one, per figure.
        config: the PPO config (default: the trainer's defaults, 256 lines of
            64 steps, 16,384 env steps per update).
        timeout_s: seconds each launch may take.

    Returns:
        dict: two_processes and one_process (each as `measure_update` returns it:
        devices, processes, update_s, compile_s, env_steps_per_s), ratio (two
        processes' env steps per second over one process's), updates, and
        config ("default", or the fields that differ from the defaults).
    """
    config = config or PPOConfig()
    one = _launch([distributed.Runtime(local_devices=2)], updates, config, timeout_s)
    coordinator = f"127.0.0.1:{_free_port()}"
    runtimes = [distributed.Runtime(coordinator, 2, i, 1) for i in range(2)]
    two = _launch(runtimes, updates, config, timeout_s)
    default = PPOConfig()
    changed = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(PPOConfig)
        if getattr(config, f.name) != getattr(default, f.name)
    }
    return dict(
        two_processes=two,
        one_process=one,
        ratio=two["env_steps_per_s"] / one["env_steps_per_s"],
        updates=updates,
        config=changed or "default",
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (and the benchmark's worker, with --worker); returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m eval.bench_distributed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--updates", type=int, default=3, help="timed updates per figure")
    parser.add_argument("--num-envs", type=int, default=None, help="lines (default: the config's)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the result here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--config-json", default=None, help=argparse.SUPPRESS)
    distributed.add_runtime_args(parser)
    args = parser.parse_args(argv)
    config = PPOConfig.from_dict(json.loads(args.config_json)) if args.config_json else PPOConfig()
    if args.num_envs is not None:
        config = config.replace(num_envs=args.num_envs)
    if args.worker:
        runtime = distributed.runtime_from_args(args)
        distributed.initialize(runtime)
        try:
            result = measure_update(args.updates, config)
            if distributed.is_main_process():
                print(_RESULT + json.dumps(result), flush=True)
        finally:
            distributed.shutdown()
        return 0
    result = two_process_env_steps_per_s(args.updates, config)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
