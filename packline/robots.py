"""The delta robots (four on the reference line): booked cycles, picks, places, holds and re-plans.

Each robot keeps a FIFO queue of booked cycles (pick instant, place instant, box),
filled by the scheduler in time order. At its pick instant a booked product moves to
the robot's hand (a robot holds at most one product). At the place instant the slot
is checked against the executed box position; a place outside the window (the belt
ran at another speed than planned) is *invalidated*: the robot re-plans to the next
free slot of its layer that it can reach while holding the product (at most
``hold_s``), else the product is *rejected* (lost). A hold that runs into the
robot's next booked cycle cancels that booking: its product goes back to the
scheduler unassigned (see :func:`picks`).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from packline import boxes as bx
from packline.belts import box_x, travel_at
from packline.config import EnvParams
from packline.gates import GATE_MAX_BATCH, when_any
from packline.metrics import by_tag
from packline.timing import Ticks

FAR = 2**30
PLACE_TOL = 1e-4  # m: float tolerance of the executed place-window check


@struct.dataclass
class Robots:
    """Robot bookings and hands."""

    free: jnp.ndarray  # int32 [R] tick at which the last booked cycle ends
    cycles: jnp.ndarray  # int32 [R] cycles booked so far (jitter counter)
    q_pick: jnp.ndarray  # int32 [R, Q] booked pick instants
    q_place: jnp.ndarray  # int32 [R, Q] booked place instants (cycle end)
    q_box: jnp.ndarray  # int32 [R, Q] booked box numbers
    q_warm: jnp.ndarray  # bool [R, Q] booked product came in the warm-up
    q_det: jnp.ndarray  # int32 [R, Q] booked product's detection tick
    q_lane: jnp.ndarray  # int32 [R, Q] booked product's lane
    q_made: jnp.ndarray  # int32 [R, Q] tick the booking was planned
    q_head: jnp.ndarray  # int32 [R] next booking to execute
    q_tail: jnp.ndarray  # int32 [R] bookings made
    hand: jnp.ndarray  # bool [R] holding a product
    hand_place: jnp.ndarray  # int32 [R] place instant of the held product
    hand_box: jnp.ndarray  # int32 [R] its box number
    hand_warm: jnp.ndarray  # bool [R]
    hand_deadline: jnp.ndarray  # int32 [R] last instant it may be held to
    hand_made: jnp.ndarray  # int32 [R] tick its current place was planned
    pending: jnp.ndarray  # bool [R] invalidated place waiting for its re-plan


def init(queue: int, n_robots: int) -> Robots:
    """``n_robots`` idle robots, each with room for ``queue`` booked cycles."""
    zq = jnp.zeros((n_robots, queue), jnp.int32)
    z = jnp.zeros((n_robots,), jnp.int32)
    f = jnp.zeros((n_robots,), bool)
    return Robots(
        free=jnp.full((n_robots,), -FAR, jnp.int32),
        cycles=z,
        q_pick=zq,
        q_place=zq,
        q_box=zq,
        q_warm=jnp.zeros((n_robots, queue), bool),
        q_det=zq,
        q_lane=zq,
        q_made=zq,
        q_head=z,
        q_tail=z,
        hand=f,
        hand_place=z,
        hand_box=z,
        hand_warm=f,
        hand_deadline=z,
        hand_made=z,
        pending=f,
    )


def window(params: EnvParams):
    """Place windows of the robots, float32 [R] each (lo, hi)."""
    return params.robot_x - params.place_half, params.robot_x + params.place_half


def book(rb: Robots, r, ok, pick, place, box, warm, det, lane, made) -> Robots:
    """Append a booked cycle to robot ``r`` (int32 []) if ``ok`` (bool []).

    The queue fields are written in place at the robot's tail slot (a scatter of
    one element; an update with ``ok`` False is dropped), not rewritten whole.
    """
    n, q = rb.q_pick.shape
    onehot = (jnp.arange(n) == r) & ok
    row = jnp.where(ok, r, n)  # out of range: dropped
    col = jnp.mod(rb.q_tail[jnp.minimum(r, n - 1)], q)

    def put(field, value):
        return field.at[row, col].set(value, mode="drop")

    return rb.replace(
        free=jnp.where(onehot, place, rb.free),
        cycles=rb.cycles + onehot.astype(jnp.int32),
        q_pick=put(rb.q_pick, pick),
        q_place=put(rb.q_place, place),
        q_box=put(rb.q_box, box),
        q_warm=put(rb.q_warm, warm),
        q_det=put(rb.q_det, det),
        q_lane=put(rb.q_lane, lane),
        q_made=put(rb.q_made, made),
        q_tail=rb.q_tail + onehot.astype(jnp.int32),
    )


def _head(rb: Robots, field):
    """Each robot's entry of ``field`` (int/bool [R, Q]) at its queue head, [R]."""
    q = field.shape[1]
    return jnp.take_along_axis(field, jnp.mod(rb.q_head, q)[:, None], axis=1)[:, 0]


def _pick_due(rb: Robots, tick) -> jnp.ndarray:
    """Robots with a booked pick at ``tick``, bool [R]."""
    return (rb.q_tail > rb.q_head) & (_head(rb, rb.q_pick) == tick)


def picks(rb: Robots, boxes: bx.Boxes, tick, params: EnvParams, tk: Ticks):
    """Booked picks due at ``tick`` move to the robots' hands.

    A robot still holding a product (a re-plan ran into its next cycle) skips the
    pick: that booking is cancelled, its slot released and its product handed back
    to the scheduler as unassigned. Skipped (:func:`packline.gates.when_any`) on
    ticks with no pick due.

    Returns:
        (robots, boxes, bounced): bounced has bool [R] and the products' detection
        ticks, lanes and tags (int32 [R], int32 [R], bool [R]).
    """

    def idle(rb, boxes, *_):
        none = jnp.zeros(rb.hand.shape, bool)
        return rb, boxes, (none, _head(rb, rb.q_det), _head(rb, rb.q_lane), _head(rb, rb.q_warm))

    due = jnp.any(_pick_due(rb, tick))
    return when_any(due, _picks, idle, rb, boxes, tick, params, tk, max_batch=GATE_MAX_BATCH)


def _picks(rb: Robots, boxes: bx.Boxes, tick, params: EnvParams, tk: Ticks):
    """:func:`picks`, run whether or not a pick is due."""
    due = _pick_due(rb, tick)
    bounce = due & rb.hand
    take = due & ~rb.hand
    box = _head(rb, rb.q_box)
    hit = bounce[:, None] & boxes.active[None, :] & (boxes.index[None, :] == box[:, None])
    layers = params.robot_layer[:, None] == jnp.arange(boxes.placed.shape[1])[None, :]
    sub = jnp.sum(hit[:, :, None] & layers[:, None, :], axis=0).astype(jnp.int32)
    boxes = boxes.replace(reserved=boxes.reserved - sub)
    warm = _head(rb, rb.q_warm)
    place = _head(rb, rb.q_place)
    rb2 = rb.replace(
        hand=rb.hand | take,
        hand_place=jnp.where(take, place, rb.hand_place),
        hand_box=jnp.where(take, box, rb.hand_box),
        hand_warm=jnp.where(take, warm, rb.hand_warm),
        hand_deadline=jnp.where(take, place + tk.hold, rb.hand_deadline),
        hand_made=jnp.where(take, _head(rb, rb.q_made), rb.hand_made),
        q_head=rb.q_head + due.astype(jnp.int32),
    )
    return rb2, boxes, (bounce, _head(rb, rb.q_det), _head(rb, rb.q_lane), warm)


def places(rb: Robots, boxes: bx.Boxes, travel, tick, params: EnvParams, tk: Ticks):
    """Execute the places due at ``tick``, robots in order (bottoms first).

    Skipped (:func:`packline.gates.when_any`) on ticks with no place due.

    Returns:
        (robots, boxes, packed, invalidated, committed): int32 [2] counts by tag;
        ``committed`` counts invalidated places that were planned for an instant up
        to their creation + gamma + delta (the planned delay's guarantee: zero with
        jitter off).
    """

    def idle(rb, boxes, *_):
        zero = jnp.zeros((2,), jnp.int32)
        return rb, boxes, zero, zero, zero

    due = jnp.any(rb.hand & ~rb.pending & (rb.hand_place == tick))
    args = (rb, boxes, travel, tick, params, tk)
    return when_any(due, _places, idle, *args, max_batch=GATE_MAX_BATCH)


def _places(rb: Robots, boxes: bx.Boxes, travel, tick, params: EnvParams, tk: Ticks):
    """:func:`places`, run whether or not a place is due."""
    horizon = tk.delay_steps * params.cfg.ticks_per_step
    lo, hi = window(params)
    packed = jnp.zeros((2,), jnp.int32)
    invalid = jnp.zeros((2,), jnp.int32)
    committed = jnp.zeros((2,), jnp.int32)
    hand, pending = rb.hand, rb.pending
    n = rb.hand.shape[0]
    for r in range(n):
        layer = params.robot_layer[r]
        due = rb.hand[r] & ~rb.pending[r] & (rb.hand_place[r] == tick)
        hit = boxes.active & (boxes.index == rb.hand_box[r])
        x = box_x(rb.hand_box[r], travel, params)
        inside = (x >= lo[r] - PLACE_TOL) & (x <= hi[r] + PLACE_TOL)
        below = bx.layer_col(boxes.placed, jnp.maximum(layer - 1, 0))  # the layer below's fill
        bottom_full = jnp.sum(jnp.where(hit, below, 0)) >= params.slots_per_layer
        ok = due & jnp.any(hit) & inside & ((layer == 0) | bottom_full)
        bad = due & ~ok
        boxes = bx.place(boxes, hit & ok, layer)
        boxes = bx.release(boxes, hit & bad, layer)
        warm = rb.hand_warm[r]
        packed = packed + by_tag(ok, warm)
        invalid = invalid + by_tag(bad, warm)
        in_horizon = rb.hand_place[r] <= rb.hand_made[r] + horizon
        committed = committed + by_tag(bad & in_horizon, warm)
        me = jnp.arange(n) == r
        hand = hand & ~(me & ok)
        pending = pending | (me & bad)
    return rb.replace(hand=hand, pending=pending), boxes, packed, invalid, committed


def replan(rb: Robots, boxes: bx.Boxes, table, offset, tick, params: EnvParams, tk: Ticks):
    """Re-plan the first robot with an invalidated place (one per tick).

    Skipped (:func:`packline.gates.when_any`) while no robot has one: that re-plan changes nothing.

    Returns:
        (robots, boxes, replanned, rejected): int32 [2] counts by tag.
    """

    def idle(rb, boxes, *_):
        zero = jnp.zeros((2,), jnp.int32)
        return rb, boxes, zero, zero

    return when_any(jnp.any(rb.pending), _replan, idle, rb, boxes, table, offset, tick, params, tk)


def _replan(rb: Robots, boxes: bx.Boxes, table, offset, tick, params: EnvParams, tk: Ticks):
    """:func:`replan`, run whether or not a robot has an invalidated place.

    Candidate instants are spread over the hold; the earliest one at which a box of
    the robot's pattern with a free slot in its layer is in reach wins.

    Returns:
        (robots, boxes, replanned, rejected): int32 [2] counts by tag.
    """
    n = params.cfg.replan_candidates
    any_p = jnp.any(rb.pending)
    r = jnp.argmax(rb.pending)
    onehot_r = (jnp.arange(rb.hand.shape[0]) == r) & any_p
    limit = rb.hand_deadline[r]
    step = jnp.maximum((tk.hold + n - 1) // n, 1)
    m = jnp.arange(1, n + 1, dtype=jnp.int32) * step
    instants = tick + m
    lo, hi = window(params)
    layer = jnp.full((n,), params.robot_layer[r])
    ok, onehot = bx.candidates(
        boxes,
        travel_at(table, offset + m),
        jnp.full((n,), params.robot_pattern[r]),
        layer,
        jnp.full((n,), lo[r]),
        jnp.full((n,), hi[r]),
        instants,
        params,
    )
    ok = ok & (instants <= limit) & any_p
    found = jnp.any(ok)
    first = jnp.argmax(ok)
    sel = onehot[first] & found
    when = instants[first]
    boxes = bx.reserve(boxes, sel, params.robot_layer[r], when)
    box = jnp.sum(jnp.where(sel, boxes.index, 0))
    fix = onehot_r & found
    drop = onehot_r & ~found
    warm = rb.hand_warm[r]
    rb = rb.replace(
        hand_place=jnp.where(fix, when, rb.hand_place),
        hand_box=jnp.where(fix, box, rb.hand_box),
        hand_made=jnp.where(fix, tick, rb.hand_made),
        free=jnp.where(fix, jnp.maximum(rb.free, when), rb.free),
        hand=rb.hand & ~drop,
        pending=rb.pending & ~onehot_r,
    )
    return (
        rb,
        boxes,
        by_tag(found & any_p, warm),
        by_tag(~found & any_p, warm),
    )


def count(rb: Robots) -> jnp.ndarray:
    """Products booked or held by robots, by tag (int32 [2])."""
    q = rb.q_pick.shape[1]
    age = jnp.mod(jnp.arange(q)[None, :] - jnp.mod(rb.q_head, q)[:, None], q)
    live = age < (rb.q_tail - rb.q_head)[:, None]
    return by_tag(rb.hand, rb.hand_warm) + by_tag(live, rb.q_warm)
