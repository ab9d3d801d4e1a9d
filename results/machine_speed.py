"""This machine's speed now, on three fixed workloads, so that runs made at other hours
can be compared (the 2-core machine's speed drifts by up to 1.9x: results/suite_times.md).

    python results/machine_speed.py [--repeats 3] [--json OUT]

* ``compile``: trace, lower and compile the reference line's ``env.step`` (the suite's
  main cost is XLA compiling a line's ticks), the persistent cache off and the
  in-memory caches cleared before each repeat;
* ``python``: a fixed pure-Python loop (the interpreter: tracing, the CLIs' start-up);
* ``numpy``: a fixed chain of float32 matrix products on one thread's worth of data.

Each figure is the median wall seconds of ``--repeats`` runs; run it alone, before
and after the work it is beside, as the suite's timings in results/suite_times.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def _compile_s() -> float:
    import jax

    from packline import env

    jax.clear_caches()
    params = env.make_params()
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0), params)  # shapes only
    t0 = time.perf_counter()
    jax.jit(env.step).lower(state, 0.0, params).compile()
    return time.perf_counter() - t0


def _python_s() -> float:
    t0 = time.perf_counter()
    total = 0
    for i in range(3_000_000):
        total += (i * 7) % 13
    assert total > 0
    return time.perf_counter() - t0


def _numpy_s() -> float:
    import numpy as np

    a = np.random.default_rng(0).uniform(-1, 1, (256, 256)).astype(np.float32)
    b = np.eye(256, dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(400):
        b = np.tanh(a @ b)
    assert np.isfinite(b).all()
    return time.perf_counter() - t0


def cpu_model() -> str:
    """The CPU's model name and its widest vector extension (the trainer's bits and every
    timing depend on the host: the sessions have not all run on one)."""
    model, flags = "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                if model != "unknown CPU" and flags:
                    break
    except OSError:
        pass
    widest = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "none known")
    return f"{model}, {widest}"


WORKLOADS = {"compile": _compile_s, "python": _python_s, "numpy": _numpy_s}


def measure(repeats: int) -> dict:
    """Median wall seconds of each workload over ``repeats`` runs."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    return {name: statistics.median(fn() for _ in range(repeats)) for name, fn in WORKLOADS.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    out = measure(args.repeats)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    cpu = cpu_model()
    print(f"{stamp} ({cpu}): " + ", ".join(f"{k} {v:.2f} s" for k, v in out.items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(out, at=stamp, repeats=args.repeats, cpu=cpu), fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
