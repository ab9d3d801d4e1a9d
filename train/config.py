"""PPO hyper-parameters and environment options, with argparse conversion.

`PPOConfig` is a frozen (hashable) dataclass: it is passed to the jitted update as a
static argument, so every field must be a hashable Python value.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from packline.machine import load_machine

# Environment options that a trained policy must be evaluated with.
ENV_OVERRIDE_KEYS = (
    "gamma_s", "delta_s", "obs_matching", "history", "inflow_window_s", "inflow_source",
)  # fmt: skip

# Options of the training lines alone: how often the randomised scenarios dip, pause and
# stop (traces ignore it) and the simulation tick (a policy runs at the evaluator's tick).
TRAINING_ONLY_KEYS = ("event_prob", "stop_prob", "dt")
# Options of the training scenarios added later (issue 27): passed to make_params only
# when set, so an env without them (and every default run) builds the params it did.
SCENARIO_OPTION_KEYS = ("stop_max_s", "both_stop_prob", "surge_lo", "surge_hi", "startup_prob")
# Reward weights added later, passed to make_params only when set (as above).
LATE_REWARD_KEYS = ("mu_accel",)
# Observation options added later: passed to make_params, and part of what a policy is
# evaluated with (`env_overrides`), only when set (every earlier file is without them).
LATE_ENV_KEYS = ("obs_imbalance",)
# Reward weights of the training environment (they do not change evaluation metrics).
REWARD_KEYS = ("mu_prod", "mu_box", "mu_partial", "zeta")

# Short command-line spellings for some fields (the rest use --field-name).
_FLAG_ALIASES = {
    "gamma_s": "--gamma",
    "delta_s": "--delta",
    "total_env_steps": "--total-steps",
}

# Options added after policies were shipped, at the value a file written before them
# meant (their first default): left out of `to_dict` at that value, so a file without
# them reads back as what it was trained with (`from_dict`) even after a default moves.
_LATE_DEFAULTS = {
    "actor_state": False,
    "stop_max_s": 8.0,
    "both_stop_prob": 0.0,
    "surge_lo": 0.0,
    "surge_hi": 0.0,
    "startup_prob": 0.0,
    "train_traces": "",
    "trace_fraction": 0.0,
    "mu_accel": 0.0,
    "prior_frames": 1,
    "machine": "reference",
    "env_one_at_a_time": False,
    "obs_imbalance": False,
    "prior_kp": 0.0,
    "prior_ref": 56.0,
}
# gamma_s and delta_s at this value mean the machine file's delays (resolved when the
# config is made; a config always holds the numbers it trains with).
MACHINE_DELAY = -1.0
_MACHINE_DELAY_KEYS = ("gamma_s", "delta_s")
# What a config written before an option existed meant by its absence: policies trained
# before the infeed counter read the vision's detections. (The scenario options of
# _LATE_DEFAULTS need no entry: their defaults are what the generator did before them,
# stoppages of 2-8 s caught up at the minimum headway, no both-lane stop, no start-up,
# no recording.)
_LEGACY_VALUES = {"inflow_source": "vision"}

_HELP = {
    "machine": "the machine file the lines are built from: a shipped name (reference, tray, "
    "wide, tall) or a TOML file (docs/machines.md)",
    "gamma_s": "control delay gamma [s] (default: the machine file's; 1 on the reference)",
    "delta_s": "planned delay delta [s] (default: the machine file's; 8 on the reference)",
    "obs_matching": "feed back the observation predicted for k + gamma + delta",
    "history": "steps of feature history in the observation",
    "inflow_window_s": "window of the observation's inflow feature [s] (the spec: 10)",
    "episode_s": "episode length [simulated s]",
    "dt": "simulation tick of the training lines [s]; a policy is evaluated at the "
    "evaluator's tick (eval.run --dt, 0.05 by default), so a coarser training tick trades "
    "fidelity for speed",
    "inflow_source": "what the observation's inflow features count: counter (the infeed "
    "counter, 8 s ahead of the vision; the spec) or vision (the detections, the paper's "
    "literal features; an ablation)",
    "event_prob": "probability of each of the randomised scenario's dip and short-gap "
    "slots (8 per lane and kind; 0.5: about 4 gaps of 1-2 s per lane per 1800-s episode)",
    "stop_prob": "probability of each of the randomised scenario's stoppage slots (8 per "
    "lane per episode; stoppages of 2 s to --stop-max-s followed by a catch-up surge; 0: "
    "none, the judged kind; 0.125: about one per lane per episode)",
    "stop_max_s": "longest randomised stoppage [s] (the stop set's: up to 20)",
    "both_stop_prob": "probability that a stoppage of lane 0 stops both lanes (lane 1 as "
    "long, up to 5 s apart)",
    "surge_lo": "slowest catch-up surge after a stoppage, x the lane's rate (the stop set: "
    "1.2; 0 with --surge-hi 0: at the minimum headway, as before)",
    "surge_hi": "fastest catch-up surge, x the lane's rate (never under the minimum headway)",
    "startup_prob": "probability of a start-up episode: an empty line (no product on the "
    "belts or the infeed, the box belt at rest or at nominal speed), the inflow ramping "
    "from zero over 30-60 s",
    "train_traces": "folder of the user's own recordings (CSV time_s,lane) whose windows "
    "some episodes replay exactly (never the shipped validation or stop traces: refused)",
    "trace_fraction": "fraction of the episodes drawn from windows of --train-traces",
    "mu_prod": "reward weight of a lost product",
    "mu_box": "reward weight of a lost empty box",
    "mu_partial": "reward weight of a lost partly filled box",
    "zeta": "reward weight of |v_B[k] - v_B[k-1]| [per m/s]",
    "mu_accel": "reward weight of a command change beyond a_max x dk, per m/s over it (a "
    "hinge that sees the acceleration limit, which the zeta term does not; not the spec's "
    "reward: 0)",
    "seed": "PRNG seed (same seed -> same metrics on CPU)",
    "num_envs": "parallel lines",
    "env_one_at_a_time": "the rollout steps each line in the one-line program (a lax.map: "
    "single-kernel ticks with idle stages skipped; faster) where it vmaps them; the policy "
    "stays batched. The default since 2026-12-25; a rare tick rounds otherwise than "
    "vmapped (measured: one line in 256 booked otherwise at step 486), so the same seed "
    "trains another file with --no-env-one-at-a-time",
    "rollout_len": "env steps per line per update",
    "num_minibatches": "minibatches per epoch",
    "update_epochs": "PPO epochs per update",
    "lr": "initial Adam learning rate",
    "lr_end_frac": "final learning rate as a fraction of --lr (linear decay)",
    "adam_eps": "Adam epsilon",
    "total_env_steps": "total env steps (all lines together)",
    "gae_lambda": "GAE lambda",
    "discount": "discount factor",
    "clip_eps": "PPO clipping epsilon",
    "vf_coef": "value loss coefficient",
    "ent_coef": "entropy bonus coefficient",
    "max_grad_norm": "global gradient-norm clip",
    "hidden_sizes": "hidden layer widths (shared by actor and critic MLPs)",
    "privileged_critic": "the critic also sees the env's critic_extra features (packline: "
    "the hidden line and the scenario's next 20 s of inflow); the policy does not (but see "
    "--actor-state)",
    "actor_state": "the actor also reads the env's actor_extra features after the "
    "observation (packline: the hidden line, box fills, products, robot queues, commands "
    "in flight; never the future); a diagnostic, not the spec's observation; needs "
    "--privileged-critic",
    "ff_prior": "the actor's mean is the env's feed_forward_action of the observation "
    "(packline: the matched speed of the measured inflow) plus the MLP's output",
    "obs_imbalance": "each observation frame ends with the box slots' balance (usable free "
    "slots against the products known for them, packline.slot_balance; what counterff:fb "
    "feeds back on): not the spec's observation (the default since 2026-12-25; a plant "
    "publishes it with python -m packline.deploy plant --obs-imbalance)",
    "prior_kp": "with --ff-prior and --obs-imbalance: the prior is counterff:fb's speed, the "
    "matched speed less prior_kp x (balance - prior_ref) x a slot's pitch (1/s; 0: the "
    "matched speed alone, as before 2026-12-25; give 0 with --no-obs-imbalance)",
    "prior_ref": "the slot balance the prior's feedback holds (products; counterff:fb's "
    "preset: 56)",
    "prior_frames": "with --ff-prior: the prior's inflow is averaged over this many newest "
    "frames of the observation's history (1: the newest frame alone)",
    "init_log_std": "initial log std of the Gaussian policy",
    "reward_scale": "multiply rewards by this before learning",
    "normalize_obs": "running mean/var observation normalisation",
    "normalize_advantages": "normalise advantages over the batch",
    "normalize_rewards": "divide rewards by the running std of the discounted return",
    "clip_per_network": "clip the actor's and the critic's gradient norms separately",
    "obs_clip": "clip normalised observations to +-this",
    "log_every": "updates per progress/metrics row",
    "checkpoint_every": "updates between checkpoints (0: only at the end)",
    "keep_checkpoints": "checkpoints kept on disk",
}


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Every PPO hyper-parameter plus the environment options.

    Attributes:
        machine: the machine file (a shipped name or a path) of the training lines;
            the reference by default (a late option, left out of `to_dict` there).
        gamma_s, delta_s, obs_matching, history, inflow_window_s, episode_s:
            environment options, passed to `env.make_params`; the delays default to
            the machine file's (``MACHINE_DELAY`` resolves to them).
        mu_prod, mu_box, mu_partial, zeta, mu_accel: reward weights of the training line
            (mu_accel, a hinge on the acceleration limit, is not the spec's: 0 by default).
        inflow_source: what the inflow features count, "counter" or "vision".
        event_prob: how often the randomised training scenarios dip and pause.
        stop_prob: how often they stop (with a catch-up); 0 by default.
        stop_max_s, both_stop_prob, surge_lo, surge_hi, startup_prob: the
            stoppages' longest length, how often both lanes stop, the catch-up
            surges' rates and how often an episode is a start-up from an empty line
            (``ScenarioParams``); at their defaults, what the generator did before.
        train_traces, trace_fraction: a folder of the user's own recordings and the
            fraction of episodes that replay windows of them (``train.recordings``).
        (These seven are late options: left out of `to_dict` at their defaults.)
        dt: simulation tick of the training lines (not an evaluation option).
        seed: PRNG seed.
        num_envs: parallel environments N.
        env_one_at_a_time: the rollout's env steps each line in the one-line program
            (``train.rollout.step_lines``), not vmapped: faster, and the same bits on
            most steps but not all (a late option, left out of `to_dict` when off; on
            by default since 2026-12-25).
        rollout_len: time steps T per environment per update (batch = N * T).
        num_minibatches, update_epochs: SGD structure of one update.
        lr, lr_end_frac, adam_eps: Adam with a linear decay from lr to
            lr * lr_end_frac over all SGD steps.
        total_env_steps: training length in env steps summed over environments.
        gae_lambda, discount, clip_eps, vf_coef, ent_coef, max_grad_norm: PPO.
        hidden_sizes: MLP widths of the actor and of the critic.
        privileged_critic: asymmetric actor-critic: the critic's input is the
            observation followed by the env's `critic_extra(state, params)`
            (training only; the policy acts on the observation alone).
        actor_state: the actor's input is the observation followed by the env's
            `actor_extra(state, params)`, which must be the first features of
            `critic_extra` (needs `privileged_critic`); the policy then needs the
            line's hidden state to act. A diagnostic of what the observation
            leaves out, off by default (and then left out of `to_dict`, so the
            files of runs made before it existed stay byte for byte the same).
        ff_prior: residual policy: the Gaussian is over the action minus the
            env's `feed_forward_action(raw obs, params)`, so the untrained actor
            (mean near 0) starts as that feed-forward; the env receives
            clip(prior + sample, -1, 1).
        prior_frames: the prior's inflow is the mean of the newest ``prior_frames``
            frames of the observation's history (5 by default since 2026-12-22; a late
            option, left out of `to_dict` at 1, the newest frame alone).
        obs_imbalance: each frame ends with the box slots' balance
            (``EnvConfig.obs_imbalance``; on by default since 2026-12-25, a late
            option left out of `to_dict` when off).
        prior_kp, prior_ref: with ``ff_prior`` and ``obs_imbalance``, the prior is
            ``counterff:fb``'s speed without its filter: the matched speed less
            ``prior_kp x (balance - prior_ref)`` slots' pitch (late options; 0: off;
            0.005 and 56 by default since 2026-12-25; with ``ff_prior`` off, no prior).
        init_log_std: initial state-independent log std of the policy.
        reward_scale: reward multiplier applied before GAE.
        normalize_rewards: divide (scaled) rewards by the running std of the
            per-line discounted return (as SB3's VecNormalize) before GAE.
        clip_per_network: apply max_grad_norm to the actor (with log std) and to
            the critic separately, so a large value loss cannot starve the actor.
        normalize_obs, obs_clip: running observation normalisation.
        normalize_advantages: normalise advantages over the batch.
        log_every, checkpoint_every, keep_checkpoints: driver bookkeeping.
    """

    # Environment options.
    machine: str = "reference"
    gamma_s: float = MACHINE_DELAY
    delta_s: float = MACHINE_DELAY
    obs_matching: bool = True
    history: int = 30
    inflow_window_s: float = 10.0
    inflow_source: str = "counter"
    episode_s: float = 1800.0
    event_prob: float = 0.5
    # The scenario mix of the default policy (2026-12-22, results/stops_study.md, recipe
    # G): stops and start-ups in training. Its reward since 2026-12-25 (issue 40's tenth
    # attempt, docs/results.md): an empty box weighing 7 lost products, a partly filled
    # one 20, and a speed change twice the paper's.
    stop_prob: float = 0.25
    stop_max_s: float = 20.0
    both_stop_prob: float = 0.25
    surge_lo: float = 1.2
    surge_hi: float = 1.5
    startup_prob: float = 0.1
    train_traces: str = ""
    trace_fraction: float = 0.0
    dt: float = 0.05
    mu_prod: float = 1.0
    mu_box: float = 7.0
    mu_partial: float = 20.0
    zeta: float = 10.0
    mu_accel: float = 0.0
    # Run.
    seed: int = 0
    num_envs: int = 256
    env_one_at_a_time: bool = True
    rollout_len: int = 64
    num_minibatches: int = 8
    update_epochs: int = 4
    total_env_steps: int = 20_000_000
    # Optimiser.
    lr: float = 3e-4
    lr_end_frac: float = 0.0
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.5
    # PPO.
    gae_lambda: float = 0.95
    discount: float = 0.99
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    # Networks.
    hidden_sizes: tuple[int, ...] = (64, 64)
    init_log_std: float = -2.0
    privileged_critic: bool = True
    actor_state: bool = False
    ff_prior: bool = True
    prior_frames: int = 5
    # Since 2026-12-25 (issue 40): the frame ends with the slot balance and the prior is
    # counterff:fb's target, trained 20 M steps one line at a time.
    obs_imbalance: bool = True
    prior_kp: float = 0.005
    prior_ref: float = 56.0
    # Pre-processing.
    reward_scale: float = 1.0
    normalize_rewards: bool = True
    clip_per_network: bool = True
    normalize_obs: bool = True
    obs_clip: float = 10.0
    normalize_advantages: bool = True
    # Driver.
    log_every: int = 5
    checkpoint_every: int = 50
    keep_checkpoints: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if MACHINE_DELAY in (self.gamma_s, self.delta_s):
            m = load_machine(self.machine)
            for key in _MACHINE_DELAY_KEYS:
                if getattr(self, key) == MACHINE_DELAY:
                    object.__setattr__(self, key, float(getattr(m, key)))
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_envs * rollout_len = {self.batch_size} is not divisible by "
                f"num_minibatches = {self.num_minibatches}"
            )
        if self.actor_state and not self.privileged_critic:
            raise ValueError("actor_state needs privileged_critic (the actor reads its prefix)")
        if self.inflow_source not in ("counter", "vision"):
            raise ValueError(f"inflow_source must be counter or vision, got {self.inflow_source!r}")
        if not 0.0 <= self.trace_fraction <= 1.0:
            raise ValueError(f"trace_fraction must be in [0, 1], got {self.trace_fraction}")
        if bool(self.train_traces) != (self.trace_fraction > 0):
            raise ValueError(
                "--train-traces DIR and --trace-fraction F (0 < F <= 1) go together, got "
                f"train_traces={self.train_traces!r}, trace_fraction={self.trace_fraction}"
            )
        if self.prior_frames < 1 or (self.ff_prior and self.prior_frames > self.history):
            raise ValueError(
                f"prior_frames must be in [1, history={self.history}], got "
                f"{self.prior_frames} (--prior-frames: the frames the ff_prior averages)"
            )
        if self.ff_prior and self.prior_kp != 0.0 and not self.obs_imbalance:
            raise ValueError(
                f"prior_kp={self.prior_kp} needs obs_imbalance (the prior's feedback reads "
                "the observation's slot balance): give --prior-kp 0 with --no-obs-imbalance"
            )
        for name in ("num_envs", "rollout_len", "num_minibatches", "update_epochs", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def batch_size(self) -> int:
        """Transitions per update, num_envs * rollout_len."""
        return self.num_envs * self.rollout_len

    @property
    def minibatch_size(self) -> int:
        """Transitions per minibatch."""
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        """Updates in the whole run (at least one)."""
        return max(1, self.total_env_steps // self.batch_size)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for `env.make_params`."""
        keys = (*ENV_OVERRIDE_KEYS, *REWARD_KEYS, *TRAINING_ONLY_KEYS, "episode_s")
        out = {k: getattr(self, k) for k in keys}
        for k in (*SCENARIO_OPTION_KEYS, *LATE_REWARD_KEYS, *LATE_ENV_KEYS, "machine"):
            if getattr(self, k) != _LATE_DEFAULTS[k]:
                out[k] = getattr(self, k)
        return out

    @property
    def env_overrides(self) -> dict[str, Any]:
        """The environment options a trained policy must be evaluated with (the late
        ones only when set)."""
        out = {k: getattr(self, k) for k in ENV_OVERRIDE_KEYS}
        out.update({k: getattr(self, k) for k in LATE_ENV_KEYS if getattr(self, k)})
        return out

    def replace(self, **changes: Any) -> PPOConfig:
        """Returns a copy with `changes` applied (validated).

        A new ``machine`` brings its own delays unless ``changes`` gives them.
        """
        if "machine" in changes and changes["machine"] != self.machine:
            for key in _MACHINE_DELAY_KEYS:
                changes.setdefault(key, MACHINE_DELAY)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict of all fields (the late options only if set)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        for name, default in _LATE_DEFAULTS.items():
            if d[name] == default:
                del d[name]
        return d

    def to_json(self) -> str:
        """Sorted JSON string of `to_dict`."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PPOConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError.

        A field missing from ``d`` takes its default, except an option added later
        (``_LATE_DEFAULTS``, which `to_dict` leaves out at that value), which takes the
        value a file written before it meant, and an option that changed meaning when
        it was added (``_LEGACY_VALUES``): a config written before the infeed counter
        trained on the vision's detections.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        d = {**_LATE_DEFAULTS, **_LEGACY_VALUES, **d}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown PPOConfig fields: {unknown}")
        return cls(**d)


def _flag(name: str) -> str:
    return _FLAG_ALIASES.get(name, "--" + name.replace("_", "-"))


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """Adds one flag per `PPOConfig` field; every default is None (= not given).

    Booleans get `--x/--no-x`; `hidden_sizes` takes several ints.
    """
    group = parser.add_argument_group("PPO / environment options")
    for field in dataclasses.fields(PPOConfig):
        flags = [_flag(field.name)]
        if field.name in _FLAG_ALIASES:
            flags.append("--" + field.name.replace("_", "-"))
        kwargs: dict[str, Any] = {
            "dest": field.name,
            "default": None,
            "help": f"{_HELP.get(field.name, field.name)} (default {field.default})",
        }
        if isinstance(field.default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        elif isinstance(field.default, tuple):
            kwargs.update(nargs="+", type=int, metavar="N")
        else:
            kwargs["type"] = type(field.default)
        if field.name in _MACHINE_DELAY_KEYS:
            kwargs["help"] = _HELP[field.name]
        group.add_argument(*flags, **kwargs)


def config_from_args(args: argparse.Namespace, base: PPOConfig | None = None) -> PPOConfig:
    """Builds a config from `base` (default: defaults) and the flags given.

    Args:
        args: namespace from a parser extended by `add_config_args`.
        base: config whose values are kept for flags not given.

    Returns:
        The merged `PPOConfig`.
    """
    base = base or PPOConfig()
    changes = {}
    for field in dataclasses.fields(PPOConfig):
        value = getattr(args, field.name, None)
        if value is not None:
            changes[field.name] = tuple(value) if field.name == "hidden_sizes" else value
    return base.replace(**changes)
