"""The infeed counter changes nothing the vision sees: baseline and constant speed
give the same bits on every validation trace as the simulator before the counter.

``tests/data/pre_counter_metrics.json`` was written by the simulator of the commit it
names (before the counter existed), with the same runner as ``eval.run``.
"""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from eval import controllers as ec
from eval.run import replay_setup
from eval.runs import make_runner, trace_params
from packline import scenarios as sc
from packline import traces as tr

GOLDEN = json.loads(
    (Path(__file__).parent.parent / "data" / "pre_counter_metrics.json").read_text()
)


def _bits(value):
    v = np.asarray(value)
    return int(v) if v.dtype.kind in "iub" else float(v).hex()


@pytest.mark.parametrize("name,delta", [("baseline", 0.0), ("constant", 8.0)])
def test_same_bits_as_before_the_counter(name, delta):
    traces = tr.load_validation_traces()
    cfg, over, cap = replay_setup(traces, {"delta_s": delta}, 0.05, 60.0)
    runner = make_runner(ec.parse(name).make, 1)
    for trace in traces:
        params = trace_params(trace, cfg, cap, **over)
        summary, _ = runner(
            params, sc.replay_steps(trace.times_s, params.cfg), jax.random.PRNGKey(0)
        )
        got = {k: _bits(v) for k, v in summary.items()}
        assert got == GOLDEN["runs"][f"{name}/{trace.name}"], trace.name
