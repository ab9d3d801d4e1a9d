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


def insert(pool: ProductPool, arrive: jnp.ndarray, tick):
    """Insert the products detected at ``tick`` (lane 0 first).

    Args:
        pool: the pool.
        arrive: bool [2] a product was detected in lane 0 / lane 1.
        tick: int32 [] current tick.

    Returns:
        (pool, overflow): overflow is bool [2], a product that found no free slot.
    """
    cap = pool.active.shape[0]
    idx = jnp.arange(cap)
    overflow = []
    for lane in range(2):
        slot = jnp.mod(pool.head, cap)
        hit = (idx == slot) & arrive[lane]
        free = ~jnp.any(hit & pool.active)
        put = hit & free
        pool = pool.replace(
            active=pool.active | put,
            det=jnp.where(put, tick, pool.det),
            lane=jnp.where(put, lane, pool.lane),
            warm=jnp.where(put, tick < 0, pool.warm),
            last_try=jnp.where(put, NEVER, pool.last_try),
            head=pool.head + arrive[lane].astype(jnp.int32),
        )
        overflow.append(arrive[lane] & ~free)
    return pool, jnp.stack(overflow)


def give_back(pool: ProductPool, back, det, lane, warm):
    """Return cancelled bookings to the pool as unassigned products.

    Args:
        back: bool [R] a booking of robot r was cancelled.
        det, lane: int32 [R] their detection ticks and lanes; warm: bool [R].

    Returns:
        (pool, overflow): overflow int32 [2] by tag (no free slot: counted lost).
    """
    cap = pool.active.shape[0]
    idx = jnp.arange(cap)
    over = jnp.zeros((2,), jnp.int32)
    for r in range(back.shape[0]):
        slot = idx == jnp.mod(pool.head, cap)
        free = ~jnp.any(slot & pool.active)
        put = slot & free & back[r]
        pool = pool.replace(
            active=pool.active | put,
            det=jnp.where(put, det[r], pool.det),
            lane=jnp.where(put, lane[r], pool.lane),
            warm=jnp.where(put, warm[r], pool.warm),
            last_try=jnp.where(put, NEVER, pool.last_try),
            head=pool.head + back[r].astype(jnp.int32),
        )
        tag = jnp.arange(2) == warm[r].astype(jnp.int32)
        over = over + (tag & back[r] & ~free).astype(jnp.int32)
    return pool, over


def checkout(pool: ProductPool, tick, tk: Ticks):
    """Remove unassigned products that reached product checkout.

    Returns:
        (pool, lost): lost is int32 [2] counts by tag (index 0: t >= 0, 1: warm-up).
    """
    gone = pool.active & (tick >= pool.det + tk.checkout)
    lost = jnp.stack([jnp.sum(gone & ~pool.warm), jnp.sum(gone & pool.warm)]).astype(jnp.int32)
    return pool.replace(active=pool.active & ~gone), lost


def count(pool: ProductPool) -> jnp.ndarray:
    """Products in the pool by tag, int32 [2]."""
    return jnp.stack([jnp.sum(pool.active & ~pool.warm), jnp.sum(pool.active & pool.warm)]).astype(
        jnp.int32
    )
