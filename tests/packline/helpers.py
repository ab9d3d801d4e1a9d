"""Shared jitted runners for the simulator tests (compiled once per shape)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from packline import controllers, env
from packline import metrics as mt
from packline import trace_scenario as ts
from packline.config import EnvConfig


def constant_act(speed):
    def act(state, params, k):
        return env.action_of_speed(speed, params)

    return act


KINDS = ("constant", "baseline", "counterff", "random")  # run's controllers


@jax.jit
def _run(params, key, kind, n, speed):
    """:func:`run` with its kind traced (an index into ``KINDS``)."""
    k_reset, k_act = jax.random.split(key)
    state = env.reset(k_reset, params)
    base = controllers.baseline()
    counterff = controllers.counter_feed_forward()

    def body(k, s):
        acts = [
            env.action_of_speed(speed, params),
            base(s, params),
            counterff(s, params),
            jax.random.uniform(jax.random.fold_in(k_act, k), (), minval=-1.0, maxval=1.0),
        ]
        s, *_ = env.step(s, jnp.asarray(acts, jnp.float32)[kind], params)
        return s

    return jax.lax.fori_loop(0, n, body, state)


def run(params, key, kind: str, n, speed=0.142):
    """Reset and run ``n`` control steps; returns the final state.

    kind: "constant" (``speed`` m/s), "baseline", "counterff", or "random" (uniform actions in
    [-1, 1] changing every step, from ``key``). The kind, ``n`` and ``speed`` are traced, so
    every run of one config shares one compiled program (each step computes every kind's
    action and takes the one asked for: the same action, so the same bits, as a runner of
    that kind alone).
    """
    return _run(params, key, jnp.int32(KINDS.index(kind)), jnp.int32(n), jnp.float32(speed))


@jax.jit
def per_tick(key, params, actions):
    """Reset, then one ``env.step`` per action (a tick each with ``control_s = dt``).

    Returns:
        (state, per step): the final state and a dict of each step's conservation
        residuals (``products``, ``boxes``, ``infeed``: int32 [n, 2]) and counters
        (``detected`` [n, 2], ``box_overflow`` [n], ``overflow_lost`` [n, 2]).
    """
    state = env.reset(key, params)

    def body(s, a):
        s, *_ = env.step(s, a, params)
        p, b = env.balance(s)
        c = s.counters
        return s, dict(
            products=p,
            boxes=b,
            infeed=env.infeed_balance(s),
            detected=c.detected,
            box_overflow=c.box_overflow,
            overflow_lost=c.overflow_lost,
        )

    return jax.lax.scan(body, state, actions)


def summary(state) -> dict:
    out = {}
    for k, v in mt.summary(state.counters).items():
        v = np.asarray(v)
        out[k] = int(v) if v.dtype.kind in "iu" else float(v)
    return out


TRACE_CAPACITY = 2048  # trace_params' padded length per lane


def trace_params(
    times, lanes, cfg: EnvConfig | None = None, capacity: int = TRACE_CAPACITY, **over
):
    """Params replaying (times, lanes) exactly."""
    scen, cfg = ts.trace_scenario(times, lanes, cfg or EnvConfig(), "test", capacity)
    return env.make_params(cfg, scen, **over)


def synthetic_trace(rates_per_min, seconds, seed=0, jitter=0.03):
    """Times and lanes of a piecewise-steady two-lane inflow.

    Args:
        rates_per_min: list of (duration_s, rate per lane per minute).
    """
    rng = np.random.default_rng(seed)
    times, lanes = [], []
    for lane in (0, 1):
        t = rng.uniform(0, 0.4)
        start = 0.0
        for dur, rate in rates_per_min:
            end = start + dur
            while t < end:
                times.append(t)
                lanes.append(lane)
                gap = 60.0 / rate * (1.0 + jitter * rng.standard_normal())
                t += max(gap, 0.34)
            start = end
    order = np.argsort(times, kind="stable")
    times = np.round(np.asarray(times)[order], 3)
    lanes = np.asarray(lanes)[order]
    keep = times < seconds
    return times[keep], lanes[keep]
