"""What a critic may see in training and a policy never does: the hidden line.

Asymmetric actor-critic: the value function of a trainer may condition on the
full state of the line and on the randomised scenario's coming inflow (an
input-dependent baseline: the inflow is an exogenous input, so conditioning the
baseline on it keeps the policy gradient unbiased and removes the variance the
unpredictable stoppages add). The policy still sees only the observation of the
spec, unless trained with ``PPOConfig.actor_state`` (a diagnostic, not the spec's
observation): then it also reads the hidden line (:func:`state_features`), never
the future. Features, float32 [feature_count(cfg)], roughly in [-1, 1] or small counts:

- every box in the machine, oldest first: present, position from infeed to
  checkout, each layer placed or reserved / slots (bottom first), pattern
  (B x (3 + L): B x 5 on the reference);
- unassigned products on the product belt in 13 bins from detection to product
  checkout (0.5 m on the reference), and per robot: holding a product, bookings
  queued (13 + 2R);
- the box-belt commands in flight, executing at k .. k + max_delay_steps (the
  newest is the one chosen at k - 1; later steps repeat it, as the machine plans);
- per lane and second for the next FUTURE_S seconds: the scenario's rate
  (products/min, normalised) and whether the lane is stopped; the products held
  back by a stoppage per lane (n_lanes x FUTURE_S x 2 + n_lanes). Zero when replaying a trace, or a
  window of a recording in training (their future is not the generator's).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from packline import delays
from packline import scenarios as sc
from packline.belts import box_x, product_x
from packline.config import EnvConfig, EnvParams

FUTURE_S = 20  # seconds of coming inflow
PRODUCT_BINS = 13  # 0.5 m bins over the product belt


def box_features(cfg: EnvConfig) -> int:
    """Features per box: present, position, each layer's fill, pattern (5 on the reference)."""
    return 3 + cfg.n_layers


def state_feature_count(cfg: EnvConfig) -> int:
    """Length of :func:`state_features`: the line's hidden state, no future."""
    robots = 2 * cfg.n_robots
    return cfg.box_capacity * box_features(cfg) + PRODUCT_BINS + robots + cfg.max_delay_steps + 1


def feature_count(cfg: EnvConfig) -> int:
    """Length of :func:`features` for a line of static config ``cfg``."""
    return state_feature_count(cfg) + (2 * FUTURE_S + 1) * cfg.n_lanes


def _boxes(boxes, travel, params: EnvParams) -> jnp.ndarray:
    cap = boxes.active.shape[0]
    order = jnp.mod(boxes.tail + jnp.arange(cap), cap)
    slots = params.slots_per_layer.astype(jnp.float32)
    span = params.box_checkout_x - params.box_infeed_x
    on = boxes.active[order]
    x = (box_x(boxes.index[order], travel, params) - params.box_infeed_x) / span
    done = (boxes.placed + boxes.reserved)[order].astype(jnp.float32) / slots
    pattern = jnp.mod(boxes.index[order], params.cfg.n_patterns).astype(jnp.float32)
    layers = [done[:, lay] for lay in range(done.shape[1])]
    rows = jnp.stack([on, x, *layers, pattern], axis=1)
    return jnp.where(on[:, None], rows, 0.0).reshape(-1)


def _products_and_robots(pool, robots, tick, params: EnvParams) -> jnp.ndarray:
    x = product_x(pool.det, tick, params)
    edges = jnp.linspace(0.0, params.product_checkout_x, PRODUCT_BINS + 1)
    in_bin = (x[:, None] >= edges[None, :-1]) & (x[:, None] < edges[None, 1:])
    bins = jnp.sum(in_bin & pool.active[:, None], axis=0).astype(jnp.float32) / 4.0
    queued = (robots.q_tail - robots.q_head).astype(jnp.float32) / 4.0
    return jnp.concatenate([bins, robots.hand.astype(jnp.float32), queued])


def _commands(commands, step, delay_steps, params: EnvParams) -> jnp.ndarray:
    count = params.cfg.max_delay_steps + 1
    ahead = delays.targets(commands, step, step - 1 + delay_steps, count)
    span = jnp.maximum(params.v_max - params.v_min, 1e-6)
    return 2.0 * (ahead - params.v_min) / span - 1.0


def _future_inflow(inflow: sc.InflowState, tick, params: EnvParams) -> jnp.ndarray:
    dt = params.cfg.dt
    t = tick.astype(jnp.float32) * dt + jnp.arange(FUTURE_S, dtype=jnp.float32) + 0.5
    rates = jax.vmap(lambda s: sc.rate_at(inflow, s, params), out_axes=1)(t)  # [n_lanes, S]
    rate = rates * 60.0 / params.inflow_hi * 2.0 - 1.0
    ticks = jnp.round(t / dt).astype(jnp.int32)
    stopped = jnp.any(
        (ticks[None, :, None] >= inflow.stop_start[:, None, :])
        & (ticks[None, :, None] < inflow.stop_end[:, None, :]),
        axis=-1,
    ).astype(jnp.float32)
    out = jnp.concatenate([rate.reshape(-1), stopped.reshape(-1), inflow.backlog / 10.0])
    # A replayed trace, or a training episode replaying a recording's window, has no
    # generator future: the generator's rates and stops are not what comes.
    replayed = params.scenario.use_trace | sc.episode_kind(inflow.seed, params).use_rec
    return jnp.where(replayed, 0.0, out)


def state_features(state, delay_steps, params: EnvParams) -> jnp.ndarray:
    """The line's hidden state at its control instant, float32 [state_feature_count(cfg)].

    Box fills, unassigned products, robot queues and the commands in flight: what
    the machine knows at k, without the scenario's future. The first features of
    :func:`features`.

    Args:
        state: :class:`packline.env.EnvState`.
        delay_steps: int32 [] (gamma + delta) / dk.
        params: machine parameters.
    """
    tick = state.step * params.cfg.ticks_per_step
    return jnp.concatenate(
        [
            _boxes(state.boxes, state.travel, params),
            _products_and_robots(state.products, state.robots, tick, params),
            _commands(state.commands, state.step, delay_steps, params),
        ]
    ).astype(jnp.float32)


def features(state, delay_steps, params: EnvParams) -> jnp.ndarray:
    """Critic features of a line at its control instant, float32 [feature_count(cfg)].

    :func:`state_features` followed by the scenario's coming inflow.

    Args:
        state: :class:`packline.env.EnvState`.
        delay_steps: int32 [] (gamma + delta) / dk.
        params: machine parameters.
    """
    tick = state.step * params.cfg.ticks_per_step
    future = _future_inflow(state.inflow, tick, params)
    return jnp.concatenate([state_features(state, delay_steps, params), future]).astype(jnp.float32)
