"""A recorded trace as the scenario the env replays: host-side set-up, numpy only.

A trace (:class:`packline.traces.Trace`, detection times and lanes) becomes
``ScenarioParams`` whose inflow source replays it exactly, tick by tick: each
lane's detection ticks padded to a fixed capacity (so one compiled env serves every
trace of a suite), checked for one product per lane per tick. None of this runs in
the jitted graph; :mod:`packline.scenarios` is the inflow source that reads it there.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from packline.config import EnvConfig, default_scenario
from packline.scenarios import BIG_TICK


class TraceTickError(ValueError):
    """A trace the tick cannot represent (two products of one lane in one tick)."""


def trace_ticks(
    times_s: np.ndarray, lanes: np.ndarray, dt: float, name: str = "trace", n_lanes: int = 2
):
    """Detection ticks of each lane, checked for one product per lane per tick.

    Returns:
        list of ``n_lanes`` int64 arrays of ticks (lane 0 first).

    Raises:
        TraceTickError: naming the file and the two rows that share a tick.
        ValueError: a lane outside 0 .. n_lanes - 1.
    """
    lanes = np.asarray(lanes)
    if lanes.size and (lanes.min() < 0 or lanes.max() >= n_lanes):
        raise ValueError(
            f"{name}: lane {int(lanes.max() if lanes.max() >= n_lanes else lanes.min())} "
            f"is not a lane of this machine (0 .. {n_lanes - 1})"
        )
    ticks = np.rint(np.asarray(times_s, np.float64) / dt).astype(np.int64)
    out = []
    for lane in range(n_lanes):
        rows = np.flatnonzero(lanes == lane)
        t = ticks[rows]
        same = np.flatnonzero(np.diff(t) <= 0)
        if same.size:
            i = same[0]
            raise TraceTickError(
                f"{name}: lane {lane}, lines {rows[i] + 2} and {rows[i + 1] + 2} "
                f"(column time_s) fall in one "
                f"tick of {dt} s; use a smaller --dt"
            )
        out.append(t)
    return out


def trace_capacity(longest: int) -> int:
    """Padded trace length per lane for ``longest`` products: a multiple of 512."""
    return max(512, -(-longest // 512) * 512)


def trace_scenario(
    times_s, lanes, cfg: EnvConfig, name: str = "trace", capacity: int | None = None
):
    """ScenarioParams replaying a trace exactly, and the cfg with room for it.

    Args:
        times_s: float [N] detection times, sorted.
        lanes: int [N] lane of each detection.
        cfg: static configuration (its ``trace_capacity`` is raised if needed).
        name: used in error messages.
        capacity: padded length per lane (default: next multiple of 512).

    Returns:
        (scenario, cfg).
    """
    per_lane = trace_ticks(times_s, lanes, cfg.dt, name, cfg.n_lanes)
    longest = max(len(t) for t in per_lane)
    capacity = capacity or trace_capacity(longest)
    if capacity < longest:
        raise ValueError(f"{name}: {longest} products in one lane exceed capacity {capacity}")
    padded = np.full((cfg.n_lanes, capacity), BIG_TICK, np.int32)
    for lane, t in enumerate(per_lane):
        padded[lane, : len(t)] = t
    times = np.asarray(times_s, np.float64)
    warm = [
        np.count_nonzero((np.asarray(lanes) == ln) & (times < 60.0)) / 60.0
        for ln in range(cfg.n_lanes)
    ]
    cfg = dataclasses.replace(cfg, trace_capacity=capacity)
    sc = default_scenario(cfg).replace(
        use_trace=jnp.bool_(True),
        trace_ticks=jnp.asarray(padded),
        trace_len=jnp.asarray([len(t) for t in per_lane], jnp.int32),
        warm_rate=jnp.asarray(np.maximum(warm, 0.5), jnp.float32),
    )
    return sc, cfg


def replay_steps(times_s, cfg: EnvConfig) -> int:
    """Control steps that replay a trace in full.

    The trace's duration (its last detection rounded up to the second), extended by
    one step when the last detection rounds onto the tick that ends it (a detection
    at exactly 600.000 s is replayed, not cut off).
    """
    times = np.asarray(times_s, np.float64)
    if times.size == 0:
        return 0
    last = float(times.max())
    duration = math.ceil(last - 1e-9)
    last_tick = int(np.rint(last / cfg.dt))
    needed = math.ceil((last_tick + 1) / cfg.ticks_per_step)
    return max(round(duration / cfg.control_s), needed)
