"""Ring buffer of box-belt speed commands in flight (control + planned delay).

The buffer is indexed by the control step at which a command *executes*: a command
chosen at step k with a delay of d steps is written at slot (k + d) mod L. Slots up
to k + d are committed; later steps repeat the last committed command (the
machine's assumption when it plans with committed speeds).
"""

from __future__ import annotations

import jax.numpy as jnp


def init(length: int, speed) -> jnp.ndarray:
    """A buffer of ``length`` slots all holding ``speed`` (float32 [L])."""
    return jnp.full((length,), speed, jnp.float32)


def commit(buffer: jnp.ndarray, step, delay_steps, speed) -> jnp.ndarray:
    """Write the command chosen at control step ``step`` for ``step + delay_steps``.

    Args:
        buffer: float32 [L] ring of commands by execution step.
        step: int32 [] current control step k.
        delay_steps: int32 [] (gamma + delta) / dk, 0 <= d < L.
        speed: float32 [] commanded speed, m/s.

    Returns:
        The updated buffer, float32 [L].
    """
    length = buffer.shape[0]
    slot = jnp.mod(step + delay_steps, length)
    return jnp.where(jnp.arange(length) == slot, speed, buffer)


def targets(buffer: jnp.ndarray, step, newest_step, count: int) -> jnp.ndarray:
    """Commands executing at steps ``step .. step + count - 1`` (float32 [count]).

    Steps after ``newest_step`` (the newest committed one) hold its command.
    """
    length = buffer.shape[0]
    steps = step + jnp.arange(count)
    steps = jnp.minimum(steps, newest_step)
    return buffer[jnp.mod(steps, length)]


def latest(buffer: jnp.ndarray, newest_step, back: int = 0) -> jnp.ndarray:
    """The command committed for ``newest_step - back`` (float32 [])."""
    return buffer[jnp.mod(newest_step - back, buffer.shape[0])]
