"""Time per single action of a deployed policy: numpy runtime, onnxruntime, jitted JAX.

``action_times_us(policy_path)`` times ``n_calls`` calls of one observation each and
returns the median and p99 in microseconds per backend:

* ``numpy``: ``packline.deploy.runtime.PolicyRuntime.act`` (its input checks included);
* ``onnxruntime``: the ``train.export`` model, a session with one intra-op and one
  inter-op thread, a [1, D] float32 input per call;
* ``jax``: ``jax.jit`` of ``Policy.act`` on the host's default device, a numpy
  observation in, ``block_until_ready`` on each result (compile excluded).

The observations are uniform in [-1, 1] (the features' range; the time does not
depend on their values). ``python -m eval.deploy_bench [POLICY] [N]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from packline.deploy.runtime import PolicyRuntime

DEFAULT_POLICY = Path(__file__).resolve().parents[1] / "packline/data/policies/ppo_default.msgpack"
TARGETS_US = {"numpy": 50.0}  # median per action the hosted runtime must meet
_N_OBS = 64  # distinct observations cycled through


def _times_us(call: Callable[[np.ndarray], object], obs: np.ndarray, n_calls: int) -> dict:
    """Median and p99 of ``call(obs[i % len(obs)])`` over ``n_calls`` calls, in µs."""
    for o in obs[:8]:  # warm caches (and, for jax, compile)
        call(o)
    times = np.empty(n_calls)
    enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(n_calls):
            o = obs[i % len(obs)]
            t0 = time.perf_counter_ns()
            call(o)
            times[i] = time.perf_counter_ns() - t0
    finally:
        if enabled:
            gc.enable()
    times /= 1000.0
    return {"median_us": float(statistics.median(times)), "p99_us": float(np.quantile(times, 0.99))}


def _backends(policy_path: str, folder: str) -> tuple[dict[str, Callable], int]:
    """The three ``obs [D] -> action`` callables and D."""
    import jax
    import onnxruntime as ort

    from packline.config import make_params
    from packline.deploy.spec import prior_constants
    from train.export import export_onnx
    from train.policy import load_policy

    runtime = PolicyRuntime.load(policy_path)
    params = make_params(machine=runtime.machine["name"], **runtime.training)  # its machine
    prior = prior_constants(params)
    model = export_onnx(policy_path, Path(folder) / "policy.onnx", prior)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    policy = load_policy(policy_path)
    jitted = jax.jit(lambda o: policy.act(o, params))
    return {
        "numpy": lambda o: runtime.act(o, prior),
        "onnxruntime": lambda o: session.run(None, {"obs": o[None]})[0][0],
        "jax": lambda o: jitted(o).block_until_ready(),
    }, runtime.obs_dim


def action_times_us(policy_path: str | Path = DEFAULT_POLICY, n_calls: int = 2000) -> dict:
    """Times single actions of a policy with each backend.

    Args:
        policy_path: a policy file.
        n_calls: timed calls per backend (after 8 untimed ones).

    Returns:
        {"policy", "n_calls", "numpy", "onnxruntime", "jax"} (each {"median_us",
        "p99_us"}), "max_abs_diff" (each backend's largest difference from numpy on
        the observations timed), "targets" ({"numpy": 50.0}, median µs) and "met"
        ({"numpy": bool}).
    """
    with tempfile.TemporaryDirectory() as folder:
        calls, dim = _backends(str(policy_path), folder)
        obs = np.random.default_rng(0).uniform(-1.0, 1.0, (_N_OBS, dim)).astype(np.float32)
        out: dict = {"policy": str(policy_path), "n_calls": int(n_calls)}
        out.update({name: _times_us(call, obs, n_calls) for name, call in calls.items()})
        ref = np.array([calls["numpy"](o) for o in obs])
        out["max_abs_diff"] = {
            name: float(np.max(np.abs(np.array([float(call(o)) for o in obs]) - ref)))
            for name, call in calls.items()
            if name != "numpy"
        }
    out["targets"] = dict(TARGETS_US)
    out["met"] = {k: out[k]["median_us"] <= v for k, v in TARGETS_US.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m eval.deploy_bench [POLICY] [N_CALLS]``: prints the JSON."""
    p = argparse.ArgumentParser(
        prog="python -m eval.deploy_bench", description=__doc__.split("\n")[0]
    )
    p.add_argument("policy", nargs="?", default=str(DEFAULT_POLICY), help="a policy file")
    p.add_argument("n_calls", nargs="?", type=int, default=2000, help="timed calls per backend")
    args = p.parse_args(argv)
    if args.n_calls < 1:
        p.error(f"N_CALLS must be >= 1, got {args.n_calls}")
    try:
        print(json.dumps(action_times_us(args.policy, args.n_calls), indent=2))
    except ValueError as e:  # a missing or refused policy file: the runtime's message
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
