"""The line as a Gymnasium environment: one line per env, numpy in and out.

:class:`PacklineGymEnv` wraps the pure functions of :mod:`packline.env` (``reset``,
``step``, ``obs_dim``) for libraries that speak Gymnasium (Stable-Baselines3 and
the like). ``reset`` and ``step`` are jitted once per process and static
configuration (the module-level ``jax.jit`` caches them by the shapes and the static
``EnvConfig`` of ``params``), so many instances with the same configuration share
one compilation and no call retraces.

Importing this module registers the id ``packline/Line-v0``, so
``gymnasium.make("packline.wrappers.gym_env:packline/Line-v0", episode_s=120)`` works
without an import of its own. ``import packline`` does not import gymnasium (it is
in the optional ``peers`` extra).

Observation bounds: every feature of ``packline.observation`` is mapped to
[-1, 1] for the values the spec's ranges allow, and the space is [-1, 1] on the
defaults. Two features can exceed it, and the space then carries their true
bounds (:func:`observation_bounds`): the inflow of a lane (a replayed trace may
hold more products in the inflow window than ``inflow_hi`` per minute; the
generator's minimum headway bounds the randomised inflow, 180/min against 200 on
the defaults), and the speeds (the warm-up's matched speed, or a set
``warm_speed``, may lie outside [v_min, v_max]).
"""

from __future__ import annotations

import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from packline import env
from packline import trace_scenario as ts
from packline.config import EnvParams, matched_speed, validate

__all__ = ["ENV_ID", "PacklineGymEnv", "observation_bounds"]

ENV_ID = "packline/Line-v0"

# One compilation per static configuration and shapes, shared by every instance.
_RESET = jax.jit(env.reset)
_STEP = jax.jit(env.step)


def _generated_max(ticks: int, params: EnvParams) -> int:
    """Most products one lane's generator can emit in ``ticks`` consecutive ticks.

    Consecutive products are at least ``product_headway_s`` apart in exact time and
    the tick of each is its exact time rounded down, so n products span more than
    (n - 1) h / dt ticks: n <= ceil(ticks dt / h). At most one a tick either way.
    """
    if ticks <= 0:
        return 0
    spacing = float(params.product_headway_s) / params.cfg.dt
    return min(ticks, math.ceil(ticks / spacing * (1.0 + 1e-4)))


def _trace_max(lane_ticks: np.ndarray, window: int, params: EnvParams) -> int:
    """Most products of one lane in any window of ``window`` ticks of a replay.

    Windows inside the trace count the trace; a window across t = 0 counts the
    generated warm-up before it plus the trace's first ticks.
    """
    t = np.sort(np.asarray(lane_ticks, np.int64))
    inside = int(np.max(np.searchsorted(t, t + window, "left") - np.arange(t.size), initial=0))
    split = np.arange(1, window)
    across = [_generated_max(int(s), params) for s in split]
    head = np.searchsorted(t, window - split, "left")
    return max(inside, int(np.max(np.asarray(across) + head, initial=0)))


def _inflow_high(params: EnvParams) -> float:
    """Largest inflow feature value (a lane's count over the window, normalised)."""
    cfg = params.cfg
    window = cfg.inflow_steps * cfg.ticks_per_step
    most = _generated_max(window, params)
    scen = params.scenario
    if bool(scen.use_trace):
        ticks = np.asarray(scen.trace_ticks)
        for lane in range(cfg.n_lanes):
            n = int(scen.trace_len[lane])
            most = max(most, _trace_max(ticks[lane, :n], window, params))
    rate = most * 60.0 / cfg.inflow_window_s
    return 2.0 * rate / float(params.inflow_hi) - 1.0


def _warm_speeds(params: EnvParams) -> tuple[float, float]:
    """Range of the warm-up's box belt speed (the commands in flight at t = 0)."""
    if float(params.warm_speed) >= 0:
        return float(params.warm_speed), float(params.warm_speed)
    scen = params.scenario
    if bool(scen.use_trace):
        v = float(matched_speed(jnp.sum(scen.warm_rate), params))
        return v, v
    lo, hi = 0.05, 0.95 / float(params.product_headway_s)  # scenarios.rate_at's clip
    n = params.cfg.n_lanes
    return float(matched_speed(n * lo, params)), float(matched_speed(n * hi, params))


def observation_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """True bounds of the flat observation, [-1, 1] widened where a feature can exceed
    (the slot balance of ``cfg.obs_imbalance``, not mapped, has none).

    Args:
        params: machine parameters (a replayed trace included).

    Returns:
        (low, high): float32 [obs_dim] each, oldest frame first like the observation.
    """
    n_feat, n_lanes = params.cfg.n_features, params.cfg.n_lanes
    low = -np.ones(n_feat, np.float64)
    high = np.ones(n_feat, np.float64)
    v_min, v_max = float(params.v_min), float(params.v_max)
    span = max(v_max, v_min + 1e-6) - v_min
    w_lo, w_hi = _warm_speeds(params)
    low[0:2] = min(-1.0, 2.0 * (w_lo - v_min) / span - 1.0)
    high[0:2] = max(1.0, 2.0 * (w_hi - v_min) / span - 1.0)
    high[2 : 2 + n_lanes] = max(1.0, _inflow_high(params))
    if params.cfg.obs_imbalance:  # the slot balance in boxes: not mapped, unbounded
        low[-1], high[-1] = -np.inf, np.inf
    tile = (params.cfg.history,)
    return np.tile(low, tile).astype(np.float32), np.tile(high, tile).astype(np.float32)


def _with_trace(params: EnvParams, trace) -> EnvParams:
    """``params`` replaying ``trace`` (as ``eval.replay.trace_params`` builds them).

    The padded length per lane is ``cfg.trace_capacity`` when the trace fits in it
    (envs of one configuration then share one compilation), else the next multiple
    of 512 that holds it.
    """
    lanes = range(params.cfg.n_lanes)
    longest = max(int(np.sum(np.asarray(trace.lanes) == lane)) for lane in lanes)
    capacity = params.cfg.trace_capacity if params.cfg.trace_capacity >= longest else None
    scen, cfg = ts.trace_scenario(trace.times_s, trace.lanes, params.cfg, trace.path, capacity)
    params = params.replace(cfg=cfg, scenario=scen)
    validate(params)
    return params


def _numpy_value(v: np.ndarray):
    """A numpy scalar (None for NaN, as ``eval.replay.to_python``), or a fresh array copy."""
    if v.ndim:
        return v.copy()
    return None if v.dtype.kind == "f" and np.isnan(v) else v[()]


def _numpy_info(info: dict) -> dict:
    """The env's info as numpy: 0-d values as numpy scalars, arrays as fresh copies.

    An undefined value (``performance_pct`` before any product's fate is decided is
    NaN in the env) is None, so that equal episodes give equal infos.
    """
    return {k: _numpy_value(v) for k, v in info.items()}


class PacklineGymEnv(gym.Env):
    """One packaging line as a ``gymnasium.Env`` (numpy observations and actions).

    Observation: float32 [obs_dim] (``cfg.history`` frames of 10 features, oldest
    first; the spec's matched observation unless ``obs_matching`` is off). Action:
    float32 [1] in [-1, 1], mapped linearly to [v_min, v_max]; an action outside it
    is clipped by the env and counted.
    ``terminated`` is always False; ``truncated`` comes at ``episode_s``. Each reset
    draws a fresh randomised scenario (or replays the fixed trace) from a JAX key
    drawn with ``self.np_random``: the same seed gives the same episode.

    Attributes:
        params: the machine's :class:`~packline.config.EnvParams`.
        state: the :class:`~packline.env.EnvState` now (None before the first reset).
        key: the JAX key of the current episode (uint32 [2]).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        params: EnvParams | None = None,
        *,
        trace=None,
        episode_s: float | None = None,
        render_mode: str | None = None,
        **overrides,
    ):
        """Build the env.

        Args:
            params: machine parameters; default ``env.make_params(**overrides)``.
            trace: a :class:`packline.traces.Trace` replayed on every reset instead of
                randomised scenarios; its episode is the trace's replay length unless
                ``episode_s`` is given.
            episode_s: episode length in simulated seconds (truncation); default the
                params' (1800 s) or the trace's.
            render_mode: only None (the line has no renderer).
            **overrides: keyword overrides for ``env.make_params`` (not with ``params``).

        Raises:
            ValueError: for overrides together with ``params``, a bad ``episode_s`` or
                ``render_mode``, or parameters the machine cannot run with.
        """
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (no renderer), got {render_mode!r}")
        if params is not None and overrides:
            raise ValueError(f"give params or make_params overrides, not both: {sorted(overrides)}")
        if params is not None and not isinstance(params, EnvParams):
            raise ValueError(f"params must be an EnvParams, got {type(params).__name__}")
        params = env.make_params(**overrides) if params is None else params
        if trace is not None:
            params = _with_trace(params, trace)
            if episode_s is None:
                episode_s = ts.replay_steps(trace.times_s, params.cfg) * params.cfg.control_s
        if episode_s is not None:
            if not (math.isfinite(episode_s) and episode_s >= params.cfg.control_s):
                raise ValueError(
                    f"episode_s must be at least one control step ({params.cfg.control_s} s), "
                    f"got {episode_s}"
                )
            params = params.replace(episode_s=jnp.float32(episode_s))
        self.params = params
        self.render_mode = None
        low, high = observation_bounds(params)
        self.observation_space = spaces.Box(low, high, (env.obs_dim(params),), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.state = None
        self.key = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode on a warm line: a new scenario from ``self.np_random``.

        Returns:
            (obs float32 [obs_dim], info {"episode_step": 0}).

        Raises:
            ValueError: for any option (none is supported).
        """
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset takes no options, got {sorted(options)}")
        self.key = jnp.asarray(self.np_random.integers(0, 2**32, size=2, dtype=np.uint32))
        self.state = _RESET(self.key, self.params)
        obs = np.array(jax.device_get(env.observe(self.state, self.params)), np.float32)
        return obs, {"episode_step": np.int32(0)}

    def step(self, action):
        """One control second with ``action`` (float32 [1] in [-1, 1]).

        Returns:
            (obs float32 [obs_dim], reward float, terminated False, truncated bool,
            info: the env's info as numpy scalars (lost products, boxes, performance;
            None where the env's value is NaN)).

        Raises:
            RuntimeError: before the first reset.
            ValueError: for an action that is not numeric of shape (1,).
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        try:
            a = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as e:
            raise ValueError(f"action must be numeric of shape (1,), got {action!r}") from e
        if a.shape != (1,):
            raise ValueError(f"action must have shape (1,), got shape {a.shape}")
        self.state, obs, reward, _, truncated, info = _STEP(self.state, a[0], self.params)
        obs, reward, truncated, info = jax.device_get((obs, reward, truncated, info))
        return np.array(obs, np.float32), float(reward), False, bool(truncated), _numpy_info(info)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="packline.wrappers.gym_env:PacklineGymEnv")
