"""Boxes on the box belt: infeed at a fixed pitch of travel, FIFO checkout.

Box number n enters at the box infeed when the belt's cumulative travel reaches
n x pitch, and sits in ring slot n mod B. Its position is a function of the travel
(:func:`packline.belts.box_x`). Boxes leave at box checkout in order, whatever
their fill: L x S products (12 on the reference) is a full box, 0 a lost empty box,
anything between a lost partly filled box. A box's layer l + 1 is started only when
layer l is placed or reserved with earlier place instants.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from packline.belts import box_x
from packline.config import EnvParams
from packline.metrics import by_tag

FAR = 2**30


@struct.dataclass
class Boxes:
    """The box ring."""

    index: jnp.ndarray  # int32 [B] box number in each slot
    active: jnp.ndarray  # bool [B] slot holds a box in the machine
    warm: jnp.ndarray  # bool [B] entered during the warm-up
    placed: jnp.ndarray  # int32 [B, L] products placed per layer (0 bottom .. L - 1 top)
    reserved: jnp.ndarray  # int32 [B, L] slots reserved by plans per layer
    # int32 [B * (L - 1)] latest planned/made place tick of each layer below the top,
    # box-major (box b's layer l at b * (L - 1) + l; [B] on a two-layer machine)
    bottom_last: jnp.ndarray
    next_index: jnp.ndarray  # int32 [] number of the next box to enter
    tail: jnp.ndarray  # int32 [] number of the oldest box in the machine


def init(capacity: int, layers: int) -> Boxes:
    """An empty ring of ``capacity`` box slots, boxes of ``layers`` layers."""
    return Boxes(
        index=jnp.full((capacity,), -1, jnp.int32),
        active=jnp.zeros((capacity,), bool),
        warm=jnp.zeros((capacity,), bool),
        placed=jnp.zeros((capacity, layers), jnp.int32),
        reserved=jnp.zeros((capacity, layers), jnp.int32),
        bottom_last=jnp.zeros((capacity * (layers - 1),), jnp.int32),
        next_index=jnp.int32(0),
        tail=jnp.int32(0),
    )


def layer_col(arr: jnp.ndarray, layer) -> jnp.ndarray:
    """Column ``layer`` (traced int, broadcast against ``arr[..., 0]``) of a [..., L] array."""
    if arr.shape[-1] == 2:  # the two-layer select, as it always was
        return jnp.where(layer == 0, arr[..., 0], arr[..., 1])
    hit = jnp.arange(arr.shape[-1]) == jnp.asarray(layer)[..., None]
    return jnp.sum(jnp.where(hit, arr, 0), axis=-1).astype(arr.dtype)


def lower_last(boxes: Boxes) -> jnp.ndarray:
    """Latest place tick of each layer below the top, int32 [B, L - 1]."""
    cap, layers = boxes.placed.shape
    return boxes.bottom_last.reshape(cap, layers - 1)


def checkout_and_infeed(boxes: Boxes, travel, tick, params: EnvParams):
    """Let the oldest box out if it passed checkout; take in a new box if due.

    Args:
        boxes: the ring.
        travel: float32 [] belt travel at this tick.
        tick: int32 [] current tick.
        params: machine parameters.

    Returns:
        (boxes, out, overflow): out is int32 [3, 2] boxes leaving (full, empty,
        partial) x tag (0: t >= 0, 1: warm-up); overflow is bool [] (a box entered a
        slot still in use).
    """
    cap = boxes.active.shape[0]
    idx = jnp.arange(cap)
    tail_slot = idx == jnp.mod(boxes.tail, cap)
    tail_on = jnp.any(tail_slot & boxes.active)
    leaves = tail_on & (box_x(boxes.tail, travel, params) > params.box_checkout_x)
    fill = jnp.sum(jnp.where(tail_slot[:, None], boxes.placed, 0))
    warm = jnp.any(tail_slot & boxes.warm)
    full = fill >= boxes.placed.shape[1] * params.slots_per_layer
    kind = jnp.stack([full, fill == 0, (fill > 0) & ~full]) & leaves
    out = jnp.stack([kind & ~warm, kind & warm], axis=1).astype(jnp.int32)
    active = boxes.active & ~(tail_slot & leaves)
    enters = travel >= boxes.next_index.astype(jnp.float32) * params.box_pitch
    new_slot = (idx == jnp.mod(boxes.next_index, cap)) & enters
    overflow = jnp.any(new_slot & active)
    boxes = boxes.replace(
        index=jnp.where(new_slot, boxes.next_index, boxes.index),
        active=active | new_slot,
        warm=jnp.where(new_slot, tick < 0, boxes.warm),
        placed=jnp.where(new_slot[:, None], 0, boxes.placed),
        reserved=jnp.where(new_slot[:, None], 0, boxes.reserved),
        bottom_last=jnp.where(
            jnp.repeat(new_slot, boxes.placed.shape[1] - 1), -FAR, boxes.bottom_last
        ),
        next_index=boxes.next_index + enters.astype(jnp.int32),
        tail=boxes.tail + leaves.astype(jnp.int32),
    )
    return boxes, out, overflow


def candidates(boxes: Boxes, travel, pattern, layer, lo, hi, instant, params: EnvParams):
    """The box a robot would place into at ``instant``, by the scheduler's rule.

    The most downstream box of the robot's pattern with a free slot in its layer
    that lies in its place window; for a layer above the bottom, that box's layer
    below must be placed or reserved with earlier place instants (else no box: the
    robot does not start a newer box's layer while an older one in reach is open).

    Args:
        boxes: the ring.
        travel: float32 [N] belt travel at each candidate instant.
        pattern, layer: int32 [N] robot's box pattern and layer.
        lo, hi: float32 [N] robot's place window.
        instant: int32 [N] place instants.
        params: machine parameters.

    Returns:
        (ok, onehot): bool [N] a box was found; bool [N, B] the chosen slot.
    """
    x = box_x(boxes.index[None, :], travel[:, None], params)
    free = layer_col(boxes.placed + boxes.reserved, layer[:, None]) < params.slots_per_layer
    cand = boxes.active[None, :] & (box_pattern(boxes, params)[None, :] == pattern[:, None]) & free
    cand = cand & (x >= lo[:, None]) & (x <= hi[:, None])
    first = jnp.min(jnp.where(cand, boxes.index[None, :], FAR), axis=1)
    onehot = cand & (boxes.index[None, :] == first[:, None])
    if boxes.placed.shape[1] == 1:  # one layer: nothing below
        return jnp.any(onehot, axis=1), onehot
    below = jnp.maximum(layer - 1, 0)[:, None]  # [N, 1]
    filled = boxes.placed + boxes.reserved
    below_done = layer_col(filled[None], below) >= params.slots_per_layer  # [N, B]
    upper_ok = below_done & (layer_col(lower_last(boxes)[None], below) < instant[:, None])
    ok_upper = jnp.any(onehot & upper_ok, axis=1)
    ok = jnp.any(onehot, axis=1) & ((layer == 0) | ok_upper)
    return ok, onehot


def box_pattern(boxes: Boxes, params: EnvParams) -> jnp.ndarray:
    """Each slot's box pattern, int32 [B]: box n takes pattern n mod P."""
    return jnp.mod(boxes.index, params.cfg.n_patterns)


def reserve(boxes: Boxes, onehot, layer, instant) -> Boxes:
    """Reserve one slot of ``layer`` in the box ``onehot`` (bool [B]) for ``instant``."""
    cap, layers = boxes.placed.shape
    add = onehot[:, None] & (jnp.arange(layers)[None, :] == layer)
    lower = onehot[:, None] & (jnp.arange(layers - 1)[None, :] == layer)  # [B, L - 1]
    last = lower_last(boxes)
    last = jnp.where(lower, jnp.maximum(last, instant), last)
    return boxes.replace(
        reserved=boxes.reserved + add.astype(jnp.int32), bottom_last=last.reshape(-1)
    )


def release(boxes: Boxes, onehot, layer) -> Boxes:
    """Undo one reservation of ``layer`` in box ``onehot`` (bool [B])."""
    sub = onehot[:, None] & (jnp.arange(boxes.placed.shape[1])[None, :] == layer)
    return boxes.replace(reserved=boxes.reserved - sub.astype(jnp.int32))


def place(boxes: Boxes, onehot, layer) -> Boxes:
    """A reserved slot of ``layer`` in box ``onehot`` is filled."""
    move = (onehot[:, None] & (jnp.arange(boxes.placed.shape[1])[None, :] == layer)).astype(
        jnp.int32
    )
    return boxes.replace(reserved=boxes.reserved - move, placed=boxes.placed + move)


def count(boxes: Boxes) -> jnp.ndarray:
    """Boxes in the machine by tag, int32 [2]."""
    return by_tag(boxes.active, boxes.warm)
