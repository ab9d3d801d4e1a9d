"""Hand-built robot states: a hold that runs into the next booked cycle."""

import jax.numpy as jnp
import pytest

from packline import boxes as bx
from packline import env
from packline import robots as rbt
from packline import scenarios as sc
from packline.config import EnvConfig
from packline.timing import ticks


def _holding_robot(deadline: int):
    """Robot R1 holds a re-planned product for box 5 and has box 7 booked next.

    The booked cycle picks at tick 50 and places at tick 63; boxes 5 and 7 each
    carry one bottom-layer reservation.
    """
    rb = rbt.init(4)
    r1 = jnp.arange(4) == 0
    rb = rbt.book(rb, r1, 50, 63, 7, False, 0, 0, 10)
    rb = rb.replace(
        hand=r1,
        hand_box=jnp.where(r1, 5, rb.hand_box),
        hand_place=jnp.where(r1, 58, rb.hand_place),
        hand_deadline=jnp.where(r1, deadline, rb.hand_deadline),
    )
    boxes = bx.init(8)
    boxes = boxes.replace(
        index=jnp.arange(8),
        active=jnp.arange(8) >= 4,
        reserved=boxes.reserved.at[5, 0].set(1).at[7, 0].set(1),
    )
    return rb, boxes


@pytest.mark.parametrize("deadline, kept, freed", [(70, 7, 5), (60, 5, 7)])
def test_hold_into_next_cycle(deadline, kept, freed):
    """The held product takes the cancelled cycle's slot when its hold covers it."""
    cfg = EnvConfig()
    params = env.make_params(cfg, sc.steady_scenario(127.5, 0.03, cfg))
    rb, boxes = _holding_robot(deadline)
    rb, boxes, (bounced, det, lane, warm) = rbt.picks(rb, boxes, 50, params, ticks(params))
    assert bool(bounced[0]) and not bool(bounced[1:].any())
    assert int(boxes.reserved[kept, 0]) == 1 and int(boxes.reserved[freed, 0]) == 0
    assert int(rb.hand_box[0]) == kept
    assert int(rb.hand_place[0]) == (63 if kept == 7 else 58)
    assert bool(rb.hand[0])
    assert int(rb.q_head[0]) == 1
