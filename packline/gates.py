"""Skipping work that would change nothing: a ``cond`` decided per line or per batch.

A tick's stages (places, picks, re-plans, plan attempts, the pool's insert, the
inflow's gap draws) have nothing to do on most ticks of one line. :func:`when_any`
runs such a stage only where it has work, with the same bits either way: ``idle``
returns what the stage returns when it has none (or, for the gap draws, values the
caller reads only where there is work). One line's loops are single kernels
(:mod:`packline.xla_options`), where a ``cond`` is a plain branch, so the skips pay
there; a large batch nearly always has some line with work, so there the stage runs
vmapped with no ``cond`` (``max_batch``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["GATE_MAX_BATCH", "when_any"]

# Lines in a batch above which the per-tick gates of work that some line nearly always
# has (places, picks, plan attempts, inserts) run without their cond.
GATE_MAX_BATCH = 8


def when_any(active, fn, idle, *operands, max_batch=None):
    """``fn(*operands)`` where ``active``, else ``idle(*operands)``, decided per batch.

    ``idle`` must return exactly what ``fn`` returns for a line whose ``active`` is
    False (a skip of work that would change nothing), or outputs that the caller
    leaves unread for such a line, so the result has the same bits either way.
    Unbatched, this is a ``lax.cond`` on ``active``; under ``vmap`` the decision is
    taken once for the whole batch (``fn`` runs, vmapped, when any line is active),
    where a batched ``cond`` would run both branches on every line.

    Args:
        active: bool [] whether this line has work for ``fn``.
        fn, idle: functions of ``operands`` returning the same structure.
        *operands: pytrees of arrays (all inputs: nothing batched may be closed over).
        max_batch: int or None. A batch of more lines runs ``fn`` with no ``cond``
            (for work that some line of a large batch nearly always has, where the
            ``cond`` would only add its copies); the bits are the same either way.

    Returns:
        The output of ``fn`` (or ``idle``).
    """

    @jax.custom_batching.custom_vmap
    def gate(active, operands):
        return jax.lax.cond(active, lambda o: fn(*o), lambda o: idle(*o), operands)

    @gate.def_vmap
    def rule(axis_size, in_batched, active, operands):
        axes = tuple(jax.tree.map(lambda b: 0 if b else None, in_batched[1]))

        def batched(f):
            return lambda o: jax.vmap(f, in_axes=axes, axis_size=axis_size)(*o)

        if max_batch is not None and axis_size > max_batch:
            out = batched(fn)(operands)
            return out, jax.tree.map(lambda _: True, out)
        pred = jnp.any(active) if in_batched[0] else active
        out = jax.lax.cond(pred, batched(fn), batched(idle), operands)
        return out, jax.tree.map(lambda _: True, out)

    return gate(active, tuple(operands))
