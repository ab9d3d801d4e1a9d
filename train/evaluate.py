"""Returns of a policy on fixed randomised scenarios (one episode per key)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from packline import episode


def _episode(key, act_fn, num_steps: int, *, env, env_params):
    """One episode from reset(key): sums of reward and losses, final performance."""

    def act(state, params):
        return jnp.asarray(act_fn(env.observe(state, params)), jnp.float32).reshape(())

    def fold(sums, s: episode.Step):
        info = s.info
        return {
            "return": sums["return"] + s.reward,
            "lost_products": sums["lost_products"] + info["lost_products"],
            "lost_boxes": sums["lost_boxes"]
            + info["lost_empty_boxes"]
            + info["lost_partial_boxes"],
            "performance_pct": info["performance_pct"].astype(jnp.float32),
        }

    zeros = {
        "return": jnp.float32(0),
        "lost_products": jnp.int32(0),
        "lost_boxes": jnp.int32(0),
        "performance_pct": jnp.float32(0),
    }
    state = env.reset(key, env_params)
    return episode.fold_steps(env.step, state, env_params, act, num_steps, fold, zeros)[1]


def evaluate(
    env, env_params, act_fn: Callable, keys: jax.Array, num_steps: int
) -> dict[str, np.ndarray]:
    """Runs one episode of `num_steps` per key (vmapped, jitted).

    Args:
        env: env module-like object.
        env_params: its params.
        act_fn: pure jittable obs float32 [D] -> action float32 [] in [-1, 1].
        keys: PRNG keys [K], one scenario each (fixed keys = fixed scenarios).
        num_steps: steps per episode (at most the env's episode length).

    Returns:
        dict of numpy [K]: return, lost_products, lost_boxes, performance_pct.
    """
    run = functools.partial(
        _episode, act_fn=act_fn, num_steps=num_steps, env=env, env_params=env_params
    )
    return jax.device_get(jax.jit(jax.vmap(run))(keys))


def evaluate_each(
    env, env_params, act_fns: Sequence[Callable], keys: jax.Array, num_steps: int
) -> list[dict[str, np.ndarray]]:
    """:func:`evaluate` of each policy on the same scenarios, in one compiled program.

    A loop over the policies (``lax.map``) whose body is :func:`evaluate`'s vmapped
    episodes, the policy acting chosen by ``lax.switch``: one compile for all of them,
    each episode's actions those of its own policy alone.

    Args:
        env: env module-like object.
        env_params: its params.
        act_fns: pure jittable obs float32 [D] -> action float32 [] in [-1, 1], one per
            policy.
        keys: PRNG keys [K], one scenario each, the same for every policy.
        num_steps: steps per episode (at most the env's episode length).

    Returns:
        One dict per policy, as :func:`evaluate` returns it.
    """
    branches = [lambda obs, f=f: jnp.asarray(f(obs), jnp.float32).reshape(()) for f in act_fns]

    def policy(i):
        def act(obs):
            return jax.lax.switch(i, branches, obs)

        run = functools.partial(
            _episode, act_fn=act, num_steps=num_steps, env=env, env_params=env_params
        )
        return jax.vmap(run)(keys)

    out = jax.device_get(jax.jit(lambda ids: jax.lax.map(policy, ids))(jnp.arange(len(branches))))
    return [{name: v[i] for name, v in out.items()} for i in range(len(branches))]


def constant_action(value: float) -> Callable:
    """A policy that always returns `value`."""
    return lambda obs: jnp.float32(value)
