"""The product pool's ring insert, by hand: slots, values, overflow counted by tag."""

import jax.numpy as jnp
import numpy as np

from packline import products as pr


def _pool(active, head):
    pool = pr.init(len(active))
    return pool.replace(active=jnp.array(active), head=jnp.int32(head))


def test_insert_fills_consecutive_ring_slots_and_wraps():
    pool = _pool([False, False, True, False], head=3)  # next slots: 3, then 0, 1
    put = jnp.array([True, False, True])
    det = jnp.array([10, 11, 12], jnp.int32)
    lane = jnp.array([1, 0, 0], jnp.int32)
    warm = jnp.array([True, False, False])
    new, lost = pr.insert(pool, put, det, lane, warm)
    np.testing.assert_array_equal(new.active, [True, False, True, True])
    np.testing.assert_array_equal(new.det, [12, 0, 0, 10])  # the skipped item takes no slot
    np.testing.assert_array_equal(new.lane, [0, 0, 0, 1])
    np.testing.assert_array_equal(new.warm, [False, False, False, True])
    np.testing.assert_array_equal(np.asarray(new.last_try)[[0, 3]], [pr.NEVER, pr.NEVER])
    assert int(new.head) == 5
    np.testing.assert_array_equal(lost, [0, 0])


def test_insert_into_an_occupied_slot_is_counted_lost_and_keeps_the_old_product():
    pool = _pool([True, False, False, False], head=3)  # slot 3 free, slot 0 taken
    pool = pool.replace(det=pool.det.at[0].set(7))
    put = jnp.array([True, True, True])
    det = jnp.array([20, 21, 22], jnp.int32)
    warm = jnp.array([False, True, False])
    new, lost = pr.insert(pool, put, det, jnp.zeros(3, jnp.int32), warm)
    np.testing.assert_array_equal(new.active, [True, True, False, True])
    np.testing.assert_array_equal(new.det, [7, 22, 0, 20])  # slot 0 still holds det 7
    assert int(new.head) == 6  # the ring moves on past the lost one
    np.testing.assert_array_equal(lost, [0, 1])  # one lost, tagged warm-up
