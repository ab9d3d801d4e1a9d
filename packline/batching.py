"""Batches of lines: per-line selection between two pytrees (auto-reset), and loop carries
batched before a loop under ``vmap`` so that it is traced once (:func:`batched_like`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def select_lines(mask: jnp.ndarray, new, old):
    """Per line, takes ``new`` where ``mask`` is True and ``old`` elsewhere.

    Args:
        mask: bool [N], one flag per line.
        new: pytree whose leaves have a leading line axis [N, ...].
        old: pytree of the same structure and shapes as ``new``.

    Returns:
        The pytree of ``new``'s leaves where ``mask`` holds, ``old``'s elsewhere.
    """

    def pick(n, o):
        m = mask.reshape(mask.shape + (1,) * (n.ndim - mask.ndim))
        return jnp.where(m, n, o)

    return jax.tree_util.tree_map(pick, new, old)


def batched_like(tree, ref):
    """``tree`` unchanged; under ``vmap``, every leaf batched when ``ref`` is.

    A ``lax.scan`` under ``vmap`` traces its body again each time a carry that entered
    unbatched comes out batched (the line's contents, after a step of a batched
    scenario), so a loop whose carry starts as constants is traced twice, and a loop
    inside it four times. Batching those carries before the loop, as the scan itself
    would on its second pass (a ``broadcast_in_dim``), traces it once. Outside
    ``vmap`` this is the identity, with no operation in the program.

    Args:
        tree: pytree of arrays.
        ref: pytree of arrays; if any leaf is batched, so is every leaf of the result.

    Returns:
        ``tree``.
    """
    return _same(tree, ref)


@jax.custom_batching.custom_vmap
def _same(tree, ref):
    return tree


@_same.def_vmap
def _batch_unless_batched(axis_size, in_batched, tree, ref):
    """:func:`batched_like`'s rule: every unbatched leaf broadcast when ``ref`` is batched."""
    if not any(jax.tree_util.tree_leaves(in_batched[1])):
        return tree, in_batched[0]

    def batch(x, b):
        return x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

    out = jax.tree_util.tree_map(batch, tree, in_batched[0])
    return out, jax.tree_util.tree_map(lambda _: True, out)
