"""The agent's observation: 5 + n_lanes features, three presence flags, and history.

Features, each mapped to [-1, 1] by 2 (x - lo) / (hi - lo) - 1: current and previous
box belt speed, inflow of each lane over the last 10 s (products/min) at the
infeed counter (8 s upstream of the vision, so the count at k is the vision's
detections in [k - 2, k + 8); ``EnvConfig.inflow_source = "vision"`` counts at
detection instead, the paper's literal features), distance to box checkout of the
closest empty box, distances to product checkout of the closest and second closest
unassigned products. A missing item gives +1 and a 0 presence flag. With
``EnvConfig.obs_imbalance`` (opt-in, not the spec's) the frame ends with the box slots'
balance at k (:func:`packline.slot_balance.imbalance`) over one box's slots, unclipped
and unmapped (about 54 / 12 on a steady reference line).

Matched (the paper's observation matching): the line predicted for k + gamma +
delta from the state at k alone, in closed form: products moved by v_P (gamma +
delta), boxes by the committed travel, assignments and inflow as at k, nothing
passing the counter after k. Products on the infeed at k (counted, not yet
detected) reach it only through the counts, never through the product distances:
the pool holds detected products alone. Plain: the line as it is at k.
"""

from __future__ import annotations

import jax.numpy as jnp

from packline.belts import box_x, product_x, travel_at
from packline.config import EnvParams


def _norm(x, lo, hi):
    return 2.0 * (x - lo) / (hi - lo) - 1.0


def _present(value, flag):
    return jnp.where(flag, value, 1.0), flag.astype(jnp.float32)


def _box_feature(boxes, travel, params: EnvParams):
    """Distance to checkout of the closest empty box at ``travel`` (value, flag)."""
    empty = boxes.active & (jnp.sum(boxes.placed + boxes.reserved, axis=1) == 0)
    x = box_x(boxes.index, travel, params)
    empty = empty & (x <= params.box_checkout_x)
    new_x = box_x(boxes.next_index, travel, params)
    new_in = (new_x >= params.box_infeed_x) & (new_x <= params.box_checkout_x)
    best = jnp.maximum(jnp.max(jnp.where(empty, x, -jnp.inf)), jnp.where(new_in, new_x, -jnp.inf))
    span = params.box_checkout_x - params.box_infeed_x
    return _present(_norm(params.box_checkout_x - best, 0.0, span), jnp.isfinite(best))


def _product_features(pool, tick, params: EnvParams):
    """Distances to checkout of the two most downstream unassigned products."""
    x = product_x(pool.det, tick, params)
    live = pool.active & (x < params.product_checkout_x)
    x = jnp.where(live, x, -jnp.inf)
    i = jnp.argmax(x)
    first = x[i]
    second = jnp.max(jnp.where(jnp.arange(x.shape[0]) == i, -jnp.inf, x))
    out = []
    for best in (first, second):
        d = _norm(params.product_checkout_x - best, 0.0, params.product_checkout_x)
        out.append(_present(d, jnp.isfinite(best)))
    return out


def frame(speeds, inflow_counts, pool, boxes, table, offset, tick, params: EnvParams, balance=0.0):
    """One observation frame, float32 [cfg.n_features] (10 on the reference).

    Order: current and previous speed, one inflow feature per lane (lane 0 first),
    the empty box's and the two products' distances, their three flags, then with
    ``cfg.obs_imbalance`` the slot balance over a box's slots.

    Args:
        speeds: float32 [2, 2] (matched, plain) x (current, previous) speed.
        inflow_counts: int32 [n_lanes] products per lane over the inflow window, at
            the counter or the vision (``cfg.inflow_source``).
        pool, boxes: products and boxes at the control instant.
        table: committed travel table; ``offset`` its index for the instant.
        tick: int32 [] tick of the control instant.
        params: machine parameters.
        balance: float32 [] the slot balance at k, products (read with
            ``cfg.obs_imbalance`` alone).
    """
    ahead = jnp.where(params.obs_matching, params.gamma_s + params.delta_s, 0.0)
    ahead_ticks = jnp.round(ahead / params.cfg.dt).astype(jnp.int32)
    travel = travel_at(table, offset + ahead_ticks)
    v = jnp.where(params.obs_matching, speeds[0], speeds[1])
    v = _norm(v, params.v_min, jnp.maximum(params.v_max, params.v_min + 1e-6))
    rate = inflow_counts.astype(jnp.float32) * (60.0 / params.cfg.inflow_window_s)
    rate = _norm(rate, 0.0, params.inflow_hi)
    box_v, box_f = _box_feature(boxes, travel, params)
    (p1, f1), (p2, f2) = _product_features(pool, tick + ahead_ticks, params)
    rates = [rate[lane] for lane in range(rate.shape[0])]
    extra = [balance / params.box_capacity_products] if params.cfg.obs_imbalance else []
    features = [v[0], v[1], *rates, box_v, p1, p2, box_f, f1, f2, *extra]
    return jnp.stack(features).astype(jnp.float32)


def push(history: jnp.ndarray, new_frame: jnp.ndarray) -> jnp.ndarray:
    """Append a frame to the history (float32 [H, F], oldest first)."""
    return jnp.concatenate([history[1:], new_frame[None]], axis=0)
