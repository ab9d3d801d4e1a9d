"""Issue 39, item 8: which of each machine's one-line loops XLA compiles as single kernels.

``packline.xla_options`` hoists a ``while`` loop whose iteration reads and writes fewer
than ``SMALL_LOOP_BYTES`` into one call (no per-kernel dispatch inside); a bigger
machine's tick may not fit. For each shipped machine this compiles the baseline's
one-line replay of its first validation-kind trace (``eval.run``'s timed path) at the
shipped options and prints how many loops were hoisted and which were left to the thunk
runtime (by op name), with the compiled program's size.

Usage: ``python results/hoisting_machines.py [--machines reference tray wide tall]``.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from eval import controller_specs as ec
from eval import replay
from packline import machine as mc
from packline import trace_scenario as ts
from packline import traces as tr
from packline import xla_options as xo


def compiled_replay(machine: str, controller: str = "baseline") -> str:
    """The optimized HLO text of ``controller``'s one-line replay on ``machine``."""
    m = mc.load_machine(machine)
    name = m.name
    trace = tr.load_trace(str(tr.suite_trace_paths("validation", name)[0]), m.n_lanes)
    spec, opts = ec.parse(controller, name), replay.ReplayOptions(repeats=0, machine=machine)
    over = replay.controller_overrides(spec, opts)
    cfg, over, cap = replay.replay_setup([trace], over, opts.dt, opts.warmup_s)
    n = ts.replay_steps(trace.times_s, cfg)
    params = replay.trace_params(trace, cfg, cap, **over)
    runner = replay.make_runner(spec.make, n)
    return runner.lower(params, n, jax.random.PRNGKey(0)).compile().as_text()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--machines", nargs="+", default=["reference", "tray", "wide", "tall"])
    args = p.parse_args(argv)
    flags = os.environ.get("XLA_FLAGS", "")
    print(f"{xo.FLAG} in XLA_FLAGS: {xo.FLAG in flags}")
    for m in args.machines:
        text = compiled_replay(m)
        left = xo.unhoisted_loops(text)
        hoisted = text.count('xla_cpu_small_call="true"')
        size = len(text.splitlines())
        print(f"{m}: {hoisted} hoisted loops; left to the runtime: {left}; HLO {size:,} lines")
    return 0


if __name__ == "__main__":
    sys.exit(main())
