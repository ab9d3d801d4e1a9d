"""Environment rollouts of N parallel lines with `lax.scan` and auto-reset.

The environment is any module-like object with the `packline.env` API:
`make_params`, `reset(key, params)`, `observe(state, params)`,
`step(state, action, params) -> (state, obs, reward, terminated, truncated, info)`
and `obs_dim(params)`; with `config.privileged_critic` also `critic_extra(state,
params)`, whose features follow the observation in every vector the trainer
stores (the actor reads only the observation part). Resets are expensive, so
finished lines are reset inside a `lax.cond` that only runs when some line is done,
each time with a fresh key.

The policy's forward pass is batched over the lines. The env's step vmaps them, or
with ``config.env_one_at_a_time`` runs each line in the one-line program
(``packline.episode.over_lines(..., one_at_a_time=True)``, a `lax.map`): its tick
loop is one kernel that skips each tick's idle stages (``packline.xla_options``,
``packline.gates``), where vmapped lines run every stage of every line kernel by
kernel. The two give the same bits on nearly every step, not all: on the default
lines with random actions, one line in 256 booked two products to other robots at
step 486 (likely a float rounding of a plan attempt's box-window test that differs
between the single-kernel loop and vectorized kernels; docs/peers_and_speed.md), so
the option is off by default (the shipped policies are the vmapped layout's). The
resets stay vmapped (see `reset_done_lines`).

With the lines split over several devices (`shards`), the rollout runs as one
program per device (`jax.shard_map` over the mesh axis `LINE_AXIS`): each device
steps its own block of lines, with no collective inside the loop. The random
draws are made for all lines and each device takes its block's rows, so the
values are those of one program over every line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from packline import episode, scenarios
from packline.batching import select_lines
from train import networks
from train.normalize import RunningNorm, normalize

LINE_AXIS = "lines"  # the mesh axis the lines are split over


def line_mesh(shards: int | None = None) -> Mesh:
    """1-D mesh of every device (every process's in a multi-process run), axis LINE_AXIS.

    Raises:
        ValueError: `shards` given and not the device count.
    """
    devices = jax.devices()
    if shards is not None and shards != len(devices):
        raise ValueError(f"lines split over {shards} devices, but there are {len(devices)}")
    return Mesh(np.array(devices), (LINE_AXIS,))


def per_device_program(fn, shards: int, in_specs, out_specs):
    """`fn` as one program per device over `line_mesh(shards)` (`jax.shard_map`).

    Each device runs `fn` on its block of the arguments split on LINE_AXIS by
    `in_specs` (replicated elsewhere); with one shard, `fn` itself. The programs'
    `lax.cond`s may take different branches on purpose (each block's own resets),
    so the varying-axis check is off.
    """
    if shards == 1:
        return fn
    return jax.shard_map(
        fn, mesh=line_mesh(shards), in_specs=in_specs, out_specs=out_specs, check_vma=False
    )


def block_rows(x: jnp.ndarray, local: int) -> jnp.ndarray:
    """This device's `local` rows of a [N, ...] array of every line's values.

    Inside `rollout`'s per-device program (N = local x devices) the block is the
    device's position on LINE_AXIS; with one program over every line it is `x`.
    """
    if x.shape[0] == local:
        return x
    start = jax.lax.axis_index(LINE_AXIS) * local
    return jax.lax.dynamic_slice_in_dim(x, start, local)


@struct.dataclass
class EpisodeAcc:
    """Per-line running sums of the current episode, each float32 [N]."""

    ret: jnp.ndarray
    lost_products: jnp.ndarray
    lost_empty_boxes: jnp.ndarray
    lost_partial_boxes: jnp.ndarray


@struct.dataclass
class RolloutState:
    """Carry between rollouts.

    Attributes:
        env_state: batched env state pytree, leading axis N.
        obs: float32 [N, D] raw observation of `env_state`.
        acc: running sums of the episodes in progress.
    """

    env_state: object
    obs: jnp.ndarray
    acc: EpisodeAcc


@struct.dataclass
class Transition:
    """One time step of N lines (a [T, N, ...] stack after the scan).

    Attributes:
        obs: float32 [N, D] normalised observation the action was chosen on.
        raw_obs: float32 [N, D] raw observation (for the normaliser update).
        action: float32 [N, A] raw Gaussian sample (the env received it clipped).
        log_prob: float32 [N] log density of `action` at collection.
        value: float32 [N] V(obs).
        next_value: float32 [N] V(next obs before any reset).
        reward: float32 [N] raw env reward.
        terminated: bool [N].
        truncated: bool [N].
    """

    obs: jnp.ndarray
    raw_obs: jnp.ndarray
    action: jnp.ndarray
    log_prob: jnp.ndarray
    value: jnp.ndarray
    next_value: jnp.ndarray
    reward: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray


@struct.dataclass
class EpisodeEnd:
    """Statistics of the episodes that ended at a step, each [N] (zero if not done).

    Attributes:
        done: float32 1 where an episode ended.
        ret, performance_pct, lost_products, lost_empty_boxes, lost_partial_boxes:
            totals of the finished episode (performance from the env's info).
    """

    done: jnp.ndarray
    ret: jnp.ndarray
    performance_pct: jnp.ndarray
    lost_products: jnp.ndarray
    lost_empty_boxes: jnp.ndarray
    lost_partial_boxes: jnp.ndarray


@struct.dataclass
class Batch:
    """Flat training batch, leading axis B (see `Transition`)."""

    obs: jnp.ndarray
    action: jnp.ndarray
    log_prob: jnp.ndarray
    advantages: jnp.ndarray
    returns: jnp.ndarray


def observe_line(env_state, *, env, env_params, config) -> jnp.ndarray:
    """Trainer input of one line: observation [+ privileged critic features].

    Returns:
        float32 [D] (D = obs_dim, plus critic_extra_dim with `config.privileged_critic`).
    """
    obs = env.observe(env_state, env_params)
    if not config.privileged_critic:
        return obs.astype(jnp.float32)
    extra = env.critic_extra(env_state, env_params)
    return jnp.concatenate([obs, extra], axis=-1).astype(jnp.float32)


def observe_lines(env_state, *, env, env_params, config) -> jnp.ndarray:
    """Trainer input of N lines (`observe_line` vmapped).

    Returns:
        float32 [N, D] (D = obs_dim, plus critic_extra_dim with
        `config.privileged_critic`).
    """
    return jax.vmap(lambda s: observe_line(s, env=env, env_params=env_params, config=config))(
        env_state
    )


def reset_lines(key: jax.Array, num_envs: int, *, env, env_params, config, local=None):
    """Resets `num_envs` lines with independent keys.

    Args:
        local: lines of this device's block (see `block_rows`; default all of them):
            the keys are split for `num_envs` lines and the block's are used.

    Returns:
        (env_state with leading axis N (or `local`), raw trainer input float32 [N, D]).
    """
    keys = block_rows(jax.random.split(key, num_envs), local or num_envs)
    state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    return state, observe_lines(state, env=env, env_params=env_params, config=config)


def reset_done_lines(
    key: jax.Array,
    env_state,
    obs: jnp.ndarray,
    done: jnp.ndarray,
    *,
    env,
    env_params,
    config,
    shards: int = 1,
):
    """Auto-reset: replaces finished lines by fresh episodes (fresh key each time).

    The (expensive) reset runs only when some line is done (`lax.cond`; in a
    device's program, some line of its block); the reset states are selected only
    where `done` [N] is True. `shards`: devices the lines are split over (the keys
    are split for done.shape[0] x shards lines). The lines reset vmapped in either
    layout of the step: a line reset alone in the one-line program rounds its
    scenario's inflow features otherwise (a few ulps, measured on a two-line
    rollout), and the trainer's bits (so the shipped policies') are the vmapped
    reset's.

    Returns:
        (env_state, raw obs float32 [N, D]) after the reset.
    """

    def do_reset(operands):
        key, env_state, obs, done = operands
        local = done.shape[0]
        fresh_state, fresh_obs = reset_lines(
            key, local * shards, env=env, env_params=env_params, config=config, local=local
        )
        return select_lines(done, fresh_state, env_state), select_lines(done, fresh_obs, obs)

    def keep(operands):
        return operands[1], operands[2]

    return jax.lax.cond(jnp.any(done), do_reset, keep, (key, env_state, obs, done))


def init_rollout_state(key: jax.Array, num_envs: int, *, env, env_params, config) -> RolloutState:
    """Starts `num_envs` lines (all at episode start) with zero episode sums."""
    env_state, obs = reset_lines(key, num_envs, env=env, env_params=env_params, config=config)
    zeros = jnp.zeros((num_envs,), jnp.float32)
    acc = EpisodeAcc(
        ret=zeros, lost_products=zeros, lost_empty_boxes=zeros, lost_partial_boxes=zeros
    )
    return RolloutState(env_state=env_state, obs=obs.astype(jnp.float32), acc=acc)


def maybe_normalize(norm: RunningNorm, obs: jnp.ndarray, config) -> jnp.ndarray:
    """Normalises `obs` [..., D] if `config.normalize_obs`, else returns it."""
    if config.normalize_obs:
        return normalize(norm, obs, config.obs_clip)
    return obs.astype(jnp.float32)


def prior_action(raw_obs: jnp.ndarray, env, env_params, config) -> jnp.ndarray:
    """The action the policy's Gaussian is centred around: float32 [N] (0 without
    `config.ff_prior`, else the env's `feed_forward_action` of the raw input)."""
    if not config.ff_prior:
        return jnp.zeros(raw_obs.shape[:-1], jnp.float32)
    if config.prior_kp:  # an env's feed_forward_action need not take a feedback
        act = env.feed_forward_action(
            raw_obs, env_params, config.prior_frames, config.prior_kp, config.prior_ref
        )
    else:
        act = env.feed_forward_action(raw_obs, env_params, config.prior_frames)
    return act.astype(jnp.float32)


def accumulate_episode(acc: EpisodeAcc, reward, info, done) -> tuple[EpisodeAcc, EpisodeEnd]:
    """Adds a step to the episode sums; emits and clears those of finished lines.

    Args:
        acc: sums before the step, [N] each.
        reward: float32 [N]; info: dict of [N] arrays; done: bool [N].

    Returns:
        (sums after the step, zeroed where done; statistics of finished episodes).
    """
    f32 = jnp.float32
    new = EpisodeAcc(
        ret=acc.ret + reward.astype(f32),
        lost_products=acc.lost_products + info["lost_products"].astype(f32),
        lost_empty_boxes=acc.lost_empty_boxes + info["lost_empty_boxes"].astype(f32),
        lost_partial_boxes=acc.lost_partial_boxes + info["lost_partial_boxes"].astype(f32),
    )
    d = done.astype(f32)
    perf = jnp.nan_to_num(info["performance_pct"].astype(f32))
    end = EpisodeEnd(
        done=d,
        ret=new.ret * d,
        performance_pct=perf * d,
        lost_products=new.lost_products * d,
        lost_empty_boxes=new.lost_empty_boxes * d,
        lost_partial_boxes=new.lost_partial_boxes * d,
    )
    keep = 1.0 - d
    cleared = jax.tree_util.tree_map(lambda x: x * keep, new)
    return cleared, end


def terminal_values(next_obs: jnp.ndarray, done: jnp.ndarray, *, params, norm, network, config):
    """V of the pre-reset observation where a line is done, 0 elsewhere: float32 [N].

    The critic runs only when some line is done (`lax.cond`); every other step's
    bootstrap value is the next step's V(obs), computed after the rollout.
    """

    def values(obs):
        v = network.apply(params, maybe_normalize(norm, obs, config), method=network.value)
        return jnp.where(done, v, 0.0).astype(jnp.float32)

    def zeros(obs):
        return jnp.zeros(obs.shape[:1], jnp.float32)

    return jax.lax.cond(jnp.any(done), values, zeros, next_obs)


def step_lines(env_state, env_action, *, env, env_params, config, one_at_a_time=None):
    """The env's step of N lines with the trainer's input: what `env_step` runs.

    Args:
        env_state: N lines; env_action: float32 [N] actions in [-1, 1].
        one_at_a_time: each line in the one-line program (`episode.over_lines`, a
            `lax.map`: single-kernel tick loops with the idle stages skipped); False:
            vmapped; None: ``config.env_one_at_a_time`` (see the module docstring).

    Returns:
        (env_state, trainer input float32 [N, D] after the step (before any reset),
        reward [N], terminated bool [N], truncated bool [N] (a recording's window
        end included), info dict of [N, ...]).
    """

    def one(state, action):
        state, obs, reward, terminated, truncated, info = env.step(state, action, env_params)
        if getattr(config, "trace_fraction", 0.0) > 0:
            over = info["episode_step"] >= scenarios.window_steps(state.inflow, env_params)
            truncated = truncated | over
        if config.privileged_critic:
            obs = observe_line(state, env=env, env_params=env_params, config=config)
        return state, obs.astype(jnp.float32), reward, terminated, truncated, info

    if one_at_a_time is None:
        one_at_a_time = getattr(config, "env_one_at_a_time", False)
    return episode.over_lines(one, one_at_a_time)(env_state, env_action)


def env_step(
    carry: RolloutState,
    key: jax.Array,
    *,
    params,
    norm,
    network,
    env,
    env_params,
    config,
    shards: int = 1,
) -> tuple[RolloutState, tuple[Transition, EpisodeEnd]]:
    """One control step of N lines: act, step, auto-reset.

    Only the policy head runs here; the values are filled in by `rollout` (see
    `with_values`), except the bootstrap value of a done line's pre-reset
    observation, which is computed here (`terminal_values`) and carried in
    `next_value` (0 where the line goes on).

    Args:
        carry: rollout state before the step.
        key: PRNG key of this step.
        params, norm, network: policy parameters, observation statistics, module.
        env, env_params, config: environment module, its params, `PPOConfig`.
        shards: devices the lines are split over; the step then runs on one
            device's block of N / shards lines (see `rollout`).

    Returns:
        (rollout state after the step, (transition [N] with value 0, finished-episode
        stats [N])).
    """
    k_act, k_reset = jax.random.split(key)
    obs = maybe_normalize(norm, carry.obs, config)
    mean, log_std = network.apply(params, obs, method=network.policy)
    local = mean.shape[0]
    noise = jax.random.normal(k_act, (local * shards,) + mean.shape[1:], mean.dtype)
    action, log_prob = networks.action_from_noise(block_rows(noise, local), mean, log_std)
    env_action = jnp.clip(action[..., 0] + prior_action(carry.obs, env, env_params, config), -1, 1)
    env_state, next_obs, reward, terminated, truncated, info = step_lines(
        carry.env_state,
        env_action,
        env=env,
        env_params=env_params,
        config=config,
    )
    done = jnp.logical_or(terminated, truncated)
    next_value = terminal_values(
        next_obs, done, params=params, norm=norm, network=network, config=config
    )
    acc, end = accumulate_episode(carry.acc, reward, info, done)
    env_state, next_obs = reset_done_lines(
        k_reset,
        env_state,
        next_obs,
        done,
        env=env,
        env_params=env_params,
        config=config,
        shards=shards,
    )
    transition = Transition(
        obs=obs,
        raw_obs=carry.obs,
        action=action,
        log_prob=log_prob,
        value=jnp.zeros_like(log_prob),
        next_value=next_value,
        reward=reward.astype(jnp.float32),
        terminated=terminated,
        truncated=truncated,
    )
    return RolloutState(env_state=env_state, obs=next_obs, acc=acc), (transition, end)


def with_values(transitions: Transition, last_obs: jnp.ndarray, *, params, norm, network, config):
    """Fills in V(obs) and the bootstrap V(next obs) of [T, N] transitions.

    One batched critic pass over the T observations and the last one: the value of
    step t + 1 is step t's bootstrap value, except where a line was done at t,
    whose pre-reset value `env_step` already put in `next_value`.

    Args:
        transitions: [T, N] transitions from `env_step`.
        last_obs: float32 [N, D] raw observation after the last step.

    Returns:
        The transitions with `value` and `next_value` float32 [T, N].
    """
    last = maybe_normalize(norm, last_obs, config)[None]
    obs = jnp.concatenate([transitions.obs, last], axis=0)
    values = network.apply(params, obs, method=network.value).astype(jnp.float32)
    done = jnp.logical_or(transitions.terminated, transitions.truncated)
    next_value = jnp.where(done, transitions.next_value, values[1:])
    return transitions.replace(value=values[:-1], next_value=next_value)


def rollout(
    params,
    norm: RunningNorm,
    state: RolloutState,
    key: jax.Array,
    *,
    network,
    env,
    env_params,
    config,
    shards: int = 1,
) -> tuple[RolloutState, Transition, EpisodeEnd]:
    """Runs `config.rollout_len` steps of `config.num_envs` lines (`lax.scan`).

    Args:
        shards: devices the lines are split over (`line_mesh`, the first axis of
            `state`'s leaves sharded on LINE_AXIS): each device runs the scan on
            its block of lines as its own program (`jax.shard_map`), with the same
            values as one program over every line. 1: one program.

    Returns:
        (final rollout state, transitions [T, N, ...], finished-episode stats [T, N]).
    """

    def run(params, norm, state, key, env_params):
        def body(carry, step_key):
            return env_step(
                carry,
                step_key,
                params=params,
                norm=norm,
                network=network,
                env=env,
                env_params=env_params,
                config=config,
                shards=shards,
            )

        keys = jax.random.split(key, config.rollout_len)
        state, (transitions, ends) = jax.lax.scan(body, state, keys)
        transitions = with_values(
            transitions, state.obs, params=params, norm=norm, network=network, config=config
        )
        return state, transitions, ends

    lines, steps = P(LINE_AXIS), P(None, LINE_AXIS)
    run = per_device_program(run, shards, (P(), P(), lines, P(), P()), (lines, steps, steps))
    return run(params, norm, state, key, env_params)
