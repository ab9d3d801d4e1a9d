"""The packaging line as a ``brax.envs.Env``, and its training wrapper with fresh resets.

:class:`PacklineEnv` wraps the pure functions of :mod:`packline.env` for one line:
the same observation, reward and episode length (``params.episode_s``), with the
params given (``train.ppo``'s line is ``env.make_params(**PPOConfig().env_kwargs)``) or
made from ``env.make_params`` keywords, as the Gymnasium wrapper takes them:
``PacklineEnv(machine="tray")`` is the tray packer of ``packline/machines/tray.toml``. brax's
``State`` carries the line in ``pipeline_state`` (a :class:`packline.env.EnvState`)
and, in ``info``, what brax's ``EpisodeWrapper`` would put there: ``truncation`` (1
where the episode ended on its time limit and not by termination; the line never
terminates), ``steps``, ``episode_done`` and ``episode_metrics``; plus
``reset_key``, the key the next episode's scenario is drawn from.

:func:`wrap_for_training` makes the batched, auto-resetting env that
``brax.training.agents.ppo.train(..., wrap_env=False)`` expects. Its auto-reset
draws a NEW scenario from each finished line's ``reset_key`` (brax's own
``AutoResetWrapper`` would replay a cached first state, the same scenario every
episode), inside a ``lax.cond`` that runs the (expensive, warm-up included) reset
only when some line is done. With ``one_at_a_time`` its lines run one after another
(:class:`MapWrapper`, ``packline.episode.over_lines(..., True)``), the layout of
``train.ppo``'s rollout, in place of brax's ``VmapWrapper``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers.training import VmapWrapper

from packline import env, episode
from packline.batching import select_lines
from packline.config import EnvParams

__all__ = ["PacklineEnv", "FreshResetWrapper", "MapWrapper", "wrap_for_training"]

# fold_in data of the key carried for the next episode (not 0-3: split uses those).
RESET_STREAM = 0x5EED0B7A
# Per-step figures of ``packline.env.step``'s info kept as brax metrics (float32 []).
METRIC_KEYS = ("lost_products", "lost_empty_boxes", "lost_partial_boxes", "packed_products")
# The observation keys with ``privileged=True`` (brax's policy_obs_key / value_obs_key).
POLICY_OBS_KEY = "state"
VALUE_OBS_KEY = "privileged_state"


class PacklineEnv(brax_base.Env):
    """One packaging line as a brax env (unbatched; see :func:`wrap_for_training`).

    Args:
        params: machine and scenario parameters (``train.ppo``'s line is
            ``env.make_params(**PPOConfig().env_kwargs)``); default
            ``env.make_params(**overrides)``.
        privileged: the observation is a dict, ``{"state": obs [D], "privileged_state":
            obs followed by packline.env.critic_extra [D + E]}``, so brax's value
            network can read the privileged critic features (``value_obs_key``) and
            its policy the spec's observation alone (``policy_obs_key``); else the
            flat observation float32 [D].
        **overrides: keywords of ``env.make_params`` (not with ``params``): ``machine``
            (a shipped machine's name or a machine file: ``machine="tray"``), the
            delays, any parameter.

    Raises:
        ValueError: overrides together with ``params``, params that are not
            EnvParams, or parameters the machine cannot run with.
        packline.machine.MachineError: a bad machine file (file, key and reason).
    """

    def __init__(self, params: EnvParams | None = None, privileged: bool = False, **overrides):
        if params is not None and overrides:
            raise ValueError(f"give params or make_params overrides, not both: {sorted(overrides)}")
        if params is not None and not isinstance(params, EnvParams):
            raise ValueError(f"params must be an EnvParams, got {type(params).__name__}")
        self._params = env.make_params(**overrides) if params is None else params
        self._privileged = bool(privileged)

    @property
    def params(self) -> EnvParams:
        """The env params every reset and step runs with."""
        return self._params

    @property
    def privileged(self) -> bool:
        """Whether the observation is the dict with the critic's features."""
        return self._privileged

    @property
    def episode_length(self) -> int:
        """Control steps of an episode: round(episode_s / control_s)."""
        return int(round(float(self._params.episode_s) / self._params.cfg.control_s))

    @property
    def observation_size(self):
        """int D, or with ``privileged`` the dict of shapes {key: (size,)}."""
        d = env.obs_dim(self._params)
        if not self._privileged:
            return d
        return {POLICY_OBS_KEY: (d,), VALUE_OBS_KEY: (d + env.critic_extra_dim(self._params),)}

    @property
    def action_size(self) -> int:
        """One action: the normalised box belt speed command in [-1, 1]."""
        return 1

    @property
    def backend(self) -> str:
        """No physics pipeline of brax: the line's own simulation."""
        return "packline"

    def observe(self, line: env.EnvState):
        """The observation of a line state (flat, or the privileged dict)."""
        obs = env.observe(line, self._params)
        if not self._privileged:
            return obs
        extra = env.critic_extra(line, self._params)
        return {POLICY_OBS_KEY: obs, VALUE_OBS_KEY: jnp.concatenate([obs, extra])}

    def reset(self, rng: jax.Array) -> brax_base.State:
        """A fresh line: ``packline.env.reset(rng, params)``, zero reward, not done.

        Args:
            rng: PRNG key [2] (or a typed key []); the next episode's key is
                ``fold_in(rng, RESET_STREAM)``, kept in ``info["reset_key"]``.
        """
        line = env.reset(rng, self._params)
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in METRIC_KEYS}
        info = dict(
            truncation=zero,
            steps=zero,
            episode_done=zero,
            episode_metrics={"sum_reward": zero, "length": zero, **metrics},
            reset_key=jax.random.fold_in(rng, RESET_STREAM),
        )
        return brax_base.State(
            pipeline_state=line,
            obs=self.observe(line),
            reward=zero,
            done=zero,
            metrics=metrics,
            info=info,
        )

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """``packline.env.step`` with ``action`` float32 [1]; done at the episode's end.

        ``done`` is terminated or truncated; ``info["truncation"]`` is truncated and not
        terminated (as brax's ``EpisodeWrapper`` sets it); ``info["steps"]`` is the
        episode's control step. The episode sums restart after a done step.
        """
        a = jnp.reshape(action, ())
        line, obs, reward, terminated, truncated, info = env.step(
            state.pipeline_state, a, self._params
        )
        f32 = jnp.float32
        done = jnp.logical_or(terminated, truncated).astype(f32)
        metrics = {k: jnp.asarray(info[k]).astype(f32) for k in METRIC_KEYS}
        reward = jnp.asarray(reward).astype(f32)
        keep = 1.0 - state.info["episode_done"]
        sums = state.info["episode_metrics"]
        step_values = {"sum_reward": reward, "length": jnp.ones((), f32), **metrics}
        new_info = dict(
            state.info,
            truncation=jnp.logical_and(truncated, ~terminated).astype(f32),
            steps=line.step.astype(f32),
            episode_done=done,
            episode_metrics={k: sums[k] * keep + v for k, v in step_values.items()},
        )
        return state.replace(
            pipeline_state=line,
            obs=self.observe(line) if self._privileged else obs,
            reward=reward,
            done=done,
            metrics=metrics,
            info=new_info,
        )


class MapWrapper(brax_base.Wrapper):
    """N lines one after another (``lax.map``), each in the one-line program.

    brax's ``VmapWrapper`` with ``packline.episode.over_lines(..., one_at_a_time=True)``
    in place of ``jax.vmap``: a line's tick loop is then one kernel that skips its idle
    stages (``packline.gates``), as ``train.ppo``'s rollout steps its lines. The same
    bits as vmapped lines.
    """

    def reset(self, rng: jax.Array) -> brax_base.State:
        """Fresh lines for keys [N, 2]."""
        return episode.over_lines(self.env.reset, one_at_a_time=True)(rng)

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """One step of every line (action float32 [N, 1])."""
        return episode.over_lines(self.env.step, one_at_a_time=True)(state, action)


class FreshResetWrapper(brax_base.Wrapper):
    """N vmapped lines; a finished line starts a new scenario from its ``reset_key``.

    ``reset(rng)`` takes keys [N, 2]. ``step`` returns, for a line whose episode
    ended, the done step's reward, ``done``, metrics and ``info`` (``truncation``,
    ``steps``, ``episode_metrics`` of the ended episode) with the fresh line's state,
    observation and next ``reset_key``: brax's auto-reset convention, but with a
    new scenario each episode instead of a replayed first state. With
    ``one_at_a_time``, the lines run one after another (:class:`MapWrapper`).
    """

    def __init__(self, line_env: PacklineEnv, one_at_a_time: bool = False):
        super().__init__((MapWrapper if one_at_a_time else VmapWrapper)(line_env))

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """One step of every line (action float32 [N, 1]), then the fresh resets."""
        nstate = self.env.step(state, action)
        done = nstate.done > 0
        carried = (nstate.pipeline_state, nstate.obs, nstate.info["reset_key"])

        def fresh(_):
            new = self.env.reset(nstate.info["reset_key"])
            return select_lines(done, (new.pipeline_state, new.obs, new.info["reset_key"]), carried)

        line, obs, key = jax.lax.cond(jnp.any(done), fresh, lambda _: carried, None)
        return nstate.replace(pipeline_state=line, obs=obs, info=dict(nstate.info, reset_key=key))


def wrap_for_training(
    line_env: PacklineEnv,
    episode_length: int | None = None,
    action_repeat: int = 1,
    randomization_fn=None,
    one_at_a_time: bool = False,
) -> FreshResetWrapper:
    """The batched, fresh-resetting env for ``ppo.train(..., wrap_env=False)``.

    Also usable as brax's ``wrap_env_fn`` (same keywords). The episode length is the
    line's own (``params.episode_s``). ``one_at_a_time``: the lines one after another
    (:class:`MapWrapper`), not vmapped.

    Raises:
        ValueError: an ``episode_length`` other than the line's, ``action_repeat`` != 1
            or a ``randomization_fn`` (the line has no brax ``System`` to randomise).
    """
    if episode_length is not None and int(episode_length) != line_env.episode_length:
        raise ValueError(
            f"episode_length {episode_length} differs from the line's "
            f"{line_env.episode_length} steps (set episode_s in the params instead)"
        )
    if action_repeat != 1:
        raise ValueError(
            f"action_repeat must be 1 (one step is one control second), got {action_repeat}"
        )
    if randomization_fn is not None:
        raise ValueError("randomization_fn is not supported: the scenarios are drawn at reset")
    return FreshResetWrapper(line_env, one_at_a_time)
