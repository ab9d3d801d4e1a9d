"""Controllers industry compares against: constant speed, feed-forwards, the baseline.

All are pure functions ``(state, params) -> action`` in [-1, 1], usable inside jit.
The rule-based baseline is part of the machine's own control system: run it with
the planned delay at 0 (its commands execute after the control delay only).
:func:`oracle` is no controller a machine could run: a reference that reads a
recorded trace ahead of time, to measure what knowing the inflow is worth.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from packline import boxes as bx
from packline.belts import box_x
from packline.config import EnvParams, matched_speed
from packline.env import EnvState, action_of_speed, clipped_action_of_speed
from packline.timing import ticks, to_ticks


@struct.dataclass
class BaselineParams:
    """Rule-based controller settings (fixed for judged runs)."""

    safety_margin: jnp.ndarray = 1.75  # x missing products x cycle time
    slow_fraction: jnp.ndarray = 0.30  # speed while a box is critical, x nominal
    count_reserved: jnp.ndarray = True  # reserved slots not yet picked count as missing


def constant(speed):
    """A controller that always commands ``speed`` m/s."""

    def act(state: EnvState, params: EnvParams):
        return action_of_speed(jnp.asarray(speed, jnp.float32), params)

    return act


def feed_forward_speed(
    state: EnvState, params: EnvParams, window_steps: int | None = None, counter: bool = False
):
    """Boxes needed per second for the inflow of the last window, times the pitch.

    Args:
        state: the line at control step k.
        params: machine parameters.
        window_steps: static int, how many of the newest per-step buckets to count
            (1 .. ``params.cfg.inflow_steps``); None counts them all (the inflow
            window, 10 s by default).
        counter: static; count the infeed counter's passes instead of the vision's
            detections (the baseline and ``feed_forward`` read the vision).

    Returns:
        float32 [] speed, m/s, not held to the belt's range.
    """
    w = params.cfg.inflow_steps if window_steps is None else window_steps
    buckets = state.counts if counter else state.buckets
    rate = jnp.sum(buckets[-w:]) / (w * params.cfg.control_s)
    return matched_speed(rate, params)


def window_steps_of(window_s: float, params: EnvParams) -> int:
    """``window_s`` as whole control steps within the measured inflow window.

    Raises:
        ValueError: if it is not a whole number of control steps in 1 ..
            ``params.cfg.inflow_steps``.
    """
    n = round(window_s / params.cfg.control_s)
    if abs(n * params.cfg.control_s - window_s) > 1e-6 or not 1 <= n <= params.cfg.inflow_steps:
        raise ValueError(
            f"feed-forward window {window_s:g} s is not a whole number of control steps "
            f"({params.cfg.control_s:g} s) between 1 and {params.cfg.inflow_steps}"
        )
    return n


def feed_forward(window_s: float | None = None):
    """The baseline's feed-forward alone: the matched speed of the inflow window's count.

    Run with the planned delay, it acts on what the agent's observation holds (the
    inflow feature) and nothing else; on a trace it equals ``oracle(lead_s=14)``
    once the window has left the warm-up. ``window_s`` counts only the newest
    seconds of the line's own per-second detections instead (more than the
    agent's 10-s feature tells): with the default delays (gamma + delta = 9 s) it
    equals ``oracle(9 + window_s / 2, window_s)``.
    """

    def act(state: EnvState, params: EnvParams):
        w = None if window_s is None else window_steps_of(window_s, params)
        return clipped_action_of_speed(feed_forward_speed(state, params, w), params)

    return act


def counter_feed_forward():
    """The feed-forward of the counted inflow (``counterff``): a causal controller.

    The matched speed for what the infeed counter counted over the inflow window
    (10 s): with the default delays and the counter 8 s ahead of the vision, the
    products the vision detects in [k - 2, k + 8), exactly the window that
    ``oracle(lead_s=6)`` reads from a trace, so on a trace the two command the same
    from k = 2 s on. It needs no trace: the engineered predictor a policy reading
    the counter must beat.
    """

    def act(state: EnvState, params: EnvParams):
        return clipped_action_of_speed(feed_forward_speed(state, params, counter=True), params)

    return act


def critical(state: EnvState, params: EnvParams, bp: BaselineParams) -> jnp.ndarray:
    """Boxes whose open layer cannot be finished before they leave its robot's window.

    Returns:
        bool [B].
    """
    b, rb = state.boxes, state.robots
    n_layers = b.placed.shape[1]
    holding = rb.hand & ~rb.pending
    in_hand = (holding[:, None] & (rb.hand_box[:, None] == b.index[None, :]))[:, :, None] & (
        params.robot_layer[:, None, None] == jnp.arange(n_layers)[None, None, :]
    )
    in_hand = jnp.sum(in_hand, axis=0).astype(jnp.int32)
    done = b.placed + jnp.where(bp.count_reserved, in_hand, b.reserved)
    # The open layer: the lowest not yet done (the top one once all are).
    full_below = jnp.cumprod((done >= params.slots_per_layer).astype(jnp.int32), axis=1)
    layer = jnp.minimum(jnp.sum(full_below, axis=1), n_layers - 1).astype(jnp.int32)
    missing = params.slots_per_layer - bx.layer_col(done, layer)
    pattern = bx.box_pattern(b, params)
    robot = (params.robot_pattern[None, :] == pattern[:, None]) & (
        params.robot_layer[None, :] == layer[:, None]
    )
    hi = jnp.sum(jnp.where(robot, params.robot_x + params.place_half, 0.0), axis=1)
    x = box_x(b.index, state.travel, params)
    time_left = (hi - x) / jnp.maximum(state.v, 1e-3)
    need = missing.astype(jnp.float32) * params.cycle_s * bp.safety_margin
    return b.active & (missing > 0) & (x <= hi) & (need > time_left)


def baseline(bp: BaselineParams | None = None):
    """The rule-based controller: feed-forward, and a sharp slow-down for critical boxes."""
    bp = bp or BaselineParams()

    def act(state: EnvState, params: EnvParams):
        slow = bp.slow_fraction * params.v_nominal
        speed = jnp.where(
            jnp.any(critical(state, params, bp)), slow, feed_forward_speed(state, params)
        )
        return clipped_action_of_speed(speed, params)

    return act


def oracle(lead_s: float = 8.0, width_s: float = 10.0, factor: float = 1.0):
    """Clairvoyant feed-forward on a replayed trace (a reference, not a controller).

    The command chosen at k executes at t = k + gamma + delta; it is the matched
    speed for the products the trace detects in [t - lead_s - width_s / 2,
    t - lead_s + width_s / 2), read from the recording, so with the default delays
    and lead it knows detections up to 6 s after k; the part of that window before
    t = 0 is counted at the steady warm-up's rate. ``factor`` scales the speed (the
    spec's steady-inflow check runs at 0.998 x matched). Meaningful only when
    ``params.scenario.use_trace``.
    """

    def act(state: EnvState, params: EnvParams):
        dt = params.cfg.dt
        t_exec = (state.step + ticks(params).delay_steps) * params.cfg.ticks_per_step
        hi = t_exec - to_ticks(lead_s - width_s / 2, dt)
        lo = hi - to_ticks(width_s, dt)
        tt = params.scenario.trace_ticks  # int32 [n_lanes, N], padded after trace_len
        recorded = jnp.arange(tt.shape[1])[None, :] < params.scenario.trace_len[:, None]
        count = jnp.sum(recorded & (tt >= lo) & (tt < hi)).astype(jnp.float32)
        # Before t = 0 the line ran the steady warm-up, not the trace: count it at its rate.
        warm_s = jnp.clip(jnp.minimum(hi, 0) - lo, 0, hi - lo).astype(jnp.float32) * dt
        count = count + jnp.sum(state.inflow.warm_rate) * warm_s
        speed = factor * matched_speed(count / width_s, params)
        return clipped_action_of_speed(speed, params)

    return act
