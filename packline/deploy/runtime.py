"""A shipped policy acted on with numpy alone: the controller a machine can host.

Reads a policy file of ``train.policy`` (format ``packline.policy``, version 1: one
msgpack map written by ``flax.serialization.to_bytes``, arrays as msgpack ext type 1)
with ``msgpack`` and ``numpy``, and computes ``Policy.act``'s deterministic action
from a raw observation in float32:

1. the normaliser on the actor's first ``actor_dim`` statistics,
   ``clip((obs - mean) / sqrt(m2 / count + 1e-8), -obs_clip, obs_clip)``;
2. the actor MLP (``Dense_i``: ``tanh(x @ kernel + bias)``, the last one linear);
3. with ``ff_prior``, plus the feed-forward action of the raw observation (the
   matched speed of the newest frame's inflow features, one a lane, held to
   [v_min, v_max]);
4. clipped to [-1, 1].

A frame has 8 features and one inflow feature per lane (:func:`feature_names`): 10 on
the reference line's two lanes, 9 on a one-lane tray packer. A policy acts on the
layout it was trained on (its file's machine record; a file without one is the
reference's): :meth:`PolicyRuntime.check_layout` refuses a plant of another layout with
the difference, and the prior refuses constants of another lane or layer count.

Importing this module loads neither jax, flax, ``train`` nor ``eval`` (the machine
files are read with :mod:`packline.machine`, standard library only). A policy
whose actor reads the simulator's hidden state (``actor_state``) is refused: no
machine publishes it. The machine's constants the prior needs come in a
:class:`PriorConstants` (``packline.deploy.spec.prior_constants`` builds them from
``EnvParams``); :meth:`PolicyRuntime.check_spec` compares a plant's observation spec
(``packline.deploy.spec.observation_spec``) with what the policy was trained on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import msgpack
import numpy as np

from packline.machine import DEFAULT_MACHINE, MachineError, compare_layouts, load_machine

FORMAT = "packline.policy"  # train.policy.FORMAT
FORMAT_VERSION = 1  # train.policy.FORMAT_VERSION
N_FEATURES = 10  # packline.config.N_FEATURES: the reference line's frame (two lanes)
FRAME_FIXED = 8  # packline.config.FRAME_FIXED: features of a frame besides the lanes'
REFERENCE_LANES, REFERENCE_LAYERS = 2, 2  # the reference line's (a spec before machines)
# The frame of packline.observation.frame, in order; each mapped to [-1, 1] by
# 2 (x - lo) / (hi - lo) - 1 (the flags as they are, 0 or 1). Matched observation: the
# speeds are the commands executing at k + gamma + delta and one step before, and the
# distances are predicted for then; plain: the line at k. Between the speeds and the
# distances, one inflow feature per lane (feature_names).
_HEAD = (
    "box_belt_speed",  # m/s
    "box_belt_speed_prev",  # m/s, one control step earlier
)
_TAIL = (
    "empty_box_to_checkout",  # m, the closest empty box (+1 when there is none)
    "product1_to_checkout",  # m, the most downstream unassigned product (+1: none)
    "product2_to_checkout",  # m, the second one (+1: none)
    "empty_box_present",  # 0 or 1
    "product1_present",  # 0 or 1
    "product2_present",  # 0 or 1
)


def feature_names(n_lanes: int, slot_balance: bool = False) -> tuple[str, ...]:
    """The names of one frame's features on a line of ``n_lanes`` lanes, in order.

    ``inflow_laneL`` is lane L's products/min over the inflow window (at the counter
    or the vision), lane 0 first. With ``slot_balance`` (a policy trained with
    ``obs_imbalance``) the frame ends with ``slot_balance``: the box slots' balance at k
    (``packline.slot_balance.imbalance``) over one box's slots, not mapped.
    """
    if isinstance(n_lanes, bool) or not isinstance(n_lanes, int) or n_lanes < 1:
        raise ValueError(f"n_lanes must be a whole number >= 1, got {n_lanes!r}")
    lanes = (f"inflow_lane{lane}" for lane in range(n_lanes))
    return (*_HEAD, *lanes, *_TAIL, *(("slot_balance",) if slot_balance else ()))


FEATURE_NAMES = feature_names(REFERENCE_LANES)  # the reference line's frame
# The trainer never sets EnvConfig.control_s: every policy acts once per 1.0 s.
TRAINED_CONTROL_S = 1.0
# PPOConfig's fields (train/config.py) and, for those read here, what a file without the
# field means (PPOConfig.from_dict: the default, or a late option's first value); a
# config with another field is refused (its meaning is unknown to this runtime).
_CONFIG_FIELDS = frozenset(
    "machine gamma_s delta_s obs_matching history inflow_window_s inflow_source episode_s dt "
    "event_prob stop_prob mu_prod mu_box mu_partial zeta seed num_envs rollout_len "
    "num_minibatches update_epochs total_env_steps lr lr_end_frac adam_eps max_grad_norm "
    "gae_lambda discount clip_eps vf_coef ent_coef hidden_sizes init_log_std "
    "privileged_critic actor_state ff_prior reward_scale normalize_rewards "
    "clip_per_network normalize_obs obs_clip normalize_advantages log_every "
    "checkpoint_every keep_checkpoints stop_max_s both_stop_prob surge_lo surge_hi "
    "startup_prob train_traces trace_fraction mu_accel prior_frames env_one_at_a_time "
    "obs_imbalance prior_kp prior_ref".split()
)
# The delays of a config without them are its machine file's (PPOConfig.MACHINE_DELAY).
_CONFIG_DEFAULTS = {
    "machine": DEFAULT_MACHINE,
    "obs_matching": True,
    "history": 30,
    "inflow_window_s": 10.0,
    "hidden_sizes": [64, 64],
    "actor_state": False,
    "ff_prior": True,
    "prior_frames": 1,
    "obs_imbalance": False,
    "prior_kp": 0.0,
    "prior_ref": 56.0,
    "normalize_obs": True,
    "obs_clip": 10.0,
}
# A config written before the infeed counter existed trained on the vision's detections
# (train.config._LEGACY_VALUES).
_LEGACY_VALUES = {"inflow_source": "vision"}
_ENV_KEYS = ("gamma_s", "delta_s", "obs_matching", "history", "inflow_window_s", "inflow_source")
_EXT_NDARRAY, _EXT_NPSCALAR = 1, 3  # flax.serialization._MsgpackExtType


@dataclasses.dataclass(frozen=True)
class PriorConstants:
    """The machine's numbers the feed-forward prior reads (``feed_forward_action``).

    Attributes:
        v_min: lowest box belt speed, m/s (action -1).
        v_max: highest box belt speed, m/s (action +1).
        inflow_hi: products/min that the inflow features map to +1 (0 maps to -1).
        box_pitch: m of box belt travel between boxes.
        slots_per_layer: product slots in one layer of a box.
        history: frames in the observation (the newest is the last).
        n_features: features per frame: 8 and one per lane (10 on the reference); None:
            derived from ``n_lanes``.
        n_lanes: product lanes (one inflow feature each, summed by the prior).
        n_layers: layers of a box (a box holds ``n_layers * slots_per_layer``).
        slot_balance: each frame ends with the slot balance (one feature more).
    """

    v_min: float
    v_max: float
    inflow_hi: float
    box_pitch: float
    slots_per_layer: int
    history: int
    n_features: int | None = None
    n_lanes: int = REFERENCE_LANES
    n_layers: int = REFERENCE_LAYERS
    slot_balance: bool = False

    def __post_init__(self):
        for name in ("v_min", "v_max", "inflow_hi", "box_pitch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"PriorConstants.{name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"PriorConstants.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not isinstance(self.slot_balance, bool):
            raise ValueError(
                f"PriorConstants.slot_balance must be a bool, got {self.slot_balance!r}"
            )
        fixed = FRAME_FIXED + int(self.slot_balance)
        if self.n_features is None:
            object.__setattr__(self, "n_features", fixed + self.n_lanes)
        for name in ("slots_per_layer", "history", "n_features", "n_lanes", "n_layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"PriorConstants.{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.v_min > self.v_max:
            raise ValueError(f"PriorConstants: v_min {self.v_min} exceeds v_max {self.v_max}")
        if self.inflow_hi <= 0 or self.box_pitch <= 0:
            raise ValueError("PriorConstants: inflow_hi and box_pitch must be positive")
        if self.n_features != fixed + self.n_lanes:
            balance = " and the slot balance" if self.slot_balance else ""
            raise ValueError(
                f"PriorConstants: n_features {self.n_features}, not {fixed + self.n_lanes} "
                f"({FRAME_FIXED} and one per lane of {self.n_lanes}{balance})"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every field (``slot_balance`` only when set: a frame
        without it is what every spec held before the option)."""
        d = dataclasses.asdict(self)
        if not self.slot_balance:
            del d["slot_balance"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PriorConstants:
        """Inverse of :meth:`to_dict`. ``n_lanes`` and ``n_layers`` may be absent (a
        spec published before machines: the reference line's two and two), and
        ``slot_balance`` (a spec published before it: none).

        Raises:
            ValueError: a key missing or unknown, or a value out of range.
        """
        if not isinstance(d, dict):
            raise ValueError(f"prior constants must be a dict, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        required = names - {"n_lanes", "n_layers", "slot_balance"}
        missing, extra = sorted(required - set(d)), sorted(set(d) - names)
        if missing or extra:
            raise ValueError(f"prior constants: missing keys {missing}, unknown keys {extra}")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class PriorF32:
    """:class:`PriorConstants` as the float32 numbers the prior computes with."""

    newest: int  # index of the newest frame's first feature
    history: int  # frames in the observation
    v_min: np.float32
    v_max: np.float32
    span: np.float32  # max(v_max - v_min, 1e-9)
    inflow_hi: np.float32
    slots_per_box: np.float32  # n_layers * slots_per_layer
    box_pitch: np.float32
    n_features: int = N_FEATURES  # features per frame
    n_lanes: int = REFERENCE_LANES  # inflow features, from index 2 of a frame
    slot_balance: bool = False  # a frame's last feature is the slot balance

    @classmethod
    def of(cls, c: PriorConstants) -> PriorF32:
        f = np.float32
        span = np.maximum(f(c.v_max) - f(c.v_min), f(1e-9))
        slots_per_box = f(float(c.n_layers)) * f(c.slots_per_layer)  # as config.matched_speed
        newest = (c.history - 1) * c.n_features
        return cls(
            newest, c.history, f(c.v_min), f(c.v_max), span, f(c.inflow_hi), slots_per_box,
            f(c.box_pitch), c.n_features, c.n_lanes, c.slot_balance,
        )  # fmt: skip


_ONE, _HALF, _TWO, _SIXTY = (np.float32(v) for v in (1.0, 0.5, 2.0, 60.0))


def _clip(x, lo, hi):
    """``jnp.clip``: min(max(x, lo), hi) of a float32 array or scalar (scalars kept fast)."""
    if isinstance(x, np.ndarray) and x.ndim:
        return np.minimum(np.maximum(x, lo), hi)
    return min(max(x, lo), hi)


def prior_action(
    obs: np.ndarray, c: PriorF32, frames: int = 1, kp: float = 0.0, ref: float = 56.0
) -> np.ndarray:
    """``packline.env.feed_forward_action`` in numpy float32, in its order of operations.

    Args:
        obs: float32 [..., D] raw observations.
        c: the machine's constants (:meth:`PriorF32.of`).
        frames: the policy's ``prior_frames``: the inflow is averaged over this many
            newest frames (1: the newest frame alone).
        kp, ref: the policy's ``prior_kp`` and ``prior_ref``: with ``kp`` the speed is
            less ``kp (balance - ref)`` slots' pitch, the balance the newest frame's
            last feature (``c.slot_balance`` needed).

    Returns:
        float32 [...] the action of the matched speed for the measured inflow.
    """
    if not 1 <= frames <= c.history:
        raise ValueError(f"prior frames must be in [1, history={c.history}], got {frames}")
    if kp and not c.slot_balance:
        raise ValueError("a prior with feedback (prior_kp) needs frames with the slot balance")
    framed = obs[..., : c.history * c.n_features].reshape(obs.shape[:-1] + (c.history, -1))
    mean = framed[..., c.history - frames :, 2 : 2 + c.n_lanes].mean(axis=-2, dtype=np.float32)
    total = (mean[..., 0] + _ONE) * _HALF * c.inflow_hi  # products/min, lane 0
    for lane in range(1, c.n_lanes):  # lane by lane, in jnp.sum's order
        total = total + (mean[..., lane] + _ONE) * _HALF * c.inflow_hi
    speed = total / _SIXTY / c.slots_per_box * c.box_pitch
    if kp:  # env.feed_forward_action's feedback, in its order
        balance = framed[..., -1, -1] * c.slots_per_box
        slow = np.float32(kp) * (balance - np.float32(ref)) * c.box_pitch / c.slots_per_box
        speed = speed - slow
    speed = _clip(speed, c.v_min, c.v_max)
    return _TWO * (speed - c.v_min) / c.span - _ONE


def _ext_hook(code: int, data: bytes):
    """flax.serialization's msgpack ext types: ndarray (1) and numpy scalar (3)."""
    if code not in (_EXT_NDARRAY, _EXT_NPSCALAR):
        raise ValueError(f"msgpack ext type {code} is not an array")
    shape, dtype_name, buffer = msgpack.unpackb(data, raw=True)
    name = dtype_name.decode("ascii")
    if name == "bfloat16":
        raise ValueError("bfloat16 arrays need jax (ml_dtypes) to read")
    arr = np.frombuffer(buffer, dtype=np.dtype(name)).reshape(shape, order="C")
    return arr if code == _EXT_NDARRAY else arr[()]


def _unchunk(tree):
    """Joins arrays that flax split into chunks (``__msgpack_chunked_array__``)."""
    if not isinstance(tree, dict):
        return tree
    if "__msgpack_chunked_array__" in tree:
        shape = tuple(tree["shape"][str(i)] for i in range(len(tree["shape"])))
        chunks = [tree["chunks"][str(i)] for i in range(len(tree["chunks"]))]
        return np.concatenate(chunks).reshape(shape)
    return {k: _unchunk(v) for k, v in tree.items()}


def read_payload(path: str) -> dict[str, Any]:
    """Reads a policy file's msgpack map and checks its format and version.

    Mirrors ``train.checkpoint.read_payload`` (same messages).

    Raises:
        ValueError: unreadable, another format, or another version.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ValueError(f"policy file {path!r}: {e.strerror}") from None
    try:
        payload = _unchunk(msgpack.unpackb(data, ext_hook=_ext_hook, raw=False))
    except Exception as e:  # msgpack raises several types on garbage
        raise ValueError(f"{path!r} is not a readable msgpack file ({e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path!r} is not a {FORMAT} file (format {got!r})")
    if payload.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{path!r} has format version {payload.get('version')!r}; this code reads "
            f"version {FORMAT_VERSION} only"
        )
    return payload


def _machine_record(meta: dict[str, Any], path: str) -> dict[str, Any]:
    """The machine a policy was trained on: its file's record (name, layout, sha256), or
    the reference line's for a file without one (every file before machines).

    Raises:
        ValueError: a record without a name or a layout of the known keys.
    """
    record = meta.get("machine")
    if record is None:
        return load_machine(DEFAULT_MACHINE).record()
    layout = record.get("layout") if isinstance(record, dict) else None
    keys = set(load_machine(DEFAULT_MACHINE).layout())
    if not isinstance(layout, dict) or set(layout) != keys or not record.get("name"):
        raise ValueError(
            f"policy file {path!r} is damaged (its machine record {record!r} has no name or "
            f"no layout of {sorted(keys)})"
        )
    return record


def _machine_delays(config: dict[str, Any], path: str) -> dict[str, float]:
    """The delays a config without them trained with: its machine file's.

    Raises:
        ValueError: the config names a machine file this host cannot read.
    """
    missing = [k for k in ("gamma_s", "delta_s") if k not in config]
    if not missing:
        return {}
    try:
        m = load_machine(config["machine"])
    except MachineError as e:
        raise ValueError(
            f"policy file {path!r} has no {' or '.join(missing)}: they are its machine "
            f"{config['machine']!r}'s, which cannot be read here ({e})"
        ) from None
    return {k: getattr(m, k) for k in missing}


def _read_config(config: dict[str, Any], path: str) -> dict[str, Any]:
    """The training config with ``PPOConfig``'s defaults and legacy meanings.

    Raises:
        ValueError: an unknown option, a ``prior_frames`` out of [1, history], or an
            ``actor_state`` policy.
    """
    if not isinstance(config, dict):
        raise ValueError(f"policy file {path!r} is damaged (config is not a map)")
    unknown = sorted(set(config) - _CONFIG_FIELDS)
    if unknown:
        raise ValueError(
            f"policy file {path!r} was trained with options this runtime does not know: "
            f"{unknown} (a newer trainer); load it with train.policy.load_policy"
        )
    config = {**_CONFIG_DEFAULTS, **_LEGACY_VALUES, **config}
    config.update(_machine_delays(config, path))
    frames, history = config["prior_frames"], config["history"]
    if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= history:
        raise ValueError(
            f"policy file {path!r} is damaged (prior_frames {frames!r} is not a whole "
            f"number of frames in [1, history={history}])"
        )
    if config["actor_state"]:
        raise ValueError(
            f"policy file {path!r} is an actor_state policy: its actor reads the "
            "simulator's hidden line state (env.actor_extra) after the observation, "
            "which a machine cannot publish; it cannot be deployed"
        )
    return config


def _expected_shapes(hidden: list[int], obs_dim: int, actor_dim: int) -> dict[str, tuple]:
    """Array shapes of the actor-critic of ``train.networks`` by path ("params/actor/...")."""
    shapes: dict[str, tuple] = {"params/log_std": (1,)}
    for head, fan_in in (("actor", actor_dim), ("critic", obs_dim)):
        widths = [fan_in, *hidden, 1]
        for i in range(len(widths) - 1):
            shapes[f"params/{head}/Dense_{i}/kernel"] = (widths[i], widths[i + 1])
            shapes[f"params/{head}/Dense_{i}/bias"] = (widths[i + 1],)
    return shapes


def _flatten(tree, prefix: str = "") -> dict[str, Any]:
    """Nested maps as {"a/b/c": leaf}."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out.update(_flatten(v, f"{prefix}/{k}" if prefix else str(k)))
    return out


def _check_array(x, shape: tuple, what: str) -> np.ndarray:
    """``x`` as float32 [shape], or a ValueError naming ``what``."""
    if not isinstance(x, (np.ndarray, np.generic)) or x.shape != shape or x.dtype != np.float32:
        got = f"{np.shape(x)} {getattr(x, 'dtype', type(x).__name__)}"
        raise ValueError(
            f"{what} has shape {got}, expected {shape} float32 (different config, network or env)"
        )
    return np.array(x, np.float32)


def _check_finite(path: str, arrays: dict[str, np.ndarray]) -> None:
    """Refuses a policy with an infinite or NaN parameter (naming the arrays)."""
    bad = [k for k, v in arrays.items() if not np.isfinite(v).all()]
    if bad:
        raise ValueError(
            f"policy file {path!r} is damaged: non-finite values (inf or NaN) in {bad}; "
            "refusing to command a machine with it"
        )


class PolicyRuntime:
    """A loaded policy: the deterministic action of a raw observation, in numpy.

    Attributes:
        path: the file it was read from.
        machine: the machine it was trained on: ``{"name", "layout", "sha256"}`` (the
            file's record; the reference line's for a file without one).
        layout: ``machine["layout"]``: lanes, robots, layers, patterns, slots, each
            robot's layer and pattern.
        obs_dim: observation length D the actor reads (``history * (8 + n_lanes)``).
        training: env options the policy was trained with (gamma_s, delta_s,
            obs_matching, history, inflow_window_s, inflow_source, control_s).
        ff_prior: the action is the feed-forward action plus the actor's mean; ``act``
            then needs the machine's :class:`PriorConstants`.
        prior_frames: newest frames the prior's inflow is averaged over (1: the
            newest frame alone).
        obs_imbalance: each frame ends with the slot balance (``slot_balance``).
        prior_kp, prior_ref: the prior's feedback on the slot balance (0: none).
        hidden_sizes: MLP widths.
        normalize_obs: whether observations are standardised.
        obs_clip: clip of the standardised observations.
        norm_mean: float32 [D] the actor's running mean.
        norm_std: float32 [D] ``sqrt(var + 1e-8)`` of the actor's running variance.
        layers: the actor's (kernel float32 [in, out], bias float32 [out]) pairs;
            tanh after all but the last.
    """

    def __init__(
        self,
        path: str,
        config: dict[str, Any],
        layers,
        norm: dict[str, np.ndarray],
        machine: dict[str, Any] | None = None,
    ):
        self.path = path
        self.machine = machine or load_machine(DEFAULT_MACHINE).record()
        self.layout = dict(self.machine["layout"])
        self.obs_dim = int(layers[0][0].shape[0])
        self.training = {k: config[k] for k in _ENV_KEYS}
        self.training["control_s"] = TRAINED_CONTROL_S
        self.obs_imbalance = bool(config["obs_imbalance"])
        if self.obs_imbalance:  # a spec before the option has none: only when set
            self.training["obs_imbalance"] = True
        self.ff_prior = bool(config["ff_prior"])
        self.prior_frames = int(config["prior_frames"])
        self.prior_kp = float(config["prior_kp"])
        self.prior_ref = float(config["prior_ref"])
        self.hidden_sizes = tuple(int(h) for h in config["hidden_sizes"])
        self.normalize_obs = bool(config["normalize_obs"])
        self.obs_clip = np.float32(config["obs_clip"])
        d = self.obs_dim
        var = norm["m2"][:d] / norm["count"]  # float32, as RunningNorm.var
        self.norm_mean = norm["mean"][:d].copy()
        self.norm_std = np.sqrt(var + np.float32(1e-8))
        self.layers = tuple(layers)
        self._prior: tuple[PriorConstants, PriorF32] | None = None

    @classmethod
    def load(cls, path: str | os.PathLike) -> PolicyRuntime:
        """Reads a policy file written by ``train.policy.save_policy``.

        Raises:
            ValueError: unreadable or missing file, other format or version, an
                ``actor_state`` policy, an option this runtime does not know, arrays
                whose shapes do not match the network the metadata describes (as
                ``load_policy``), or parameters that are not finite or whose float32
                arithmetic overflows on observations in [-1, 1].
        """
        path = os.fspath(path)
        payload = read_payload(path)
        try:
            meta = json.loads(payload["meta"])
            obs_dim = int(meta["obs_dim"])
            actor_dim = int(meta.get("actor_dim", obs_dim))
            raw_config, raw_params, raw_norm = meta["config"], payload["params"], payload["norm"]
            norm = {k: raw_norm[k] for k in ("count", "mean", "m2")}
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"policy file {path!r} is damaged ({e!r})") from e
        record = _machine_record(meta, path)
        config = _read_config(raw_config, path)
        if not 0 < actor_dim <= obs_dim:
            raise ValueError(f"policy file {path!r}: actor_dim {actor_dim} for obs_dim {obs_dim}")
        hidden = [int(h) for h in config["hidden_sizes"]]
        shapes = _expected_shapes(hidden, obs_dim, actor_dim)
        flat = _flatten(raw_params)
        if set(flat) != set(shapes):
            raise ValueError(
                f"policy file {path!r}: parameter tree does not match the network "
                f"{tuple(hidden)} for obs_dim {obs_dim}"
            )
        what = f"policy file {path!r} array"
        arrays = {k: _check_array(flat[k], s, f"{what} {k}") for k, s in shapes.items()}
        layers = [
            (arrays[f"params/actor/Dense_{i}/kernel"], arrays[f"params/actor/Dense_{i}/bias"])
            for i in range(len(hidden) + 1)
        ]
        norm_shapes = {"count": (), "mean": (obs_dim,), "m2": (obs_dim,)}
        norm = {k: _check_array(norm[k], s, f"{what} norm/{k}") for k, s in norm_shapes.items()}
        _check_finite(path, {**arrays, **{f"norm/{k}": v for k, v in norm.items()}})
        runtime = cls(path, config, layers, norm, record)
        runtime._check_bounded()
        return runtime

    def _check_bounded(self) -> None:
        """Refuses parameters whose float32 arithmetic overflows on some observation.

        Observation features lie in [-1, 1]; the standardised input is bounded by
        ``(1 + |mean|) / std`` (and the clip), each layer's output by
        ``sum |kernel| * bound + |bias|``, and tanh by 1. Each bound is computed in
        float32 with overflow, invalid and division errors raised: a policy whose
        bound is not finite (or whose standard deviation is 0) is refused, so
        ``act`` never computes an infinity or NaN from finite parameters.

        Raises:
            ValueError: naming the quantity that overflows.
        """
        where, what = f"policy file {self.path!r}", "the normaliser"
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            try:
                if not (np.isfinite(self.norm_std).all() and (self.norm_std > 0).all()):
                    raise FloatingPointError("a standard deviation of 0")
                bound = np.ones(self.obs_dim, np.float32)
                if self.normalize_obs:
                    bound = (bound + np.abs(self.norm_mean)) / self.norm_std
                    bound = np.minimum(bound, self.obs_clip)
                for i, (kernel, bias) in enumerate(self.layers):
                    what = f"actor layer Dense_{i}"
                    out = np.abs(bound) @ np.abs(kernel) + np.abs(bias)
                    if not np.isfinite(out).all():
                        raise FloatingPointError("overflow")
                    bound = np.minimum(out, _ONE) if i < len(self.layers) - 1 else out
            except FloatingPointError as e:
                raise ValueError(
                    f"{where} is damaged: its parameters overflow float32 arithmetic in {what} "
                    f"({e}); "
                    "refusing to command a machine with it"
                ) from None

    def prior_f32(self, prior: PriorConstants | None) -> PriorF32:
        """The float32 prior constants, checked against the observation (cached)."""
        if prior is None:
            raise ValueError(
                f"policy {self.path!r} acts around the feed-forward prior (ff_prior) and "
                "needs the machine's PriorConstants to act"
            )
        if self._prior is not None and self._prior[0] is prior:
            return self._prior[1]
        if not isinstance(prior, PriorConstants):
            raise ValueError(f"prior must be PriorConstants, got {type(prior).__name__}")
        if prior.history * prior.n_features != self.obs_dim:
            raise ValueError(
                f"prior constants are for {prior.history} frames of {prior.n_features}; "
                f"policy {self.path!r} reads {self.obs_dim} inputs"
            )
        if prior.slot_balance != self.obs_imbalance:
            raise ValueError(
                f"prior constants are of frames {'with' if prior.slot_balance else 'without'} "
                f"the slot balance; policy {self.path!r} was trained "
                f"{'with' if self.obs_imbalance else 'without'} it (obs_imbalance)"
            )
        mine = (self.layout["n_lanes"], self.layout["n_layers"])
        if (prior.n_lanes, prior.n_layers) != mine:
            raise ValueError(
                f"prior constants are of a line of {prior.n_lanes} lane(s) and "
                f"{prior.n_layers} layer(s); policy {self.path!r} was trained on machine "
                f"{self.machine['name']!r}: {mine[0]} lane(s), {mine[1]} layer(s)"
            )
        self._prior = (prior, PriorF32.of(prior))
        return self._prior[1]

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The actor's mean (the prior not added, not clipped).

        Args:
            obs: float32 [..., D] raw observations (unchecked).

        Returns:
            float32 [...].
        """
        x = obs
        if self.normalize_obs:
            x = _clip((x - self.norm_mean) / self.norm_std, -self.obs_clip, self.obs_clip)
        last = len(self.layers) - 1
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < last:
                x = np.tanh(x)
        return x[..., 0]

    def _actions(self, obs, prior: PriorConstants | None, ndim: int) -> np.ndarray:
        """Checked float32 [..., D] observations -> float32 [...] actions."""
        try:
            x = np.asarray(obs, dtype=np.float32)
        except (TypeError, ValueError) as e:
            raise ValueError(f"observation is not an array of numbers ({e})") from e
        if x.ndim != ndim or x.shape[-1] != self.obs_dim:
            raise ValueError(f"policy expects observations of {self.obs_dim}, got {x.shape}")
        finite = np.isfinite(x)
        if not finite.all():
            bad = (
                np.argwhere(~finite)[:5].ravel().tolist()
                if ndim == 1
                else np.argwhere(~finite)[:5].tolist()
            )
            raise ValueError(f"observation has non-finite values (at {bad})")
        c = self.prior_f32(prior) if self.ff_prior else None
        mean = self.mean(x)
        if c is not None:
            mean = mean + prior_action(x, c, self.prior_frames, self.prior_kp, self.prior_ref)
        return _clip(mean, -_ONE, _ONE)

    def act_batch(self, obs: np.ndarray, prior: PriorConstants | None = None) -> np.ndarray:
        """Deterministic actions of many observations.

        Args:
            obs: [N, D] raw observations (cast to float32).
            prior: the machine's constants; required by an ``ff_prior`` policy.

        Returns:
            float32 [N] normalised actions in [-1, 1].

        Raises:
            ValueError: another shape, a non-finite value, or no prior when needed.
        """
        return self._actions(obs, prior, 2)

    def act(self, obs: np.ndarray, prior: PriorConstants | None = None) -> float:
        """Deterministic action of one observation (``Policy.act``).

        Args:
            obs: [D] raw observation, oldest frame first (cast to float32).
            prior: the machine's constants; required by an ``ff_prior`` policy.

        Returns:
            The normalised action in [-1, 1] (speed ``v_min + (a + 1) (v_max - v_min) / 2``).

        Raises:
            ValueError: another shape, a non-finite value, or no prior when needed.
        """
        return float(self._actions(obs, prior, 1))

    def check_spec(self, spec: dict[str, Any]) -> None:
        """Refuses a plant whose observation is not the one the policy was trained on.

        Compares ``spec`` (``packline.deploy.spec.observation_spec`` of the machine)
        with the policy's training: history, obs_dim, gamma_s, delta_s, control_s,
        inflow_window_s, inflow_source, obs_matching and the feature names, and for an
        ``ff_prior`` policy the spec's prior constants (they must parse and have the
        policy's history). The policy file does not record the machine's mapping
        bounds (``lo``, ``hi``: the reference machine's in training), so those are
        not compared.

        Raises:
            ValueError: naming every mismatch (plant's value, policy's value).
        """
        if not isinstance(spec, dict):
            raise ValueError(f"observation spec must be a dict, got {type(spec).__name__}")
        names = list(feature_names(self.layout["n_lanes"], self.obs_imbalance))
        want = {**self.training, "obs_dim": self.obs_dim, "feature_names": names}
        problems = []
        for key, expected in want.items():
            if key not in spec:
                problems.append(f"{key}: missing from the plant's spec (policy: {expected!r})")
            elif not _same(spec[key], expected):
                problems.append(f"{key}: plant {spec[key]!r}, policy {expected!r}")
        if self.ff_prior:
            try:
                prior = PriorConstants.from_dict(spec.get("prior"))
                if prior.history != self.training["history"]:
                    problems.append(
                        f"prior.history: plant {prior.history}, policy {self.training['history']}"
                    )
                if prior.slot_balance != self.obs_imbalance:
                    problems.append(
                        f"prior.slot_balance: plant {prior.slot_balance}, "
                        f"policy {self.obs_imbalance}"
                    )
                for key in ("n_lanes", "n_layers"):
                    if getattr(prior, key) != self.layout[key]:
                        problems.append(
                            f"prior.{key}: plant {getattr(prior, key)}, policy {self.layout[key]}"
                        )
            except ValueError as e:
                problems.append(f"prior: {e}")
        if problems:
            if bool(spec.get("obs_imbalance", False)) != self.obs_imbalance:  # say how
                side = "with" if self.obs_imbalance else "without"
                problems.append(f"(serve this policy from a plant {side} --obs-imbalance)")
            raise ValueError(
                f"the plant's observation does not match policy {self.path!r}: "
                + "; ".join(problems)
            )

    def check_layout(self, machine: dict[str, Any]) -> None:
        """Refuses a plant of another layout than the one the policy was trained on.

        Args:
            machine: the plant's machine record as it publishes it (``Layout/Json``:
                ``{"name", "layout", "sha256"}``, ``packline.machine.Machine.record``).

        Raises:
            ValueError: naming both machines and every difference (policy's vs plant's).
        """
        layout = machine.get("layout") if isinstance(machine, dict) else None
        if not isinstance(layout, dict):
            raise ValueError(f"the plant's machine record {machine!r} has no layout")
        diff = compare_layouts(self.layout, layout)
        if diff:
            mine, theirs = self.machine["name"], machine.get("name")
            raise ValueError(
                f"policy {self.path!r} was trained on machine {mine!r}, whose layout differs "
                f"from the plant's machine {theirs!r} ({mine} vs {theirs}): {diff}"
            )


def _same(got: Any, expected: Any) -> bool:
    """Equal; numbers to 1e-6 relative (float32 params as JSON), booleans only to booleans."""
    if isinstance(expected, bool) or isinstance(got, bool):
        return type(got) is type(expected) and got == expected
    if isinstance(expected, (int, float)) and isinstance(got, (int, float)):
        return math.isclose(float(got), float(expected), rel_tol=1e-6, abs_tol=1e-9)
    if isinstance(expected, list):
        return isinstance(got, (list, tuple)) and list(got) == expected
    return got == expected
