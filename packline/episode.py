"""The one episode loop: step a line with a controller, folding what each step gives.

Every replay, sweep, search, benchmark and training evaluation runs this loop:
``fold_steps`` steps ``n_steps`` control steps (a dynamic count, so one compiled
loop serves traces of any length) and folds each step's outcome into a carry of
the caller's choosing (a log, sums, nothing). ``final_state`` is the loop from a
reset with nothing folded. Pure and jit/vmap-compatible; jit at the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from packline.batching import batched_like


class Step(NamedTuple):
    """What one control step gives the fold.

    Attributes:
        k: int32 [] index of the step in the loop (0 for the first).
        before: the line at the control instant (what the controller read).
        action: float32 [] the controller's action for it.
        after: the line one control step later.
        obs: float32 [D] the observation after the step.
        reward: float32 [] the step's reward.
        info: the step's info dict (per-step figures).
    """

    k: jnp.ndarray
    before: Any
    action: jnp.ndarray
    after: Any
    obs: jnp.ndarray
    reward: jnp.ndarray
    info: dict


Act = Callable[[Any, Any], jnp.ndarray]  # (state, params) -> float32 [] action
Fold = Callable[[Any, Step], Any]  # (carry, step) -> carry


def fold_steps(step_fn, state, params, act: Act, n_steps, fold: Fold, init):
    """Run ``n_steps`` control steps of ``act`` from ``state``, folding each one.

    Args:
        step_fn: the env's ``step(state, action, params)`` (``packline.env.step`` or
            any env with the same signature and 6 outputs).
        state: the line to start from.
        params: the env params every step runs with.
        act: ``act(state, params) -> action`` float32 [].
        n_steps: int32 [] steps to run (may be traced).
        fold: ``fold(carry, Step) -> carry``.
        init: the fold's first carry.

    Returns:
        (state, carry): the line after the last step and the folded carry.
    """

    def body(k, loop):
        before, carry = loop
        action = jnp.asarray(act(before, params), jnp.float32)
        after, obs, reward, _, _, info = step_fn(before, action, params)
        return after, fold(carry, Step(k, before, action, after, obs, reward, info))

    init = batched_like(init, state)  # one trace of the loop under vmap (see batched_like)
    return jax.lax.fori_loop(0, n_steps, body, (state, init))


def final_state(env, params, act: Act, n_steps, key):
    """The line after ``env.reset(key)`` and ``n_steps`` control steps of ``act``.

    Args:
        env: module-like with ``reset(key, params)`` and ``step``.
        params: env params.
        act: the controller.
        n_steps: int32 [] steps (may be traced).
        key: PRNG key of the episode.

    Returns:
        The final state.
    """
    state = env.reset(key, params)
    return fold_steps(env.step, state, params, act, n_steps, lambda c, s: c, ())[0]


def over_lines(fn, one_at_a_time: bool = False):
    """``fn`` over a leading line axis of every argument (and of every output).

    Args:
        fn: a one-line function of arrays (a roll, an episode).
        one_at_a_time: False: ``jax.vmap`` (one program steps every line together,
            what the trainer's batched policy wants). True: ``lax.map``, one line
            after another, each in the one-line program: its loops are single
            kernels (:mod:`packline.xla_options`) that skip each tick's idle stages
            (:mod:`packline.gates`), where a vmapped batch runs every stage of every
            line on the kernel-per-fusion runtime. Same bits either way (a line's
            result does not depend on the others); one at a time is the faster for
            the line alone and for a batch of rule-driven lines on each device
            (``results/tick_limit.md``).

    Returns:
        The batched function.
    """
    if not one_at_a_time:
        return jax.vmap(fn)
    return lambda *args: jax.lax.map(lambda a: fn(*a), args)
