"""Robot bookings by hand: the tail slot of the chosen robot, the ring wrap, no-ops."""

import jax
import jax.numpy as jnp
import numpy as np

from packline import robots as rbt


def _book(rb, r, ok, v):
    return rbt.book(rb, jnp.int32(r), jnp.bool_(ok), v, v + 1, v + 2, True, v + 3, 1, v + 4)


def test_book_writes_the_robots_tail_slot_and_wraps():
    rb = rbt.init(4, 4)
    rb = rb.replace(q_tail=jnp.array([0, 0, 3, 0], jnp.int32), q_head=jnp.array([0, 0, 2, 0]))
    rb = _book(rb, 2, True, 100)  # slot 3
    rb = _book(rb, 2, True, 200)  # wraps to slot 0
    np.testing.assert_array_equal(rb.q_pick[2], [200, 0, 0, 100])
    np.testing.assert_array_equal(rb.q_place[2], [201, 0, 0, 101])
    np.testing.assert_array_equal(rb.q_box[2], [202, 0, 0, 102])
    np.testing.assert_array_equal(rb.q_det[2], [203, 0, 0, 103])
    np.testing.assert_array_equal(rb.q_made[2], [204, 0, 0, 104])
    np.testing.assert_array_equal(rb.q_warm[2], [True, False, False, True])
    np.testing.assert_array_equal(rb.q_lane[2], [1, 0, 0, 1])
    np.testing.assert_array_equal(rb.q_tail, [0, 0, 5, 0])
    np.testing.assert_array_equal(rb.free, [-rbt.FAR, -rbt.FAR, 201, -rbt.FAR])
    np.testing.assert_array_equal(rb.cycles, [0, 0, 2, 0])
    for other in (0, 1, 3):  # the other robots' queues are untouched
        np.testing.assert_array_equal(rb.q_pick[other], 0)
    # The head booking is read back at the head slot (2 after the init above: empty, 0).
    np.testing.assert_array_equal(rbt._head(rb, rb.q_pick), [0, 0, 0, 0])
    rb = rb.replace(q_head=jnp.array([0, 0, 3, 0]))
    np.testing.assert_array_equal(rbt._head(rb, rb.q_pick), [0, 0, 100, 0])


def test_book_without_a_robot_changes_nothing():
    rb = rbt.init(4, 4)
    after = _book(rb, 1, False, 100)
    for a, b in zip(jax.tree_util.tree_leaves(rb), jax.tree_util.tree_leaves(after)):
        np.testing.assert_array_equal(a, b)


def _due_pick(hand, hand_place, pick=100):
    """Robot 0 with one booking picking at ``pick`` into box 7's bottom layer."""
    from packline import boxes as bx
    from packline import env
    from packline.timing import ticks

    params = env.make_params()
    tk = ticks(params)
    boxes = bx.init(8, 2)
    boxes = boxes.replace(
        active=boxes.active.at[0].set(True),
        index=boxes.index.at[0].set(7),
        reserved=boxes.reserved.at[0, 0].set(1),
    )
    rb = rbt.book(rbt.init(4, 4), jnp.int32(0), jnp.bool_(True), pick, pick + 7, 7, True, 5, 1, 50)
    rb = rb.replace(hand=rb.hand.at[0].set(hand), hand_place=rb.hand_place.at[0].set(hand_place))
    return rbt.picks(rb, boxes, jnp.int32(pick), params, tk)


def test_a_robot_still_holding_at_its_booked_pick_gives_the_booking_back():
    rb, boxes, (bounced, det, lane, warm) = _due_pick(True, 104)  # re-planned past the pick
    np.testing.assert_array_equal(bounced, [True, False, False, False])
    assert int(det[0]) == 5 and int(lane[0]) == 1 and bool(warm[0])
    assert int(boxes.reserved[0, 0]) == 0  # its slot released
    assert int(rb.hand_place[0]) == 104  # the held product keeps its re-planned place
    np.testing.assert_array_equal(rb.q_head, [1, 0, 0, 0])


def test_a_hand_emptied_before_the_pick_takes_the_booking_so_a_cycle_may_run_short():
    # The re-planned place came one tick before the pick: the robot picks (the rule
    # machine.md's calibration keeps, results/hold_rule.md), the slot stays reserved.
    rb, boxes, (bounced, *_) = _due_pick(False, 99)
    assert not bool(jnp.any(bounced))
    assert bool(rb.hand[0]) and int(rb.hand_place[0]) == 107 and int(rb.hand_box[0]) == 7
    assert int(boxes.reserved[0, 0]) == 1
