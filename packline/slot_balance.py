"""The box slots' balance: free slots in the robots' reach against the products known.

What :func:`packline.engineered.feedback` (``counterff:fb``) feeds back on, and what
the observation's opt-in imbalance feature (``EnvConfig.obs_imbalance``) reads: both
from the line as the machine knows it at the control instant k (boxes, travel, the
counter's passes, the infeed and the detected products; never the trace ahead).
"""

from __future__ import annotations

import jax.numpy as jnp

from packline import infeed as ifd
from packline import products as pr
from packline.belts import box_x
from packline.boxes import Boxes, box_pattern
from packline.config import EnvParams


def _place_window_end(boxes: Boxes, params: EnvParams) -> jnp.ndarray:
    """Where each box layer's robot's place window ends, m (float32 [B, L])."""
    pattern = box_pattern(boxes, params)
    layers = jnp.arange(boxes.placed.shape[1])
    serves = (params.robot_pattern[None, None, :] == pattern[:, None, None]) & (
        params.robot_layer[None, None, :] == layers[None, :, None]
    )  # [B, L, R]
    centre = jnp.max(jnp.where(serves, params.robot_x, -jnp.inf), axis=2)
    return centre + params.place_half


def usable_free_slots(boxes: Boxes, travel, params: EnvParams) -> jnp.ndarray:
    """Free slots of boxes on the belt that a robot can still fill (float32 []).

    A layer's slots neither placed nor reserved, of a box not yet past the end of
    the place window of the robot serving its pattern and that layer.

    Args:
        boxes: the box belt at k.
        travel: float32 [] the box belt's travel at k, m.
        params: machine parameters.
    """
    free = jnp.maximum(params.slots_per_layer - boxes.placed - boxes.reserved, 0)  # [B, L]
    x = box_x(boxes.index, travel, params)[:, None]
    reach = boxes.active[:, None] & (x <= _place_window_end(boxes, params))
    return jnp.sum(jnp.where(reach, free, 0)).astype(jnp.float32)


def known_products(infeed: ifd.Infeed, products: pr.ProductPool) -> jnp.ndarray:
    """Products counted that hold no slot yet: on the infeed, or detected and
    unassigned (float32 [])."""
    return (jnp.sum(ifd.size(infeed)) + jnp.sum(pr.count(products))).astype(jnp.float32)


def known_span_s(params: EnvParams) -> jnp.ndarray:
    """How long a product is known and holds no slot on a line running well, s: its
    transit from the counter to the vision and on to the planning point."""
    return params.counter_lead_s + params.plan_x / params.v_product


def imbalance(boxes, travel, counts, infeed, products, params: EnvParams) -> jnp.ndarray:
    """Usable free slots against the products known for them (float32 [], products).

    ``F - (D - r T)``: the free slots a robot can still fill (``F``,
    :func:`usable_free_slots`) less the known products without a slot (``D``,
    :func:`known_products`) beyond what a steady flow at the counted rate ``r``
    holds over their span ``T`` (:func:`known_span_s`). Positive: more room in
    reach than the products coming need (slots at risk of leaving empty: slow
    down); negative: products at risk of finding no slot. ``F`` is set by where
    the robots stand, not by the rate, so on a steady line the imbalance settles
    near a constant at any rate (about 54 on the reference).

    Args:
        boxes: the box belt at k; ``travel`` float32 [] its travel, m.
        counts: int32 [W, n_lanes] the counter's passes per control step, newest last.
        infeed: the infeed (counted, not yet detected products) at k.
        products: the detected products at k.
        params: machine parameters.
    """
    dk, n = params.cfg.control_s, params.cfg.inflow_steps
    rate = jnp.sum(counts[-n:]).astype(jnp.float32) / (n * dk)
    excess = known_products(infeed, products) - rate * known_span_s(params)
    return usable_free_slots(boxes, travel, params) - excess
