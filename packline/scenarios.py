"""Product inflow: exact replay of a recorded trace, or in-graph randomisation.

Every episode of the randomised inflow draws, per lane, a base rate in 120-135
products/min, a slow drift, an oscillation, sustained steps, dips and short
one-lane gaps (up to 2 s, the products missing, no catch-up): the judged traces'
kind. Options with their own rates, all off by default (the judged kind):

* stoppages (``stop_prob`` per slot, 2 s to ``stop_max_s`` long) of one lane, or of
  every lane (``both_stop_prob``: the other lanes stop as long as lane 0, up to 5 s
  apart; on the two-lane reference, both), each followed by
  a catch-up surge that releases the products held back at ``surge_lo``-``surge_hi``
  times the lane's rate until the backlog is cleared (the stop set's 1.2), or at the
  minimum headway (both 0, as before);
* start-up episodes (``startup_prob``): the line starts empty (no product on the
  belts or the infeed, no warm-up inflow) and the inflow ramps up linearly from
  zero over ``ramp_lo_s``-``ramp_hi_s``, starting at the counter at t = 0 (so at
  the vision ``counter_lead_s`` later);
* windows of a user's recordings (``rec_fraction``, ``train.recordings``): the
  episode replays a window of a recording exactly, as a trace.

Which of these an episode is (and its ramp, surge rates, recording and window) is
a pure function of its hash seed (:func:`episode_kind`), so the state tree is the
same whatever the options. The rate is evaluated once per control step;
interarrival gaps are drawn per arrival with counter-based hash noise (see
:mod:`packline.rng`).

The infeed: products pass the infeed counter ``counter_lead_s`` (8 s) before the
vision detects them. The source (generator or trace) runs that far ahead of the
vision, on the vision's clock: at tick ``t`` it emits the products detected at
``t + lead``, which enter a per-lane FIFO (the infeed, fixed transit) and leave it
at their detection tick. The FIFO itself is :mod:`packline.infeed`; this module is
the inflow's source and feeds it. The infeed starts full (:func:`fill_infeed`) and
keeps an exact account: counted = detected + on the infeed (+ dropped, never in a
valid configuration: see :mod:`packline.infeed`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from packline import infeed as ifd
from packline import rng
from packline.config import EnvConfig, EnvParams, default_scenario
from packline.gates import GATE_MAX_BATCH, when_any
from packline.timing import to_ticks

WARM_JITTER = 0.03  # relative interarrival jitter of the steady warm-up inflow
BIG_TICK = 2**30  # a tick no run reaches: "never" in tick arrays
BOTH_LAG_S = 5.0  # an all-lane stoppage's other lanes start up to this much before or after
_SURGE_STREAM = 150  # hash streams 150 + lane of the surge draws of lanes 2.. (0, 1: kind's)
_KIND_STREAM = 50  # hash streams 50.. of the episode's kind (rng.uniform, counter 0)
RAMP_FLOOR = 1e-3  # smallest ramp factor rate_at reports once a start-up's ramp is under way


@struct.dataclass
class InflowState:
    """Inflow generator state and the episode's scenario draw."""

    seed: jnp.ndarray  # uint32 [] hash seed of this episode
    next_tick: jnp.ndarray  # int32 [n] next arrival tick per lane (generated modes)
    frac: jnp.ndarray  # float32 [n] fraction of a tick carried to the next gap (no bias)
    count: jnp.ndarray  # int32 [n] products detected per lane since t = 0 (trace pointer)
    warm_count: jnp.ndarray  # int32 [n] products detected in the warm-up
    backlog: jnp.ndarray  # float32 [n] products held back by a stoppage, to catch up
    rate: jnp.ndarray  # float32 [n] current randomised rate, products/s
    base: jnp.ndarray  # float32 [n] base rate, products/s
    spread: jnp.ndarray  # float32 [n] interarrival spread (0 steady .. 1 shifted exp.)
    wave: jnp.ndarray  # float32 [n, 2, 3] (drift, oscillation) x (amp, period s, phase)
    steps: jnp.ndarray  # float32 [n, 2, 2] (two steps) x (time s, relative size)
    dips: jnp.ndarray  # float32 [n, E, 3] (centre s, width s, depth)
    stop_start: jnp.ndarray  # int32 [n, 2E] gap / stoppage start tick (huge: inactive)
    stop_end: jnp.ndarray  # int32 [n, 2E] gap / stoppage end tick
    stop_catchup: jnp.ndarray  # bool [n, 2E] the slot is a stoppage (caught up), not a gap
    warm_rate: jnp.ndarray  # float32 [n] steady warm-up rate, products/s
    infeed: ifd.Infeed  # products between the counter and the vision (ring, Q per lane)


def _uniforms(keys, shapes, bounds) -> list[jnp.ndarray]:
    """``jax.random.uniform(keys[i], shapes[i], float32, lo_i, hi_i)`` for every i, at once.

    The bits of the separate calls in one Threefry program. XLA compiles each
    Threefry call apart, and the draw's 28 calls (20 uniform draws, 4 splits, 3
    fold-ins and the seed's bits; 6 now) were most of a reset's compile time. Under
    jax's default ``jax_threefry_partitionable`` a draw's element is a function of
    its key and its flat index only, so each call is the first elements of one flat
    draw per key, reshaped (``tests/packline/test_scenarios.py`` checks the bits
    against the separate calls).

    Args:
        keys: [K, 2] PRNG keys.
        shapes: K shapes.
        bounds: K pairs (lo, hi) of scalars.

    Returns:
        K float32 arrays, of ``shapes``.
    """
    size = max(math.prod(s) for s in shapes)
    lo = jnp.stack([jnp.asarray(b[0], jnp.float32) for b in bounds])
    hi = jnp.stack([jnp.asarray(b[1], jnp.float32) for b in bounds])
    flat = jax.vmap(lambda k, a, b: jax.random.uniform(k, (size,), jnp.float32, a, b))(keys, lo, hi)
    return [f[: math.prod(s)].reshape(s) for f, s in zip(flat, shapes, strict=True)]


def _draws(key: jax.Array, params: EnvParams) -> dict[str, jnp.ndarray]:
    """Every ``jax.random`` draw of an episode's scenario, by name.

    Each is one call of ``jax.random.uniform`` (the seed: ``bits``) on the key it
    always had: the 13 keys split from ``key``, the 3 from ``ks[11]``, the 5 from
    ``fold_in(key, 11)`` (the interruptions) and the 2 from ``fold_in`` of that key
    and 5 (the all-lane stoppages); the seed's key is ``fold_in(key, 7)``. The
    uniform draws are drawn together (:func:`_uniforms`), as are the splits of a
    level (a split's first keys are those of a shorter split).
    """
    sp, cfg = params.scenario, params.cfg
    e, horizon, n = cfg.scenario_events, params.episode_s, cfg.n_lanes
    ks = jax.random.split(key, 13)
    folds = jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.array([11, 7], jnp.uint32))
    k_both = jax.random.fold_in(folds[0], 5)
    splits = jax.vmap(lambda k: jax.random.split(k, 5))(jnp.stack([ks[11], folds[0], k_both]))
    k_stop, k, kb = splits[0, :3], splits[1], splits[2, :2]
    draws = [  # name, key, shape, (lo, hi)
        ("on", ks[0], (n, 3, e), (0, 1)),
        ("drift_amp", ks[1], (n,), (0, sp.drift_amp)),
        ("drift_period", ks[2], (n,), (300, 1200)),
        ("osc_amp", ks[3], (n,), (0, sp.osc_amp)),
        ("osc_period", ks[4], (n,), (20, 120)),
        ("phase", ks[5], (n, 2, 1), (0, 2 * jnp.pi)),
        ("step_at", ks[6], (n, 2), (0, horizon)),
        ("step_size", ks[7], (n, 2), (-sp.step_amp, sp.step_amp)),
        ("dip_at", ks[8], (n, e), (0, horizon)),
        ("dip_len", ks[9], (n, e), (5, 30)),
        ("dip_depth", ks[10], (n, e), (0.05, 1.0)),
        ("base", k_stop[2], (n,), (sp.rate_lo, sp.rate_hi)),
        ("spread", ks[12], (n,), (sp.cv_lo, sp.cv_hi)),
        ("gap_start", k[0], (n, e), (0, horizon)),
        ("gap_len", k[1], (n, e), (sp.gap_min_s, jnp.maximum(sp.gap_max_s, sp.gap_min_s))),
        ("stop_start", k[2], (n, e), (0, horizon)),
        ("stop_len", k[3], (n, e), (2.0, jnp.maximum(sp.stop_max_s, 2.0))),
        ("stop_on", k[4], (n, e), (0, 1)),
        ("both_on", kb[0], (e,), (0, 1)),
        ("both_lag", kb[1], (e,), (-BOTH_LAG_S, BOTH_LAG_S)),
    ]
    names, keys, shapes, bounds = zip(*draws, strict=True)
    out = dict(zip(names, _uniforms(jnp.stack(keys), shapes, bounds), strict=True))
    out["seed"] = jax.random.bits(folds[1], (), jnp.uint32)
    return out


@struct.dataclass
class EpisodeKind:
    """What an episode is, beyond its scenario draw (see :func:`episode_kind`)."""

    startup: jnp.ndarray  # bool [] a start-up from an empty line
    ramp_s: jnp.ndarray  # float32 [] the start-up's ramp length, s
    belt_moving: jnp.ndarray  # bool [] a start-up's box belt runs at nominal speed
    surge: jnp.ndarray  # float32 [n_lanes] catch-up rate / lane rate (0: minimum headway)
    use_rec: jnp.ndarray  # bool [] the episode replays a window of a recording
    rec: jnp.ndarray  # int32 [] which recording
    rec_start_s: jnp.ndarray  # int32 [] the window's start in the recording, s
    window_s: jnp.ndarray  # int32 [] the window's length, s (episode_s without one)


def episode_kind(seed, params: EnvParams) -> EpisodeKind:
    """An episode's kind: a pure function of its hash seed (uint32 []).

    Start-up or not (``startup_prob``) and its ramp, the surges' rates, and whether
    it replays a window of a recording (``rec_fraction``; the recording uniform,
    the window's start uniform in whole seconds such that it fits in the recording,
    or 0 for a recording shorter than an episode). A start-up is never a recording.
    """
    sp = params.scenario
    u = rng.uniform(seed, _KIND_STREAM + jnp.arange(8), 0)
    startup = (u[0] < sp.startup_prob) & ~sp.use_trace & ~sp.steady
    ramp_s = sp.ramp_lo_s + u[1] * (sp.ramp_hi_s - sp.ramp_lo_s)
    lanes = jnp.arange(params.cfg.n_lanes)
    streams = jnp.where(lanes < 2, _KIND_STREAM + 3 + lanes, _SURGE_STREAM + lanes)
    surge = sp.surge_lo + rng.uniform(seed, streams, 0) * (sp.surge_hi - sp.surge_lo)
    n_rec = sp.rec_ticks.shape[0]
    episode = jnp.round(params.episode_s).astype(jnp.int32)
    if n_rec:
        use_rec = (u[5] < sp.rec_fraction) & ~sp.use_trace
        rec = jnp.minimum(jnp.floor(u[6] * n_rec).astype(jnp.int32), n_rec - 1)
        span = sp.rec_span_s[rec]
        room = jnp.maximum(span - episode, 0)
        start = jnp.minimum(jnp.floor(u[7] * (room + 1)).astype(jnp.int32), room)
        window = jnp.where(use_rec, jnp.minimum(episode, span - start), episode)
        startup = startup & ~use_rec
    else:
        use_rec, rec, start, window = jnp.bool_(False), jnp.int32(0), jnp.int32(0), episode
    return EpisodeKind(
        startup=startup,
        ramp_s=ramp_s,
        belt_moving=u[2] < 0.5,
        surge=surge,
        use_rec=use_rec,
        rec=rec,
        rec_start_s=start,
        window_s=window,
    )


def window_steps(state: InflowState, params: EnvParams) -> jnp.ndarray:
    """Control steps of the episode: int32 [], shorter for a short recording's window."""
    kind = episode_kind(state.seed, params)
    return jnp.round(kind.window_s / params.cfg.control_s).astype(jnp.int32)


def ramp_factor(kind: EpisodeKind, t_s, params: EnvParams) -> jnp.ndarray:
    """A start-up's rate factor at ``t_s`` (vision clock): float32 [], 1 otherwise.

    0 until ``counter_lead_s`` (the ramp starts at the counter at t = 0), then
    linear to 1 over ``kind.ramp_s`` (at least ``RAMP_FLOOR`` once under way).
    """
    x = (t_s - params.counter_lead_s) / kind.ramp_s
    ramp = jnp.where(x < 0, 0.0, jnp.clip(x, RAMP_FLOOR, 1.0))
    return jnp.where(kind.startup, ramp, 1.0).astype(jnp.float32)


def draw(key: jax.Array, params: EnvParams) -> InflowState:
    """Draw an episode's inflow scenario (used for randomised episodes).

    Args:
        key: PRNG key of this episode's scenario.
        params: machine parameters (``params.scenario`` holds the ranges).

    Returns:
        A fresh :class:`InflowState` positioned at the start of the warm-up.
    """
    sp, cfg = params.scenario, params.cfg
    n = cfg.n_lanes
    u = _draws(key, params)
    on = (u["on"] < sp.event_prob) & ~sp.steady
    wave = jnp.stack(
        [
            jnp.stack([u["drift_amp"], u["drift_period"]], -1),
            jnp.stack([u["osc_amp"], u["osc_period"]], -1),
        ],
        1,
    )
    wave = jnp.concatenate([wave, u["phase"]], -1)
    wave = wave * jnp.where(sp.steady, jnp.array([0.0, 1.0, 1.0]), 1.0)
    steps = jnp.stack([u["step_at"], u["step_size"]], -1)
    steps = steps * jnp.where(sp.steady, jnp.array([1.0, 0.0]), 1.0)
    dips = jnp.stack([u["dip_at"], u["dip_len"], u["dip_depth"] * sp.dip_depth * on[:, 0]], -1)
    start, end, catchup = _interruptions(u, on[:, 1], params)
    base = u["base"] / 60.0
    spread = u["spread"]
    state = InflowState(
        seed=u["seed"],
        next_tick=jnp.full((n,), -BIG_TICK, jnp.int32),
        frac=jnp.zeros((n,), jnp.float32),
        count=jnp.zeros((n,), jnp.int32),
        warm_count=jnp.zeros((n,), jnp.int32),
        backlog=jnp.zeros((n,), jnp.float32),
        rate=base,
        base=base,
        spread=spread,
        wave=wave,
        steps=steps,
        dips=dips,
        stop_start=start,
        stop_end=end,
        stop_catchup=catchup,
        warm_rate=base,
        infeed=ifd.init(cfg.infeed_capacity, n),
    )
    first_minute = jnp.arange(60, dtype=jnp.float32) + 0.5
    warm = jnp.mean(jax.vmap(lambda t: rate_at(state, t, params))(first_minute), axis=0)
    warm = jnp.where(sp.use_trace, sp.warm_rate, warm)
    kind = episode_kind(state.seed, params)
    if sp.rec_ticks.shape[0]:
        first = (
            sp.rec_first[kind.rec, :, kind.rec_start_s + 60]
            - sp.rec_first[kind.rec, :, kind.rec_start_s]
        )
        rec_warm = jnp.maximum(first.astype(jnp.float32) / 60.0, 0.5)  # as a trace's
        warm = jnp.where(kind.use_rec, rec_warm, warm)
    # A start-up's first arrival: a uniform fraction of a mean gap into the ramp
    # (time-changed as every gap of the ramp, see _gap_ticks).
    first_gap = rng.uniform(state.seed, _KIND_STREAM + 8 + jnp.arange(n), 0) / base
    first_s = params.counter_lead_s + _ramped_gap(jnp.zeros((n,)), first_gap, kind.ramp_s)
    next_tick = jnp.where(kind.startup, to_ticks(first_s, cfg.dt), state.next_tick)
    return state.replace(
        warm_rate=warm, rate=_rate(state, jnp.float32(0.0), params), next_tick=next_tick
    )


def _interruptions(u: dict[str, jnp.ndarray], gap_on, params: EnvParams):
    """Short gaps (no catch-up) and optional stoppages (caught up) of one episode.

    Args:
        u: the scenario's draws (:func:`_draws`).
        gap_on: bool [n_lanes, E] which gap slots are active (``event_prob``).
        params: machine parameters (``gap_min_s``, ``gap_max_s``, ``stop_prob``,
            ``stop_max_s``, ``both_stop_prob`` of ``params.scenario``).

    Returns:
        (start, end, catchup): int32 [n_lanes, 2E] ticks (inactive: huge) and bool
        [n_lanes, 2E], the gap slots first.
    """
    sp, cfg = params.scenario, params.cfg
    e, n = cfg.scenario_events, cfg.n_lanes
    gap_on = gap_on & (sp.gap_max_s > 0)
    stop_start, stop_len = u["stop_start"], u["stop_len"]
    stop_on = (u["stop_on"] < sp.stop_prob) & (sp.stop_max_s > 0)
    stop_on = stop_on & ~sp.steady
    # Every lane: the other lanes' slot j copies an active slot j of lane 0, up to
    # BOTH_LAG_S apart (one lag for all of them; on two lanes, lane 1's).
    both = (u["both_on"] < sp.both_stop_prob) & stop_on[0]
    lag = u["both_lag"]
    stop_start = stop_start.at[1:].set(jnp.where(both, stop_start[0] + lag, stop_start[1:]))
    stop_len = stop_len.at[1:].set(jnp.where(both, stop_len[0], stop_len[1:]))
    stop_on = stop_on.at[1:].set(stop_on[1:] | both)
    on = jnp.concatenate([gap_on, stop_on], axis=1)
    start = to_ticks(jnp.concatenate([u["gap_start"], stop_start], axis=1), cfg.dt)
    end = start + to_ticks(jnp.concatenate([u["gap_len"], stop_len], axis=1), cfg.dt)
    catchup = jnp.concatenate([jnp.zeros((n, e), bool), jnp.ones((n, e), bool)], axis=1)
    return jnp.where(on, start, BIG_TICK), jnp.where(on, end, BIG_TICK), catchup


def rate_at(state: InflowState, t_s, params: EnvParams) -> jnp.ndarray:
    """Randomised rate of every lane at ``t_s`` seconds (float32 [n_lanes], products/s).

    A start-up's ramp included (:func:`ramp_factor`; exactly the unramped rate
    otherwise).
    """
    kind = episode_kind(state.seed, params)
    return _rate(state, t_s, params) * ramp_factor(kind, t_s, params)


def _rate(state: InflowState, t_s, params: EnvParams) -> jnp.ndarray:
    """The randomised rate before a start-up's ramp (float32 [n_lanes], products/s)."""
    amp, period, phase = state.wave[..., 0], state.wave[..., 1], state.wave[..., 2]
    rel = 1.0 + jnp.sum(amp * jnp.sin(2 * jnp.pi * t_s / period + phase), axis=-1)
    rel = rel + jnp.sum(jnp.where(t_s >= state.steps[..., 0], state.steps[..., 1], 0.0), axis=-1)
    c, w, d = state.dips[..., 0], state.dips[..., 1], state.dips[..., 2]
    dip = jnp.sum(d * jnp.exp(-0.5 * jnp.square((t_s - c) / w)), axis=-1)
    rate = state.base * rel * (1.0 - jnp.minimum(dip, 0.9))
    return jnp.clip(rate, 0.05, 0.95 / params.product_headway_s)


def update_rate(state: InflowState, tick, params: EnvParams) -> InflowState:
    """Re-evaluate the randomised rate (before a start-up's ramp) at a control instant."""
    t_s = jnp.asarray(tick).astype(jnp.float32) * params.cfg.dt
    return state.replace(rate=_rate(state, t_s, params))


def _ramped_gap(s, gap, ramp_s):
    """A gap stretched by a linear ramp from 0 to 1 over ``ramp_s`` (time change).

    Args:
        s: float [...] time since the ramp began, s (>= 0).
        gap: float [...] the gap at the full rate, s.
        ramp_s: float [] the ramp's length, s.

    Returns:
        float [...] g with the ramp's integral over [s, s + g] equal to ``gap``.
    """
    f = jnp.where(s < ramp_s, s * s / (2.0 * ramp_s), s - 0.5 * ramp_s)
    y = f + gap
    end = jnp.where(y < 0.5 * ramp_s, jnp.sqrt(2.0 * ramp_s * y), y + 0.5 * ramp_s)
    return end - s


def _gap_ticks(state: InflowState, tick, params: EnvParams):
    """Interarrival gap after an arrival at ``tick`` in each lane.

    A start-up's ramp stretches the gap (:func:`_ramped_gap`); a catch-up's gap is
    the minimum headway (jittered) or, with a surge rate, 1 / (surge x rate).

    Returns:
        (ticks, frac, used): int32 [n_lanes] whole ticks, float32 [n_lanes] the
        fraction carried to the next gap (so quantising to ticks adds no bias),
        float32 [n_lanes] backlog caught up.
    """
    dt, h = params.cfg.dt, params.product_headway_s
    warm = tick < 0
    rate = jnp.where(warm, state.warm_rate, state.rate)
    counter = jnp.where(warm, state.warm_count, state.count + 1_000_000)
    lanes = jnp.arange(state.rate.shape[0])
    u = rng.uniform(state.seed, lanes, counter)
    z = rng.normal(state.seed, lanes + max(4, lanes.shape[0]), counter)
    mean = 1.0 / rate
    random_gap = mean + (mean - h) * state.spread * (-jnp.log(u) - 1.0)
    steady_jitter = jnp.where(warm, WARM_JITTER, params.scenario.cv_lo)
    steady_gap = mean * (1.0 + steady_jitter * z)
    steady = warm | params.scenario.steady
    gap = jnp.where(steady, steady_gap, random_gap)
    kind = episode_kind(state.seed, params)
    since = jnp.asarray(tick).astype(jnp.float32) * dt - params.counter_lead_s
    ramping = kind.startup & ~warm & (since < kind.ramp_s)
    gap = jnp.where(ramping, _ramped_gap(jnp.maximum(since, 0.0), gap, kind.ramp_s), gap)
    catch_up = (state.backlog >= 1.0) & ~warm
    surge_gap = (0.85 + 0.3 * u) / (jnp.maximum(kind.surge, 1.0) * rate)
    gap = jnp.where(catch_up, jnp.where(kind.surge > 0, surge_gap, h * (1.0 + 0.15 * u)), gap)
    gap = jnp.maximum(gap, h)
    used = jnp.where(catch_up, jnp.maximum(1.0 - rate * gap, 0.0), 0.0)
    exact = gap / dt + state.frac
    whole = jnp.maximum(jnp.floor(exact), 1.0)
    return whole.astype(jnp.int32), exact - whole, used


def _next_gaps(arrive, state: InflowState, g, params: EnvParams):
    """:func:`_gap_ticks`, drawn only on ticks where a lane's generator emits.

    The draws are read only where ``arrive`` (bool [n_lanes]), so on the other ticks they
    are skipped (:func:`packline.gates.when_any`) and zeros stand in, unread.
    """

    def unread(*_):
        zero = jnp.zeros(state.rate.shape, jnp.float32)
        return jnp.zeros(state.rate.shape, jnp.int32), zero, zero

    args = (state, g, params)
    return when_any(jnp.any(arrive), _gap_ticks, unread, *args, max_batch=GATE_MAX_BATCH)


def _source(state: InflowState, g, params: EnvParams):
    """Products the source emits at generator tick ``g`` (their detection tick).

    The steady warm-up for ``g < 0`` (none in a start-up); then the trace
    (exactly its ticks), a recording's window (exactly its ticks, shifted by the
    window's start) or the randomised scenario (quiet before a start-up's ramp).

    Returns:
        (state, emit): the advanced state and bool [n_lanes].
    """
    sp, dt = params.scenario, params.cfg.dt
    kind = episode_kind(state.seed, params)
    warm = g < 0
    inside = (g >= state.stop_start) & (g < state.stop_end)
    quiet = kind.startup & (g < to_ticks(params.counter_lead_s, dt))
    stopped = (jnp.any(inside, axis=-1) & ~warm & ~sp.use_trace) | quiet
    held = jnp.any(inside & state.stop_catchup, axis=-1) & stopped
    due = g >= state.next_tick
    gen_arrive = due & ~stopped
    lane_idx = jnp.minimum(state.count, sp.trace_ticks.shape[1] - 1)
    head = jnp.take_along_axis(sp.trace_ticks, lane_idx[:, None], axis=1)[:, 0]
    trace_arrive = (head <= g) & (state.count < sp.trace_len)
    emit = jnp.where(warm | ~sp.use_trace, gen_arrive, trace_arrive)
    if sp.rec_ticks.shape[0]:
        lanes = jnp.arange(params.cfg.n_lanes)
        ptr = sp.rec_first[kind.rec, lanes, kind.rec_start_s] + state.count
        at = jnp.minimum(ptr, sp.rec_ticks.shape[2] - 1)
        rec_head = sp.rec_ticks[kind.rec, lanes, at] - to_ticks(kind.rec_start_s, dt)
        rec_arrive = (rec_head <= g) & (ptr < sp.rec_len[kind.rec])
        emit = jnp.where(~warm & kind.use_rec, rec_arrive, emit)
    gap, frac, used = _next_gaps(gen_arrive, state, g, params)
    next_tick = jnp.where(gen_arrive, g + gap, state.next_tick)
    frac = jnp.where(gen_arrive, frac, state.frac)
    t_g = jnp.asarray(g).astype(jnp.float32) * dt
    rate_now = state.rate * ramp_factor(kind, t_g, params)
    backlog = state.backlog + jnp.where(held, rate_now * dt, 0.0)
    backlog = jnp.where(gen_arrive, jnp.maximum(backlog - used, 0.0), backlog)
    new = state.replace(
        next_tick=next_tick,
        frac=frac,
        backlog=backlog,
        count=state.count + (emit & ~warm),
        warm_count=state.warm_count + (emit & warm),
    )
    return new, emit


def arrivals(state: InflowState, tick, lead, params: EnvParams):
    """Products counted at the infeed counter and detected by the vision at ``tick``.

    The source emits the products detected at ``tick + lead``; they pass the
    counter now and enter the infeed (:func:`packline.infeed.push`); those due at
    ``tick`` leave it (:func:`packline.infeed.pop_due`).

    Args:
        state: inflow state.
        tick: int32 [] current tick (negative in the warm-up).
        lead: int32 [] the counter's lead over the vision, ticks.
        params: machine parameters.

    Returns:
        (state, counted, arrive): the advanced state, bool [n_lanes] products passing
        the counter (detected at ``tick + lead``) and bool [n_lanes] detected now.
    """
    g = tick + lead
    state, counted = _source(state, g, params)
    queue, _ = ifd.push(state.infeed, counted, g)
    queue, arrive = ifd.pop_due(queue, tick)
    return state.replace(infeed=queue), counted, arrive


def fill_infeed(state: InflowState, first_tick, lead, params: EnvParams):
    """Fill the infeed before the first tick: what the vision detects in the first ``lead``.

    Args:
        state: a freshly drawn inflow state.
        first_tick: int32 [] the warm-up's first tick.
        lead: int32 [] the counter's lead, ticks.
        params: machine parameters.

    Returns:
        (state, counted): the state with the infeed full and its rate set for
        ``first_tick + lead``, and int32 [2] (run, warm-up tag) products counted.
    """

    def emit(st, g):
        return _source(st, g, params)

    queue, state, n = ifd.fill(state.infeed, state, emit, first_tick, lead)
    return update_rate(state.replace(infeed=queue), first_tick + lead, params), n


def on_infeed(state: InflowState) -> jnp.ndarray:
    """Products on the inflow's infeed by tag, int32 [2] (:func:`packline.infeed.on_infeed`)."""
    return ifd.on_infeed(state.infeed)


# ----------------------------------------------------------------------- host side


def sample_trace(key: jax.Array, params: EnvParams, seconds: float):
    """Detections of one randomised scenario from t = 0, as a trace would hold them.

    The generator alone (no machine), its rate re-evaluated at control instants as
    in :mod:`packline.env`: what a training episode's vision detects.

    Args:
        key: PRNG key of the scenario (as ``reset`` splits it off).
        params: machine parameters with a randomised scenario.
        seconds: how long to sample.

    Returns:
        (times_s, lanes): float64 [N] sorted detection times and int64 [N] lanes.
    """
    per, dt = params.cfg.ticks_per_step, params.cfg.dt

    def body(state, tick):
        state = jax.lax.cond(
            tick % per == 0, lambda s: update_rate(s, tick, params), lambda s: s, state
        )
        state, emit = _source(state, tick, params)
        return state, emit

    ticks = jnp.arange(round(seconds / dt), dtype=jnp.int32)
    _, emit = jax.jit(lambda s: jax.lax.scan(body, s, ticks))(draw(key, params))
    tick, lane = np.nonzero(np.asarray(emit))
    order = np.lexsort((lane, tick))
    return np.round(tick[order] * dt, 6), lane[order].astype(np.int64)


def steady_scenario(rate_per_min: float, jitter: float = 0.03, cfg: EnvConfig | None = None):
    """Steady inflow at ``rate_per_min`` per lane with relative interarrival jitter."""
    cfg = cfg or EnvConfig()
    f = jnp.float32
    return default_scenario(cfg).replace(
        rate_lo=f(rate_per_min),
        rate_hi=f(rate_per_min),
        cv_lo=f(jitter),
        cv_hi=f(jitter),
        steady=jnp.bool_(True),
        stop_max_s=f(0.0),
    )
