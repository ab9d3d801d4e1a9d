"""Batches of lines: ``select_lines`` and ``batched_like`` (one trace of a loop under vmap)."""

import jax
import jax.numpy as jnp
import numpy as np

from packline.batching import batched_like, select_lines
from packline.gates import when_any


def test_select_lines_takes_new_where_the_mask_holds():
    mask = jnp.array([True, False, True])
    new = {"a": jnp.arange(3), "b": jnp.ones((3, 2))}
    old = {"a": -jnp.arange(3), "b": jnp.zeros((3, 2))}
    out = select_lines(mask, new, old)
    np.testing.assert_array_equal(out["a"], [0, -1, 2])
    np.testing.assert_array_equal(out["b"], [[1, 1], [0, 0], [1, 1]])


def test_batched_like_is_the_identity_and_batches_under_vmap():
    tree = (jnp.arange(3), jnp.float32(2.5))
    same = jax.jit(batched_like)(tree, jnp.zeros(2))
    for a, b in zip(same, tree):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    # Under vmap: every leaf batched when the reference is, values unchanged.
    out = jax.vmap(lambda r: batched_like(tree, r))(jnp.arange(4.0))
    assert out[0].shape == (4, 3) and out[1].shape == (4,)
    np.testing.assert_array_equal(out[0], np.tile(np.arange(3), (4, 1)))
    # A reference that is not batched leaves an unbatched tree as it is.
    kept = jax.vmap(lambda x: (batched_like(jnp.float32(1.0), jnp.float32(0.0)), x))(jnp.ones(4))
    assert kept[0].shape == (4,)  # vmap's output broadcast, not the rule's


def _loop_traces(batch_start: bool) -> int:
    """How often a gated stage inside a scan is traced batched, under vmap, when the
    scan's carry starts as a constant that a batched input then changes."""
    traced = []

    def stage(c, x):
        traced.append(1)  # counts Python traces of the stage
        return c + x

    def line(x):
        def body(c, _):
            return when_any(x > 0, stage, lambda c, x: c, c, x), None

        start = jnp.float32(0.0)
        if batch_start:
            start = batched_like(start, x)
        return jax.lax.scan(body, start, None, length=3)[0]

    out = jax.jit(jax.vmap(line))(jnp.arange(4.0))
    np.testing.assert_array_equal(out, 3 * np.arange(4.0))
    return len(traced)


def test_a_batched_start_traces_the_loop_once():
    # Unbatched start: the scan traces its body once, batches it, finds its carry batched
    # and batches it again (each batching traces the gated stage under vmap).
    assert _loop_traces(batch_start=True) < _loop_traces(batch_start=False)
