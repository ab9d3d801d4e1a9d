"""The machine's default scheduler (its own control system).

A product is planned when it reaches the planning point, and retried every tick
while unassigned. For robots R1..R4 in order: the earliest pick instant at which
the robot is free and the product is in its pick window; the place instant is the
end of that cycle; the box is the most downstream box of the robot's pattern with a
free slot in its layer that, moved by the committed travel, lies in the robot's
place window at that instant (see :func:`packline.boxes.candidates`). The first
robot with both gets the product.

Each tick makes ``cfg.plan_attempts`` attempts, sequentially; each takes the
eligible product tried longest ago (new products first, then the oldest), so a
queue of waiting products is retried round-robin.

The attempts are unrolled: one copy of :func:`attempt` each, which runs fastest
wherever a line runs alone (one line, or lines one at a time). Set
``PACKLINE_PLAN_LOOP=1`` (read when a tick is traced) to make them one rolled
``fori_loop`` instead: the same bits, a tick compiled in about 70 % of the time
(one copy instead of three), and one line run 20-60 % slower; vmapped lines run
the same. The test suite compiles hundreds of ticks and uses it
(``tests/compile_flags.py``); the golden replays run without it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from packline import boxes as bx
from packline import products as pr
from packline import rng
from packline import robots as rbt
from packline.belts import travel_at
from packline.config import EnvParams
from packline.gates import GATE_MAX_BATCH, when_any
from packline.timing import Ticks

_STREAM_JITTER = 100
LOOP_VARIABLE = "PACKLINE_PLAN_LOOP"


def attempts_as_loop(environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``PACKLINE_PLAN_LOOP`` in ``environ`` (``os.environ``) asks for the
    planning attempts as one rolled loop ("1", "true", "on" or "yes")."""
    environ = os.environ if environ is None else environ
    return environ.get(LOOP_VARIABLE, "").lower() in ("1", "true", "on", "yes")


def cycle_ticks(rb: rbt.Robots, r, seed, params: EnvParams, tk: Ticks) -> jnp.ndarray:
    """Executed cycle length, int32 [], of the next booking of robot ``r`` (int32 []).

    Only the booking robot's draw is made: one Box-Muller draw per attempt, not four.
    """
    z = rng.normal(seed, _STREAM_JITTER + r, rb.cycles[r])
    jittered = jnp.round(tk.cycle.astype(jnp.float32) * (1.0 + params.cycle_cv * z))
    jittered = jnp.maximum(jittered.astype(jnp.int32), tk.cycle_min)
    return jnp.where(params.cycle_cv > 0, jittered, tk.cycle)


def _eligible(pool: pr.ProductPool, tick, tk: Ticks) -> jnp.ndarray:
    """Unassigned products past the planning point, bool [P]."""
    return pool.active & (tick >= pool.det + tk.plan)


def _select(pool: pr.ProductPool, tick, tk: Ticks):
    """The product to plan next: its slot (int32 []) and whether there is one."""
    eligible = _eligible(pool, tick, tk)
    since = jnp.clip(tick - pool.last_try, 0, 4095)
    age = jnp.clip(tick - pool.det, 0, 4095)
    key = jnp.where(eligible, since * 4096 + age, -1)
    # argmax (the first slot of the largest key) as two plain reductions, which XLA's
    # CPU backend runs far faster than its (value, index) reduction.
    first = jnp.min(jnp.where(key == jnp.max(key), jnp.arange(key.shape[0]), key.shape[0]))
    return first, jnp.any(eligible)


def attempt(pool, rb, boxes, table, offset, tick, seed, params: EnvParams, tk: Ticks):
    """One planning attempt.

    Args:
        pool: unassigned products.
        rb: robots.
        boxes: box ring.
        table: float32 [S*T+1] committed travel from the current control instant.
        offset: int32 [] ticks from that instant to ``tick``.
        tick: int32 [] current tick.
        seed: uint32 [] episode seed (cycle jitter).
        params, tk: machine parameters and their ticks.

    Returns:
        (pool, robots, boxes).
    """
    i, any_p = _select(pool, tick, tk)
    det, lane, warm = pool.det[i], pool.lane[i], pool.warm[i]
    room = (rb.q_tail - rb.q_head) < rb.q_pick.shape[1]
    pick = jnp.maximum(jnp.maximum(det + tk.enter, rb.free + tk.pick), tick + tk.pick)
    can_pick = (pick <= det + tk.exit) & room
    place = pick + tk.place
    lo, hi = rbt.window(params)
    ok_box, onehot = bx.candidates(
        boxes,
        travel_at(table, offset + (place - tick)),
        params.robot_pattern,
        params.robot_layer,
        lo,
        hi,
        place,
        params,
    )
    valid = can_pick & ok_box & any_p
    found = jnp.any(valid)
    r = jnp.argmax(valid)
    start = pick[r] - tk.pick
    end = start + cycle_ticks(rb, r, seed, params, tk)
    box_sel = onehot[r] & found
    box = jnp.sum(jnp.where(box_sel, boxes.index, 0))
    rb = rbt.book(rb, r, found, pick[r], end, box, warm, det, lane, tick)
    boxes = bx.reserve(boxes, box_sel, params.robot_layer[r], end)
    pool = pool.replace(  # one slot written in place
        active=pool.active.at[i].set(pool.active[i] & ~found),
        last_try=pool.last_try.at[i].set(jnp.where(any_p, tick, pool.last_try[i])),
    )
    return pool, rb, boxes


def _unchanged(pool, rb, boxes, *_):
    """What a skipped planning attempt (or tick of attempts) leaves: the same pool,
    robots and boxes."""
    return pool, rb, boxes


def plan(pool, rb, boxes, table, offset, tick, seed, params: EnvParams, tk: Ticks):
    """All planning attempts of one tick (``cfg.plan_attempts``, sequential).

    Skipped (:func:`packline.gates.when_any`) while the pool has no eligible product:
    every attempt then changes nothing (no booking, no reservation, no ``last_try``).
    """

    eligible = jnp.any(_eligible(pool, tick, tk))
    return when_any(
        eligible,
        _plan,
        _unchanged,
        pool,
        rb,
        boxes,
        table,
        offset,
        tick,
        seed,
        params,
        tk,
        max_batch=GATE_MAX_BATCH,
    )


def _plan(pool, rb, boxes, table, offset, tick, seed, params: EnvParams, tk: Ticks):
    """:func:`plan`'s attempts, run whether or not a product is eligible.

    An attempt is skipped when it would change nothing:

    * no product is eligible any more (the earlier attempts booked them all);
    * or every eligible product was already tried this tick and no attempt of this
      tick booked, so robots and boxes are as they were at each of those tries and
      the product it would take fails as it did (its ``last_try`` is already this
      tick).
    """

    def useful_attempt(_, carry):
        pool, rb, boxes, booked = carry
        eligible = _eligible(pool, tick, tk)
        untried = jnp.any(eligible & (pool.last_try != tick))
        run = untried | (booked & jnp.any(eligible))
        tail = jnp.sum(rb.q_tail)
        args = (pool, rb, boxes, table, offset, tick, seed, params, tk)
        pool, rb, boxes = when_any(run, attempt, _unchanged, *args, max_batch=GATE_MAX_BATCH)
        return pool, rb, boxes, booked | (jnp.sum(rb.q_tail) != tail)

    carry = (pool, rb, boxes, jnp.bool_(False))
    if attempts_as_loop():
        carry = jax.lax.fori_loop(0, params.cfg.plan_attempts, useful_attempt, carry)
    else:
        for i in range(params.cfg.plan_attempts):
            carry = useful_attempt(i, carry)
    return carry[:3]
