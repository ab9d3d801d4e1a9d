"""Deployable deterministic policy: small data-only msgpack file.

File layout (one msgpack map):
    format:  "packline.policy"
    version: FORMAT_VERSION
    meta:    JSON string {config, env_overrides, obs_dim, actor_dim, hidden_sizes,
             shapes[, machine]}; obs_dim is the trainer's input size, actor_dim the
             observation the policy acts on (smaller with a privileged critic);
             machine the machine it was trained on ({name, layout, sha256} of
             `packline.machine.Machine.record`), absent for the shipped reference
             line (a file without it reads as the reference)
    params:  flax state dict of the actor-critic parameters
    norm:    {"count", "mean", "m2"} running statistics of the trainer's input

`load_policy` rebuilds the network from the metadata and refuses any file whose
format, version or array shapes do not match.
"""

from __future__ import annotations

import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from packline.machine import Machine, layout_difference, load_machine
from train import checkpoint, networks
from train.config import PPOConfig
from train.normalize import RunningNorm, normalize

FORMAT = "packline.policy"
FORMAT_VERSION = 1


@struct.dataclass
class Policy:
    """A trained deterministic policy.

    Attributes:
        params: actor-critic parameters.
        norm: observation statistics used in training.
        hidden_sizes: MLP widths (static).
        normalize_obs: whether observations are standardised (static).
        obs_clip: clip of standardised observations (static).
        overrides: env options it was trained with, as sorted (key, value) pairs.
        config_json: the full training `PPOConfig` as JSON (static).
        actor_dim: observation size D the actor reads (static); the trainer's
            input may be longer (privileged critic features after it).
        ff_prior: the action is packline's feed-forward action of the
            observation plus the actor's mean (static; see `PPOConfig.ff_prior`).
        actor_state: the actor's input is the observation followed by the env's
            `actor_extra` (static; see `PPOConfig.actor_state`).
        prior_frames: newest history frames the prior's inflow is averaged over
            (static; see `PPOConfig.prior_frames`).
        prior_kp, prior_ref: the prior's feedback on the observation's slot balance
            (static; see `PPOConfig.prior_kp`; 0: none).
        machine_json: the machine record of the file (`Machine.record` as JSON; static),
            empty for the reference line.
    """

    params: Any
    norm: RunningNorm
    hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False)
    normalize_obs: bool = struct.field(pytree_node=False)
    obs_clip: float = struct.field(pytree_node=False)
    overrides: tuple[tuple[str, Any], ...] = struct.field(pytree_node=False)
    config_json: str = struct.field(pytree_node=False)
    actor_dim: int = struct.field(pytree_node=False, default=0)
    ff_prior: bool = struct.field(pytree_node=False, default=False)
    actor_state: bool = struct.field(pytree_node=False, default=False)
    prior_frames: int = struct.field(pytree_node=False, default=1)
    prior_kp: float = struct.field(pytree_node=False, default=0.0)
    prior_ref: float = struct.field(pytree_node=False, default=56.0)
    machine_json: str = struct.field(pytree_node=False, default="")

    @property
    def machine(self) -> dict[str, Any]:
        """The machine it was trained on: {name, layout, sha256} (the reference's if
        the file records none)."""
        return json.loads(self.machine_json) if self.machine_json else reference_record()

    @property
    def env_overrides(self) -> dict[str, Any]:
        """Env options (gamma_s, delta_s, obs_matching, history) to evaluate with."""
        return dict(self.overrides)

    @property
    def config(self) -> PPOConfig:
        """The training configuration."""
        return PPOConfig.from_dict(json.loads(self.config_json))

    @property
    def obs_dim(self) -> int:
        """Observation size D the policy expects."""
        return self.actor_dim

    def act(self, obs: jnp.ndarray, env_params=None) -> jnp.ndarray:
        """Deterministic action; pure and jittable.

        Args:
            obs: float32 [D] (or [..., D]) raw env observation.
            env_params: the line's `EnvParams`; required by an `ff_prior` policy
                (its feed-forward reads the machine's speeds and pitch).

        Returns:
            float32 [] (or [...]) normalised action in [-1, 1] (clipped mean).
        """
        obs = jnp.asarray(obs, jnp.float32)
        if obs.shape[-1] != self.actor_dim:
            raise ValueError(f"policy expects observations of {self.actor_dim}, got {obs.shape}")
        if self.ff_prior and env_params is None:
            raise ValueError("an ff_prior policy needs the env params to act")
        raw = obs
        if self.normalize_obs:
            d = self.actor_dim
            own = RunningNorm(count=self.norm.count, mean=self.norm.mean[:d], m2=self.norm.m2[:d])
            obs = normalize(own, obs, self.obs_clip)
        full = int(self.norm.mean.shape[0])
        if full > self.actor_dim:  # the critic's inputs: unused by the actor
            pad = jnp.zeros(obs.shape[:-1] + (full - self.actor_dim,), jnp.float32)
            obs = jnp.concatenate([obs, pad], axis=-1)
        actor_dim = self.actor_dim if full > self.actor_dim else None
        network = networks.make_network(self.hidden_sizes, actor_dim=actor_dim)
        mean, _, _ = network.apply(self.params, obs)
        mean = mean[..., 0]
        if self.ff_prior:
            from packline.env import feed_forward_action  # the one env with a prior

            mean = mean + feed_forward_action(
                raw, env_params, self.prior_frames, self.prior_kp, self.prior_ref
            )
        return networks.deterministic_action(mean).astype(jnp.float32)


def reference_record() -> dict[str, Any]:
    """The shipped reference line's machine record."""
    return load_machine("reference").record()


def machine_record(config: PPOConfig) -> dict[str, Any] | None:
    """What a policy file records of its machine; None for the shipped reference line
    (a file without a record reads as the reference, as every file before machines)."""
    record = load_machine(config.machine).record()
    return None if record == reference_record() else record


def check_machine(record: dict[str, Any], machine: str | Machine, what: str = "policy") -> None:
    """Refuse a policy (its machine record) of another layout than ``machine``'s.

    Raises:
        ValueError: naming both machines and every difference of their layouts.
    """
    diff = layout_difference(record["layout"], machine)
    if diff:
        name = load_machine(machine).name
        raise ValueError(
            f"{what} was trained on machine {record['name']!r}, whose layout differs from "
            f"machine {name!r}'s ({record['name']} vs {name}): {diff}"
        )


def make_policy(
    params, norm: RunningNorm, config: PPOConfig, record: dict[str, Any] | None = None
) -> Policy:
    """Wraps trained parameters and statistics into a `Policy`.

    ``record`` is a file's machine record; None: the record of ``config.machine``.
    """
    if record is None:
        record = machine_record(config)
    return Policy(
        params=params,
        norm=norm,
        hidden_sizes=tuple(config.hidden_sizes),
        normalize_obs=config.normalize_obs,
        obs_clip=float(config.obs_clip),
        overrides=tuple(sorted(config.env_overrides.items())),
        config_json=config.to_json(),
        actor_dim=networks.actor_input_dim(params),
        ff_prior=bool(config.ff_prior),
        actor_state=bool(config.actor_state),
        prior_frames=int(config.prior_frames),
        prior_kp=float(config.prior_kp),
        prior_ref=float(config.prior_ref),
        machine_json=json.dumps(record, sort_keys=True) if record else "",
    )


def save_policy(path: str, params, normaliser: RunningNorm, config: PPOConfig) -> str:
    """Writes a policy file.

    Args:
        path: output file (conventionally *.msgpack).
        params: actor-critic parameters.
        normaliser: running observation statistics.
        config: the training config (gives network shape and env options).

    Returns:
        `path`.
    """
    obs_dim = int(normaliser.mean.shape[0])
    shapes = jax.tree_util.tree_map(lambda x: list(np.shape(x)), params)
    meta = {
        "config": config.to_dict(),
        "env_overrides": config.env_overrides,
        "obs_dim": obs_dim,
        "actor_dim": networks.actor_input_dim(params),
        "hidden_sizes": list(config.hidden_sizes),
        "shapes": serialization.to_state_dict(shapes),
    }
    record = machine_record(config)
    if record is not None:
        meta["machine"] = record
    to_np = lambda tree: jax.tree_util.tree_map(np.asarray, tree)  # noqa: E731
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "meta": json.dumps(meta, sort_keys=True),
        "params": serialization.to_state_dict(to_np(params)),
        "norm": {
            "count": np.asarray(normaliser.count),
            "mean": np.asarray(normaliser.mean),
            "m2": np.asarray(normaliser.m2),
        },
    }
    checkpoint.write_atomic(path, serialization.to_bytes(payload))
    return path


def load_policy(path: str) -> Policy:
    """Reads a policy file written by `save_policy`.

    Raises:
        ValueError: unreadable file, other format or version, or arrays whose
            shapes do not match the network the metadata describes.
    """
    payload = checkpoint.read_payload(path, FORMAT, FORMAT_VERSION)
    try:
        meta = json.loads(payload["meta"])
        config = PPOConfig.from_dict(meta["config"])
        obs_dim = int(meta["obs_dim"])
        actor_dim = int(meta.get("actor_dim", obs_dim))
        raw_params, raw_norm = payload["params"], payload["norm"]
        norm_leaves = [np.asarray(raw_norm[k]) for k in ("count", "mean", "m2")]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"policy file {path!r} is damaged ({e!r})") from e
    if not 0 < actor_dim <= obs_dim:
        raise ValueError(f"policy file {path!r}: actor_dim {actor_dim} for obs_dim {obs_dim}")
    privileged = actor_dim if actor_dim < obs_dim else None
    network = networks.make_network(config.hidden_sizes, config.init_log_std, privileged)
    template = jax.eval_shape(
        lambda key: networks.init_params(network, key, obs_dim), jax.random.PRNGKey(0)
    )
    t_state = serialization.to_state_dict(template)
    if jax.tree_util.tree_structure(t_state) != jax.tree_util.tree_structure(raw_params):
        raise ValueError(
            f"policy file {path!r}: parameter tree does not match the network "
            f"{config.hidden_sizes} for obs_dim {obs_dim}"
        )
    flat = [np.asarray(x) for x in jax.tree_util.tree_leaves(raw_params)]
    params = checkpoint.restore_into(template, flat, what=f"policy file {path!r}")
    norm_template = jax.eval_shape(
        lambda: RunningNorm(
            count=jnp.float32(0), mean=jnp.zeros((obs_dim,)), m2=jnp.zeros((obs_dim,))
        )
    )
    norm = checkpoint.restore_into(norm_template, norm_leaves, what=f"policy file {path!r} norm")
    # The file's own record: the machine file may have moved or changed since.
    return make_policy(params, norm, config, meta.get("machine"))
