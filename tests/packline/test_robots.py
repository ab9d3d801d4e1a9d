"""Robot bookings by hand: the tail slot of the chosen robot, the ring wrap, no-ops."""

import jax
import jax.numpy as jnp
import numpy as np

from packline import robots as rbt


def _book(rb, r, ok, v):
    return rbt.book(rb, jnp.int32(r), jnp.bool_(ok), v, v + 1, v + 2, True, v + 3, 1, v + 4)


def test_book_writes_the_robots_tail_slot_and_wraps():
    rb = rbt.init(4)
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
    rb = rbt.init(4)
    after = _book(rb, 1, False, 100)
    for a, b in zip(jax.tree_util.tree_leaves(rb), jax.tree_util.tree_leaves(after)):
        np.testing.assert_array_equal(a, b)
