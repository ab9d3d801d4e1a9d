"""Unassigned products on the product belt: a fixed-capacity pool with a mask.

Products enter in detection order at the pool's head (a ring); they leave when a
robot is booked for them or when they pass product checkout unassigned (lost).
A product stays in the machine at most ~13 s, far less than the ring's turnover,
so the head slot is free unless the capacity is too small: that is counted as an
overflow, and the product is counted lost rather than silently dropped.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from packline.gates import GATE_MAX_BATCH, when_any
from packline.metrics import by_tag
from packline.timing import Ticks


@struct.dataclass
class ProductPool:
    """Products detected and not (yet) assigned to a robot."""

    active: jnp.ndarray  # bool [P] slot holds a product
    det: jnp.ndarray  # int32 [P] detection tick
    lane: jnp.ndarray  # int32 [P] lane 0/1
    warm: jnp.ndarray  # bool [P] detected during the warm-up (left out of metrics)
    last_try: jnp.ndarray  # int32 [P] last tick a plan was attempted (-2**30: never)
    head: jnp.ndarray  # int32 [] products inserted so far (next slot: head mod P)


NEVER = -(2**30)


def init(capacity: int) -> ProductPool:
    z = jnp.zeros((capacity,), jnp.int32)
    return ProductPool(
        active=jnp.zeros((capacity,), bool),
        det=z,
        lane=z,
        warm=jnp.zeros((capacity,), bool),
        last_try=jnp.full((capacity,), NEVER, jnp.int32),
        head=jnp.int32(0),
    )


def insert(pool: ProductPool, put, det, lane, warm):
    """Insert up to N products in one pass (in order, at the ring's head).

    Args:
        pool: the pool.
        put: bool [N] which items enter (arrivals, cancelled bookings).
        det, lane: int32 [N] detection ticks and lanes; warm: bool [N] tags.

    Returns:
        (pool, overflow): overflow is int32 [2] by tag, items that found their ring
        slot still occupied (counted lost by the caller, never silently dropped).
        Skipped (:func:`packline.gates.when_any`) when no item enters.
    """

    def idle(pool, *_):
        return pool, jnp.zeros((2,), jnp.int32)

    args = (pool, put, det, lane, warm)
    return when_any(jnp.any(put), _insert, idle, *args, max_batch=GATE_MAX_BATCH)


def _insert(pool: ProductPool, put, det, lane, warm):
    """:func:`insert`, run whether or not an item enters."""
    cap = pool.active.shape[0]
    order = jnp.cumsum(put.astype(jnp.int32)) - 1
    slot = jnp.mod(pool.head + order, cap)
    taken = put & pool.active[slot]
    idx = jnp.where(put & ~taken, slot, cap)  # out of range: dropped (slots are distinct)

    slots = jnp.arange(cap)

    def write(field, values):  # a select per item (distinct slots), not a scatter: a loop
        # that holds a scatter is never compiled as one kernel (packline.xla_options)
        values = jnp.broadcast_to(jnp.asarray(values, field.dtype), idx.shape)
        for j in range(idx.shape[0]):
            field = jnp.where(slots == idx[j], values[j], field)
        return field

    pool = pool.replace(
        active=write(pool.active, True),
        det=write(pool.det, det),
        lane=write(pool.lane, lane),
        warm=write(pool.warm, warm),
        last_try=write(pool.last_try, NEVER),
        head=pool.head + jnp.sum(put).astype(jnp.int32),
    )
    lost = put & taken
    return pool, by_tag(lost, warm)


def checkout(pool: ProductPool, tick, tk: Ticks):
    """Remove unassigned products that reached product checkout.

    Returns:
        (pool, lost): lost is int32 [2] counts by tag (index 0: t >= 0, 1: warm-up).
    """
    gone = pool.active & (tick >= pool.det + tk.checkout)
    return pool.replace(active=pool.active & ~gone), by_tag(gone, pool.warm)


def count(pool: ProductPool) -> jnp.ndarray:
    """Products in the pool by tag, int32 [2]."""
    return by_tag(pool.active, pool.warm)
