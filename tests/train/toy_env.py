"""A tiny tracking task with the `packline.env` API, for testing the trainer.

Each episode draws a base level b in [-0.6, 0.6] and a sinusoid (amplitude 0.3,
period 40 steps, random phase); the target is c_t = b + 0.3 sin(...). The
observation is the last `history` targets plus the previous action; the reward is
-(a_t - c_t)^2 - 0.01 |a_t - a_{t-1}|. Episodes are truncated after `episode_s`
steps (terminated is always False), like the packaging line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

PERIOD = 40.0


@struct.dataclass
class ToyParams:
    """Static shapes plus the (unused) delay options of the real env."""

    gamma_s: jnp.ndarray
    delta_s: jnp.ndarray
    history: int = struct.field(pytree_node=False)
    episode_steps: int = struct.field(pytree_node=False)
    obs_matching: bool = struct.field(pytree_node=False)


@struct.dataclass
class ToyState:
    """One episode: level, phase, step, previous action, target history, loss count."""

    base: jnp.ndarray
    phase: jnp.ndarray
    step: jnp.ndarray
    prev_action: jnp.ndarray
    targets: jnp.ndarray
    lost: jnp.ndarray


def make_params(
    gamma_s=1.0,
    delta_s=8.0,
    obs_matching=True,
    history=30,
    episode_s=1800.0,
    mu_prod=1.0,
    mu_box=1.0,
    mu_partial=1.0,
    zeta=0.0,
    inflow_window_s=10.0,
    event_prob=0.5,
    dt=0.05,
    inflow_source="counter",
    stop_prob=0.0,
    stop_max_s=8.0,
    both_stop_prob=0.0,
    surge_lo=0.0,
    surge_hi=0.0,
    startup_prob=0.0,
    obs_imbalance=False,
):
    """Env params; `episode_s` is the episode length in steps.

    The reward weights, inflow window, scenario options, tick and slot-balance feature
    of the packaging line are accepted (the trainer passes them) and ignored: the toy
    task has its own observation and tracking reward.
    """
    del mu_prod, mu_box, mu_partial, zeta, inflow_window_s, event_prob, dt, inflow_source
    del stop_prob, stop_max_s, both_stop_prob, surge_lo, surge_hi, startup_prob, obs_imbalance
    return ToyParams(
        gamma_s=jnp.float32(gamma_s),
        delta_s=jnp.float32(delta_s),
        history=int(history),
        episode_steps=int(episode_s),
        obs_matching=bool(obs_matching),
    )


def obs_dim(params: ToyParams) -> int:
    """history targets + the previous action."""
    return params.history + 1


def critic_extra_dim(params: ToyParams) -> int:
    """Privileged critic features: level, phase (sin, cos) and the next target."""
    return 4


def critic_extra(state: ToyState, params: ToyParams) -> jnp.ndarray:
    """float32 [4]: what the policy does not see (for the asymmetric critic)."""
    nxt = _target(state.base, state.phase, (state.step + 1).astype(jnp.float32))
    feats = [state.base, jnp.sin(state.phase), jnp.cos(state.phase), nxt]
    return jnp.stack(feats).astype(jnp.float32)


def _target(base, phase, step):
    return base + 0.3 * jnp.sin(2.0 * jnp.pi * step / PERIOD + phase)


def reset(key, params: ToyParams) -> ToyState:
    """New random episode at step 0 (history filled with past targets)."""
    k1, k2 = jax.random.split(key)
    base = jax.random.uniform(k1, (), jnp.float32, -0.6, 0.6)
    phase = jax.random.uniform(k2, (), jnp.float32, 0.0, 2.0 * jnp.pi)
    past = jnp.arange(-params.history + 1, 1, dtype=jnp.float32)
    return ToyState(
        base=base,
        phase=phase,
        step=jnp.int32(0),
        prev_action=jnp.float32(0.0),
        targets=_target(base, phase, past),
        lost=jnp.int32(0),
    )


def observe(state: ToyState, params: ToyParams) -> jnp.ndarray:
    """float32 [history + 1]."""
    return jnp.concatenate([state.targets, state.prev_action[None]]).astype(jnp.float32)


def step(state: ToyState, action, params: ToyParams):
    """Applies `action` (float32 [] in [-1, 1]) against the current target."""
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    c = state.targets[-1]
    err = a - c
    reward = -jnp.square(err) - 0.01 * jnp.abs(a - state.prev_action)
    lost = (jnp.abs(err) > 0.3).astype(jnp.int32)
    n = state.step + 1
    new_target = _target(state.base, state.phase, n.astype(jnp.float32))
    targets = jnp.concatenate([state.targets[1:], new_target[None]])
    new = ToyState(
        base=state.base,
        phase=state.phase,
        step=n,
        prev_action=a,
        targets=targets,
        lost=state.lost + lost,
    )
    info = {
        "lost_products": lost,
        "lost_empty_boxes": (err > 0.3).astype(jnp.int32),
        "lost_partial_boxes": (err < -0.3).astype(jnp.int32),
        "performance_pct": 100.0 * (1.0 - new.lost / n.astype(jnp.float32)),
        "episode_step": n,
    }
    truncated = n >= params.episode_steps
    return new, observe(new, params), reward.astype(jnp.float32), jnp.bool_(False), truncated, info
