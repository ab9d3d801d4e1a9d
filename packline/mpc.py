"""A model-predictive controller (``mpc``): the simulator rolled forward from the line at k.

At each control step the controller copies the line's state into a *model* that
knows only what the machine knows at k (:func:`model`): the products, boxes,
robots and commands in flight as they are, the products on the infeed with their
detection instants, and beyond them a steady inflow per lane at the rate the
infeed counter counted over its window (no jitter). The model never reads the
replayed trace: its scenario is a fresh steady one (``use_trace`` off), so
``params.scenario.trace_ticks`` is out of its reach. It rolls the model over a
horizon for each of a set of candidate speed profiles (:func:`profiles`), scores
each by the reward's terms summed over the horizon (lost products, empty and
partly filled boxes, command changes) and applies the best profile's first
command (receding horizon).

Everything is pure and jittable; a decision costs ``candidates x horizon``
simulated control steps (1,472 for 32 candidates over 46 s).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from packline import delays, env
from packline import infeed as ifd
from packline.config import EnvConfig, EnvParams, ScenarioParams, default_scenario, matched_speed
from packline.env import EnvState
from packline.scenarios import BIG_TICK, InflowState
from packline.timing import ticks

MIN_RATE = 0.05  # products/s a lane must have been counted at to flow in the model


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """The controller's settings (static).

    Attributes:
        candidates: speed profiles tried per decision (even, >= 2).
        horizon_s: the rollout, s (whole control steps).
        spread: the first segment's levels span the last command +- this, m/s
            (:func:`levels`).
        seg_s: length of the first segment, s; after it a profile returns to the
            counted matched speed or holds its level (half the candidates each).
    """

    candidates: int = 32
    horizon_s: float = 46.0
    spread: float = 0.02
    seg_s: float = 10.0

    def __post_init__(self):
        if self.candidates < 2 or self.candidates % 2:
            raise ValueError(f"mpc candidates must be even and >= 2, got {self.candidates}")
        if not self.horizon_s >= 1 or not self.seg_s >= 1 or not self.spread >= 0:
            raise ValueError(
                f"mpc needs horizon >= 1 s, seg >= 1 s, spread >= 0; got horizon="
                f"{self.horizon_s:g}, seg={self.seg_s:g}, spread={self.spread:g}"
            )


def counted_rate(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """Products/s per lane the infeed counter counted over its window, float32 [n_lanes]."""
    w = params.cfg.inflow_steps
    return jnp.sum(state.counts[-w:], axis=0).astype(jnp.float32) / (w * params.cfg.control_s)


def steady_scenario(cfg: EnvConfig) -> ScenarioParams:
    """A generated, steady, jitter-free scenario with no trace and no events (traced-free):
    :func:`packline.config.default_scenario` with a one-tick trace and every randomised
    range at zero."""
    f, zero = jnp.float32, jnp.float32(0.0)
    events = ("drift_amp", "osc_amp", "step_amp", "dip_depth", "gap_min_s", "gap_max_s")
    events += ("stop_max_s", "event_prob", "stop_prob")
    base = default_scenario(dataclasses.replace(cfg, trace_capacity=1))
    return base.replace(
        warm_rate=jnp.zeros((cfg.n_lanes,), f),
        rate_lo=zero,
        rate_hi=zero,
        cv_lo=zero,  # the steady gap's jitter: none
        cv_hi=zero,
        steady=jnp.bool_(True),
        ramp_lo_s=f(1.0),
        ramp_hi_s=f(1.0),
        **{name: zero for name in events},
    )


def steady_inflow(state: EnvState, rate, params: EnvParams) -> InflowState:
    """The line's inflow with its source replaced by a steady one at ``rate`` (per lane).

    The infeed (the products counted, with their detection ticks) is kept; the next
    product of a lane passes the counter one mean gap after the last one counted
    (never before the next tick), none on a lane counted below ``MIN_RATE``.
    """
    inf, cfg = state.inflow, params.cfg
    q, n = inf.infeed, cfg.n_lanes
    g_now = state.step * cfg.ticks_per_step + ticks(params).lead  # next generator tick
    cap = q.det.shape[1]
    newest = jnp.take_along_axis(q.det, jnp.mod(q.pushed - 1, cap)[:, None], axis=1)[:, 0]
    gap = jnp.round(1.0 / jnp.maximum(rate, MIN_RATE) / cfg.dt).astype(jnp.int32)
    nxt = jnp.where(ifd.size(q) > 0, jnp.maximum(newest + gap, g_now), g_now + gap // 2)
    nxt = jnp.where(rate >= MIN_RATE, nxt, BIG_TICK)
    zn = jnp.zeros((n,), jnp.float32)
    one = jnp.ones_like(inf.wave)
    ze = jnp.zeros(inf.dips.shape[:2], jnp.float32)
    return inf.replace(
        next_tick=nxt.astype(jnp.int32),
        frac=zn,
        backlog=zn,
        rate=rate,
        base=rate,
        spread=zn,
        wave=one.at[..., 0].set(0.0),  # no amplitude (periods 1 s: no division by 0)
        steps=jnp.zeros_like(inf.steps),
        dips=jnp.stack([ze, ze + 1.0, ze], -1),  # no depth (widths 1 s)
        stop_start=jnp.full_like(inf.stop_start, BIG_TICK),
        stop_end=jnp.full_like(inf.stop_end, BIG_TICK),
        stop_catchup=jnp.zeros_like(inf.stop_catchup),
        warm_rate=rate,
    )


def model(state: EnvState, params: EnvParams) -> tuple[EnvState, EnvParams]:
    """The line at k as the machine knows it, and params that roll it without the trace.

    Returns:
        (state, params): the state with :func:`steady_inflow` at the counted rate, and
        ``params`` with :func:`steady_scenario` in place of the replayed scenario.
    """
    rate = counted_rate(state, params)
    mparams = params.replace(scenario=steady_scenario(params.cfg))
    return state.replace(inflow=steady_inflow(state, rate, params)), mparams


def levels(u, y, half: int, spread) -> jnp.ndarray:
    """The first segment's speeds, float32 [half]: ``y + spread x o`` for ``o`` evenly
    spaced in [-1, 1] with 0 among them (holding the last command ``y``), and, for an
    even ``half``, the counted matched speed ``u`` (``counterff``'s command) too."""
    n = half if half % 2 else half - 1
    offsets = jnp.linspace(-1.0, 1.0, n) if n > 1 else jnp.zeros((1,))
    out = y + spread * offsets
    return out if half % 2 else jnp.concatenate([out, jnp.reshape(u, (1,))])


def profiles(u, y, cfg: MPCConfig, params: EnvParams, spread=None, seg_s=None) -> jnp.ndarray:
    """The candidate speed profiles, float32 [C, H] (m/s).

    Each holds one of :func:`levels` for ``seg_s``; then half return to the counted
    matched speed ``u`` and half hold their level over the horizon. ``spread`` and
    ``seg_s`` (default: ``cfg``'s) may be traced float32 [] (a tuning grid).
    """
    dk = params.cfg.control_s
    spread = cfg.spread if spread is None else spread
    seg_s = cfg.seg_s if seg_s is None else seg_s
    h = round(cfg.horizon_s / dk)
    half = cfg.candidates // 2
    level = levels(u, y, half, spread)
    t = dk * jnp.arange(h)[None, :]
    back = jnp.where(t < seg_s, level[:, None], u)
    hold = jnp.broadcast_to(level[:, None], (half, h))
    return jnp.clip(jnp.concatenate([back, hold]), params.v_min, params.v_max)


def rollout_score(state: EnvState, params: EnvParams, speeds) -> jnp.ndarray:
    """The reward summed over one profile's rollout (float32 []; higher is better)."""

    def body(j, carry):
        s, total = carry
        s, _, r, *_ = env.step(s, env.action_of_speed(speeds[j], params), params)
        return s, total + r

    return jax.lax.fori_loop(0, speeds.shape[0], body, (state, jnp.float32(0.0)))[1]


def decide(state: EnvState, params: EnvParams, cfg: MPCConfig, spread=None, seg_s=None):
    """The best candidate's first command at k (m/s, float32 []) and every score [C]."""
    mstate, mparams = model(state, params)
    u = matched_speed(jnp.sum(counted_rate(state, params)), params)
    y = delays.latest(state.commands, state.step - 1 + ticks(params).delay_steps)
    cand = profiles(u, y, cfg, params, spread, seg_s)
    scores = jax.lax.map(lambda sp: rollout_score(mstate, mparams, sp), cand)
    return cand[jnp.argmax(scores), 0], scores


def mpc(cfg: MPCConfig | None = None, spread=None, seg_s=None):
    """The model-predictive controller: ``act(state, params) -> action`` in [-1, 1].

    ``spread`` and ``seg_s`` override ``cfg``'s with traced values (a tuning grid).
    """
    cfg = cfg or MPCConfig()

    def act(state: EnvState, params: EnvParams):
        speed, _ = decide(state, params, cfg, spread, seg_s)
        return env.clipped_action_of_speed(speed, params)

    return act
