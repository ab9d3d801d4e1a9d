"""One compiled program per machine for machine.md's four calibration checks ("What the
simulator must show"): every line of the checks run one at a time (``lax.map``), a
controller index and a constant speed per line picking the controller, so the baseline,
``counterff`` and the constant speeds share it. The reference's checks
(``test_calibration``) and every other machine's (``test_machines_calibration``) read it.

Lines, per machine, with its own numbers:

1. steady inflow (3 % interarrival jitter, the generator's steady scenario) at 120,
   127.5 and 135 per lane, 600 s, a constant 0.998 x the matched speed, seeds 0-2
   (keys as ``tests.packline.helpers.run`` draws them);
2. ``counterff`` at the machine's delays on its validation set (key 1);
3. the constant nominal speed on the same set (key 0);
4. the baseline without the planned delay on the same set (key 0), as ``eval.run``
   replays them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from eval import replay
from packline import controllers as pc
from packline import env, episode
from packline import scenarios as sc
from packline import trace_scenario as ts
from packline.config import matched_speed
from packline.machine import load_machine
from packline.traces import Trace

RATES = (120.0, 127.5, 135.0)
SEEDS = (0, 1, 2)
STEADY_S = 600.0
WARMUP_S = 60.0
CONSTANT, BASELINE, COUNTERFF = 0, 1, 2
NOMINAL = -1.0  # a constant line's speed: the machine's nominal (params.v_nominal)


def _act(params, inputs):
    """The line's controller: ``inputs = (index, speed)`` selects constant / baseline /
    counterff (one program for all three)."""
    index, speed = inputs
    base, counter = pc.baseline(), pc.counter_feed_forward()

    def act(state, p):
        branches = (
            lambda s: env.action_of_speed(jnp.where(speed < 0, p.v_nominal, speed), p),
            lambda s: base(s, p),
            lambda s: counter(s, p),
        )
        return jax.lax.switch(index, branches, state)

    return act


def _line(params, n_steps, key, inputs):
    return replay.final_summary(params, _act(params, inputs), n_steps, key)


_RUN = jax.jit(episode.over_lines(_line, True))


def _lines(name: str):
    """Every line of the four checks: (label, trace or steady rate, controller index,
    speed, delta, seed)."""
    m = load_machine(name)
    lines = []
    for rate in RATES:  # the speed from the line's params (below)
        lines += [("steady", rate, CONSTANT, 0.0, m.delta_s, seed) for seed in SEEDS]
    for t in replay.load_traces(None, "validation", name):
        lines.append(("counterff", t, COUNTERFF, 0.0, m.delta_s, 1))
        lines.append(("constant", t, CONSTANT, NOMINAL, m.delta_s, 0))
        lines.append(("baseline", t, BASELINE, 0.0, 0.0, 0))
    return m, lines


def _params(lines, name):
    """Per line its params and steps, every line at one static config (the replay's, whose
    trace capacity fits the busiest trace; a steady line's scenario is the generator's)."""
    traces = [t for _, t, *_ in lines if isinstance(t, Trace)]
    cfg, over, cap = replay.replay_setup(traces, {"machine": name}, 0.05, WARMUP_S)
    cfg = ts.trace_scenario(traces[0].times_s, traces[0].lanes, cfg, "capacity", cap)[1]
    params, steps, speeds = [], [], [v for _, _, _, v, _, _ in lines]
    for _, t, _, _, delta, _ in lines:
        if isinstance(t, Trace):
            params.append(replay.trace_params(t, cfg, cap, **over, delta_s=delta))
            steps.append(ts.replay_steps(t.times_s, cfg))
        else:
            scen = sc.steady_scenario(t, 0.03, cfg)
            params.append(env.make_params(cfg, scen, **over, delta_s=delta))
            speeds[len(params) - 1] = 0.998 * float(
                matched_speed(cfg.n_lanes * t / 60.0, params[-1])
            )
            steps.append(round(STEADY_S / cfg.control_s))
    return params, jnp.array(steps, jnp.int32), jnp.array(speeds, jnp.float32)


def _key(label: str, seed: int) -> jax.Array:
    """The reset key: a steady line's as ``tests.packline.helpers.run`` draws it (the
    reference's check, ``test_calibration``), a trace's as ``eval.run`` does."""
    key = jax.random.PRNGKey(seed)
    return jax.random.split(key)[0] if label == "steady" else key


@functools.cache
def calibration_runs(name: str):
    """Per check (``steady``, ``counterff``, ``constant``, ``baseline``), the machine's
    per-line Table I summaries (numpy scalars), in one compiled call; cached per process.

    Returns:
        (machine, runs): the :class:`packline.machine.Machine` and ``{check: [summary]}``,
        the steady lines rate-major (``RATES`` x ``SEEDS``), the others in the order of
        the machine's validation traces; a trace's summary has ``trace_products`` too.
    """
    m, lines = _lines(name)
    params, steps, speed = _params(lines, name)
    keys = jnp.stack([_key(label, seed) for label, *_, seed in lines])
    index = jnp.array([i for _, _, i, *_ in lines], jnp.int32)
    out = jax.device_get(_RUN(replay.stack(params), steps, keys, (index, speed)))
    runs: dict[str, list[dict]] = {}
    for i, (label, t, *_) in enumerate(lines):
        row = {k: np.asarray(v[i]) for k, v in out.items()}
        if isinstance(t, Trace):
            row["trace_products"] = len(t)
        runs.setdefault(label, []).append(row)
    return m, runs
