"""The infeed: the belt from the infeed counter to the vision, a FIFO per lane.

A product passes the counter ``counter_lead_s`` (8 s, ``lead`` ticks) before the
vision detects it (machine.md). The infeed holds, per lane, the detection ticks of
the products that passed the counter and are not detected yet, in a ring of
``cfg.infeed_capacity`` slots: pushed at the counter (at most one per lane a tick),
popped at their detection tick, oldest first (the belt's transit is fixed, so the
order never changes).

The ring cannot hold more than its capacity. ``config.validate`` refuses, on the
host, parameters whose inflow can put more products of one lane on the infeed; a
push into a full ring (parameters built past that check, ``params.replace``) is
never a silent overwrite: the pushed product is dropped, counted in ``dropped``
(by tag), and never detected. The ring's own account is exact at every tick:
pushed = popped + on the infeed, and counted = pushed + dropped.

Tags follow :mod:`packline.metrics`: index 0 for a product detected at t >= 0 (a
tick >= 0), 1 for one of the warm-up.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from packline.batching import batched_like
from packline.metrics import by_tag


@struct.dataclass
class Infeed:
    """Products between the infeed counter and the vision, per lane (frozen)."""

    det: jnp.ndarray  # int32 [n_lanes, Q] detection ticks, a ring per lane (slot: pushed mod Q)
    pushed: jnp.ndarray  # int32 [n_lanes] products stored so far per lane (tail: pushed mod Q)
    popped: jnp.ndarray  # int32 [n_lanes] products detected so far per lane (head: popped mod Q)
    dropped: jnp.ndarray  # int32 [2] by tag: counted but dropped, the ring being full


def init(capacity: int, n_lanes: int) -> Infeed:
    """An empty infeed of ``capacity`` slots for each of ``n_lanes`` lanes."""
    zl = jnp.zeros((n_lanes,), jnp.int32)
    z2 = jnp.zeros((2,), jnp.int32)  # by tag
    return Infeed(det=jnp.zeros((n_lanes, capacity), jnp.int32), pushed=zl, popped=zl, dropped=z2)


def size(q: Infeed) -> jnp.ndarray:
    """Products on the infeed per lane, int32 [n_lanes]."""
    return q.pushed - q.popped


def push(q: Infeed, put, det) -> tuple[Infeed, jnp.ndarray]:
    """Products passing the counter enter the infeed, one per lane at most.

    Args:
        q: the infeed.
        put: bool [n_lanes] a product of each lane passes the counter now.
        det: int32 [] (or [n_lanes]) its detection tick, counter tick + lead.

    Returns:
        (q, dropped): the infeed with the products stored at each lane's tail, and
        bool [n_lanes] products dropped because their lane's ring was full (counted in
        ``q.dropped``, never stored, never detected).
    """
    cap = q.det.shape[1]
    full = size(q) >= cap
    store = put & ~full
    dropped = put & full
    slot = jnp.where(store, jnp.mod(q.pushed, cap), cap)  # out of range: no write
    det = jnp.broadcast_to(jnp.asarray(det, jnp.int32), put.shape)
    # each lane's ring slot by a select, not a scatter (as products.insert; packline.xla_options)
    ring = jnp.where(jnp.arange(cap)[None, :] == slot[:, None], det[:, None], q.det)
    new = q.replace(
        det=ring,
        pushed=q.pushed + store,
        dropped=q.dropped + by_tag(dropped, det < 0),
    )
    return new, dropped


def head(q: Infeed) -> jnp.ndarray:
    """Detection tick of the oldest product of each lane, int32 [n_lanes] (stale if empty)."""
    cap = q.det.shape[1]
    return jnp.take_along_axis(q.det, jnp.mod(q.popped, cap)[:, None], axis=1)[:, 0]


def pop_due(q: Infeed, tick) -> tuple[Infeed, jnp.ndarray]:
    """Products whose detection tick has come leave the infeed, one per lane at most.

    Args:
        q: the infeed.
        tick: int32 [] the current tick.

    Returns:
        (q, arrive): the infeed without them, and bool [n_lanes] products the
        vision detects now.
    """
    arrive = (size(q) > 0) & (head(q) <= tick)
    return q.replace(popped=q.popped + arrive), arrive


def fill(q: Infeed, src, emit, first_tick, lead):
    """The warm-up fill: the products the vision detects in the first ``lead`` ticks.

    Runs the source over generator ticks ``first_tick .. first_tick + lead - 1`` and
    pushes what it emits, each product with its detection tick: the infeed as it is
    on a running line at ``first_tick`` (those products passed the counter in the
    ``lead`` ticks before it).

    Args:
        q: an empty infeed.
        src: the source's state (any pytree).
        emit: ``emit(src, g) -> (src, bool [n_lanes])``, the products detected at
            generator tick ``g`` (int32 []).
        first_tick: int32 [] the warm-up's first tick.
        lead: int32 [] the counter's lead over the vision, ticks.

    Returns:
        (q, src, counted): the filled infeed, the advanced source and int32 [2]
        products counted, by tag.
    """

    def body(i, carry):
        qq, s, n = carry
        g = first_tick + i
        s, put = emit(s, g)
        qq, _ = push(qq, put, g)
        return qq, s, n + by_tag(put, jnp.full(put.shape, g < 0))

    start = batched_like((q, src, jnp.zeros((2,), jnp.int32)), src)  # batching.batched_like
    return jax.lax.fori_loop(0, lead, body, start)


def live(q: Infeed) -> jnp.ndarray:
    """Which ring slots hold a product on the infeed, bool [n_lanes, Q]."""
    cap = q.det.shape[1]
    rank = jnp.mod(jnp.arange(cap)[None, :] - q.popped[:, None], cap)
    return rank < size(q)[:, None]


def on_infeed(q: Infeed) -> jnp.ndarray:
    """Products on the infeed by tag, int32 [2] (0: detected at t >= 0, 1: warm-up)."""
    return by_tag(live(q), q.det < 0)


def window_counts(q: Infeed, first_tick, lead, ticks_per_step: int, steps: int):
    """The counter's passes per control step before ``first_tick``, int32 [W, n_lanes].

    A product on the infeed at ``first_tick`` passed the counter at its detection
    tick - ``lead``. Counted into the ``steps`` control steps before ``first_tick``
    (a multiple of ``ticks_per_step``), oldest first, what the counter's window
    holds at the start of a run whose infeed starts full (machine.md, "Start of a
    run"); passes before that window are left out.

    Args:
        q: the infeed at ``first_tick``.
        first_tick: int32 [] the tick the run starts at.
        lead: int32 [] the counter's lead, ticks.
        ticks_per_step: ticks in one control step.
        steps: W, the control steps of the window.

    Returns:
        int32 [W, n_lanes]: row ``W - 1`` is the step just before ``first_tick``.
    """
    passed = q.det - lead - first_tick  # int32 [n_lanes, Q], < 0 for every live product
    row = jnp.floor_divide(passed, ticks_per_step) + steps
    inside = live(q) & (row >= 0) & (row < steps)
    hit = inside[None] & (row[None] == jnp.arange(steps)[:, None, None])  # [W, n_lanes, Q]
    return jnp.sum(hit, axis=2).astype(jnp.int32)
