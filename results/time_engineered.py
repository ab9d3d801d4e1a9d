"""Milliseconds per decision of each controller, timed in turns (issue 40, item 1).

Usage:
    python results/time_engineered.py [--seconds 120] [--rounds 3] [--out FILE]

Each controller replays the first ``--seconds`` of the first validation trace with
its compiled runner (``eval.replay.make_runner``, one line, the per-second log
included); after one compiling call the controllers run in turns, ``--rounds``
times, so that the load of a shared machine falls on all of them alike. A decision
is one control step (1 s): the figure is the wall time of a step with its decision
(the line's own step included), the median over the rounds, and its ratio to the
shipped policy's.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

from eval import controller_specs as ec
from eval import replay
from packline import trace_scenario as ts

SPECS = ("rl", "counterff", "counterff:lp", "counterff:fb", "mpc")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", default="results/time_engineered.txt")
    p.add_argument("--controller", nargs="+", default=list(SPECS), help="rl first")
    args = p.parse_args(argv)
    specs = args.controller
    trace = replay.head(replay.load_traces(None, "validation")[0], args.seconds)
    opts = replay.ReplayOptions()
    runs = {}
    for name in specs:
        spec = ec.parse(name)
        cfg, over, cap = replay.replay_setup(
            [trace], replay.controller_overrides(spec, opts), opts.dt, opts.warmup_s
        )
        n = ts.replay_steps(trace.times_s, cfg)
        runner = replay.make_runner(spec.make, n)
        params = replay.trace_params(trace, cfg, cap, **over)
        key = jax.random.PRNGKey(0)
        jax.block_until_ready(runner(params, n, key))  # compiles
        runs[name] = (runner, params, n, key)
    times = {name: [] for name in specs}
    for _ in range(args.rounds):
        for name, (runner, params, n, key) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(runner(params, n, key))
            times[name].append(1000.0 * (time.perf_counter() - t0) / n)
    rl = statistics.median(times[specs[0]])
    lines = [
        f"ms per decision (a control step with its decision), {trace.name} first "
        f"{args.seconds:g} s, medians of {args.rounds} rounds in turns, 2 shared cores",
        f"{'controller':<14}{'ms/decision':>12}{'x ' + specs[0]:>8}",
    ]
    for name in specs:
        ms = statistics.median(times[name])
        lines.append(f"{name:<14}{ms:>12.3f}{ms / rl:>8.2f}")
    text = "\n".join(lines)
    print(text)
    Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
