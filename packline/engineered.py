"""Controllers a controls engineer would build on the counter's feed-forward.

All are pure functions ``(state, params) -> action`` in [-1, 1], usable inside jit,
run with the planned delay of ``counterff`` (the machine's delta, 8 s on the
reference). They read only what the machine knows at control step k.

A controller here has no state of its own: the memory a filter needs is the last
command it issued, which the line keeps in its ring of commands in flight
(:func:`last_command`). So the low-pass filter
``y_k = y_{k-1} + dk / tau (u_k - y_{k-1})`` reads ``y_{k-1}`` back from the ring.

* :func:`low_pass` (``counterff:lp``): the counter's matched speed through that
  first-order filter, optionally held to ``rate x a_max x dk`` per step.
* :func:`feedback` (``counterff:fb``): the matched speed plus a correction
  proportional to :func:`imbalance` (usable free slots against the products
  counted and detected for them), optionally through the same filter.

The model-predictive controller is :mod:`packline.mpc`.
"""

from __future__ import annotations

import jax.numpy as jnp

from packline import delays
from packline import slot_balance as sb
from packline.config import EnvParams, matched_speed
from packline.env import EnvState, clipped_action_of_speed, slot_balance
from packline.timing import ticks


def last_command(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """The speed commanded at k - 1 (m/s, float32 []), read from the command ring.

    What ``env.step`` holds on a non-finite action; in the warm-up's ring, its speed.
    """
    newest = state.step - 1 + ticks(params).delay_steps
    return delays.latest(state.commands, newest)


def counter_speed(state: EnvState, params: EnvParams, window_s) -> jnp.ndarray:
    """The matched speed of the counter's passes over its newest ``window_s`` (m/s).

    ``window_s`` (float32 [], may be traced) is rounded to whole control steps in
    1 .. ``inflow_steps``; the whole window (10 s) is ``counterff``'s speed.
    """
    dk, n = params.cfg.control_s, params.cfg.inflow_steps
    w = jnp.clip(jnp.round(jnp.asarray(window_s, jnp.float32) / dk), 1, n)
    newest = (jnp.arange(n) >= n - w)[:, None]
    rate = jnp.sum(jnp.where(newest, state.counts[-n:], 0)) / (w * dk)
    return matched_speed(rate, params)


def filtered(target, state: EnvState, params: EnvParams, tau_s, rate):
    """One step of the first-order filter from the last command towards ``target``.

    Args:
        target: float32 [] the filter's input u_k, m/s.
        state: the line at k (its command ring holds y_{k-1}).
        params: machine parameters.
        tau_s: float32 [] time constant, s (at most one control step: no filter).
        rate: float32 []; > 0 holds the change to ``rate x a_max x dk`` per step.

    Returns:
        float32 [] y_k, m/s, held to [v_min, v_max].
    """
    dk = params.cfg.control_s
    y_prev = last_command(state, params)
    alpha = jnp.minimum(dk / jnp.maximum(jnp.asarray(tau_s, jnp.float32), 1e-6), 1.0)
    y = y_prev + alpha * (jnp.clip(target, params.v_min, params.v_max) - y_prev)
    step = rate * params.a_max * dk
    y = jnp.where(rate > 0, y_prev + jnp.clip(y - y_prev, -step, step), y)
    return jnp.clip(y, params.v_min, params.v_max)


def low_pass(tau_s: float = 20.0, rate: float = 0.0, window_s: float = 10.0):
    """``counterff`` through a first-order low-pass of time constant ``tau_s``.

    The filter lags its input by about ``tau_s``, the counter's window by half its
    length: a shorter ``window_s`` buys back the filter's lag.

    Args:
        window_s: the counter's newest seconds counted (10: ``counterff``'s window).
        tau_s: time constant, s (<= dk: ``counterff`` itself); may be traced.
        rate: > 0 also holds each step's change to ``rate x a_max x dk``; may be traced.
    """

    def act(state: EnvState, params: EnvParams):
        u = counter_speed(state, params, window_s)
        return clipped_action_of_speed(filtered(u, state, params, tau_s, rate), params)

    return act


def usable_free_slots(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """:func:`packline.slot_balance.usable_free_slots` of the line at k (float32 [])."""
    return sb.usable_free_slots(state.boxes, state.travel, params)


imbalance = slot_balance  # what counterff:fb feeds back on (packline.env.slot_balance)


def feedback(
    kp: float = 0.05, ref: float = 54.0, tau_s: float = 0.0, rate: float = 0.0, window_s=10.0
):
    """``counterff`` plus a correction proportional to :func:`imbalance`.

    The speed is ``u_k - kp (e_k - ref) pitch / (L S)``: an imbalance of one box's
    worth of slots above ``ref`` slows the belt by a pitch over ``1 / kp`` s.

    Args:
        kp: gain, 1/s (0: ``counterff``).
        ref: the imbalance's set point, products (its steady value).
        tau_s: > dk passes the sum through :func:`filtered`'s low-pass.
        rate: > 0 holds each step's change to ``rate x a_max x dk``.
        window_s: the counter's newest seconds counted (10: ``counterff``'s window).

    Every argument may be a traced float32 [] (a tuning grid in one program).
    """

    def act(state: EnvState, params: EnvParams):
        u = counter_speed(state, params, window_s)
        per_slot = params.box_pitch / params.box_capacity_products
        target = u - kp * (imbalance(state, params) - ref) * per_slot
        return clipped_action_of_speed(filtered(target, state, params, tau_s, rate), params)

    return act
