"""Run one controller on one scenario, jitted once for a set of traces.

A run replays a trace in full (``duration_s`` control steps) from a warm line and
returns the Table I metrics plus a per-second log for plots.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from packline import env
from packline import metrics as mt
from packline import scenarios as sc
from packline.config import EnvConfig


@dataclasses.dataclass
class RunResult:
    """Metrics (Python numbers) and the per-second log (numpy arrays)."""

    metrics: dict
    log: dict


LOG_KEYS = ("command", "speed", "inflow0", "inflow1", "lost", "partial", "empty")
# Per step too, for the run log (``eval.run --log``): the controller's raw action, the
# command executing in [k, k + 1), the executed speed at k, the detections per tick.
STEP_KEYS = ("action", "executing", "speed_at_k", "detections")


def _episode(params, act, n_steps, key, log_len: int):
    """Reset, then ``n_steps`` control steps (dynamic); log per step and the warm-up's."""
    state, warm = env.reset_logged(key, params)
    tps = params.cfg.ticks_per_step
    logs = {k: jnp.zeros((log_len,), jnp.float32) for k in LOG_KEYS + STEP_KEYS[:-1]}
    logs["detections"] = jnp.zeros((log_len, tps, 2), jnp.int32)

    def body(k, carry):
        state, logs = carry
        action = jnp.asarray(act(state, params), jnp.float32)
        speed_at_k = state.v
        state, _, _, _, _, info = env.step(state, action, params)
        c = state.counters
        row = dict(
            action=action,
            executing=info["executing_speed"],
            speed_at_k=speed_at_k,
            detections=info["detections"],
            command=env.speed_of_action(jnp.clip(action, -1, 1), params),
            speed=state.v,
            inflow0=state.buckets[-1, 0].astype(jnp.float32),
            inflow1=state.buckets[-1, 1].astype(jnp.float32),
            lost=mt.lost(c)[0].astype(jnp.float32),
            partial=c.boxes_out[2, 0].astype(jnp.float32),
            empty=c.boxes_out[1, 0].astype(jnp.float32),
        )
        logs = {n: logs[n].at[k].set(row[n]) for n in logs}
        return state, logs

    state, logs = jax.lax.fori_loop(0, n_steps, body, (state, logs))
    logs["warmup"] = warm
    return mt.summary(state.counters), logs


def make_runner(act_factory, log_len: int, takes_inputs: bool = False):
    """A jitted ``run(params, n_steps, key[, inputs]) -> (summary, logs)`` for one controller.

    With ``takes_inputs`` the controller is ``act_factory(params, inputs)``: inputs
    (e.g. a profile's actions, float32 [log_len]) are an argument, so one compiled
    runner serves every trace.
    """

    @jax.jit
    def run(params, n_steps, key, inputs=None):
        act = act_factory(params, inputs) if takes_inputs else act_factory(params)
        return _episode(params, act, n_steps, key, log_len)

    return run


def trace_params(trace, cfg: EnvConfig, capacity: int, **overrides):
    """Env params replaying ``trace`` (a :class:`packline.traces.Trace`)."""
    scen, cfg = sc.trace_scenario(trace.times_s, trace.lanes, cfg, trace.path, capacity)
    return env.make_params(cfg, scen, **overrides)


def run_trace(runner, params, trace, seed: int, repeats: int, inputs=None) -> RunResult:
    """Run one trace ``repeats`` times after a first run that compiles; metrics and the
    median time (``repeats`` 0: the first run alone, and no time: ``ms_per_sim_s`` None)."""
    n = sc.replay_steps(trace.times_s, params.cfg)
    key = jax.random.PRNGKey(seed)
    times = []
    extra = () if inputs is None else (inputs,)
    for _ in range(max(repeats, 0) + 1):
        t0 = time.perf_counter()
        summary, logs = runner(params, n, key, *extra)
        jax.block_until_ready(summary)
        times.append(time.perf_counter() - t0)
    metrics = {k: to_python(v) for k, v in summary.items()}
    metrics["ms_per_sim_s"] = 1000.0 * statistics.median(times[1:]) / n if repeats > 0 else None
    metrics["replayed_s"] = n * params.cfg.control_s
    warm = {k: np.asarray(v) for k, v in logs.pop("warmup").items()}
    log = {k: np.asarray(v)[:n] for k, v in logs.items()}
    log["warmup"] = warm
    return RunResult(metrics, log)


def to_python(v):
    """A scalar array as int (integer or bool dtype) or float; NaN as None."""
    v = np.asarray(v)
    if v.dtype.kind in "iub":
        return int(v)
    f = float(v)
    return None if f != f else f
