"""Actor-critic MLPs and the Gaussian policy over the normalised action."""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTION_DIM = 1  # one continuous action: the normalised box-belt speed


class MLP(nn.Module):
    """Tanh MLP with orthogonal initialisation.

    Attributes:
        hidden_sizes: widths of the hidden layers.
        out_dim: width of the linear output layer.
        out_scale: orthogonal-init gain of the output layer.
    """

    hidden_sizes: Sequence[int]
    out_dim: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        """Maps [..., D] to [..., out_dim]."""
        for width in self.hidden_sizes:
            x = nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))(x)
            x = nn.tanh(x)
        return nn.Dense(self.out_dim, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs plus a state-independent log std.

    Attributes:
        hidden_sizes: widths of the hidden layers of both MLPs.
        init_log_std: initial value of the learned log std.
        actor_dim: if set, the actor reads only the first `actor_dim` inputs (the
            agent's observation) and the critic all of them (an asymmetric
            actor-critic whose critic also sees privileged features).
    """

    hidden_sizes: Sequence[int] = (64, 64)
    init_log_std: float = -0.5
    actor_dim: int | None = None

    def setup(self):
        self.actor = MLP(self.hidden_sizes, ACTION_DIM, out_scale=0.01)
        self.critic = MLP(self.hidden_sizes, 1, out_scale=1.0)
        self.log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (ACTION_DIM,)
        )

    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Evaluates the policy and value heads.

        Args:
            obs: float32 [..., D] normalised observations (with privileged
                features after the first `actor_dim`, if set).

        Returns:
            mean: float32 [..., ACTION_DIM] Gaussian mean (not squashed).
            log_std: float32 [ACTION_DIM] state-independent log std.
            value: float32 [...] state value.
        """
        mean, log_std = self.policy(obs)
        return mean, log_std, self.value(obs)

    def policy(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The policy head alone: (mean [..., ACTION_DIM], log_std [ACTION_DIM])."""
        actor_obs = obs if self.actor_dim is None else obs[..., : self.actor_dim]
        return self.actor(actor_obs), self.log_std

    def value(self, obs: jnp.ndarray) -> jnp.ndarray:
        """The value head alone: float32 [...] from obs [..., D]."""
        return self.critic(obs)[..., 0]


def make_network(
    hidden_sizes: Sequence[int], init_log_std: float = -0.5, actor_dim: int | None = None
) -> ActorCritic:
    """Builds the actor-critic module (see `ActorCritic` for `actor_dim`)."""
    return ActorCritic(
        hidden_sizes=tuple(hidden_sizes), init_log_std=init_log_std, actor_dim=actor_dim
    )


def actor_input_dim(params) -> int:
    """Number of inputs the actor of `params` reads (its first layer's fan-in)."""
    return int(params["params"]["actor"]["Dense_0"]["kernel"].shape[0])


def init_params(network: ActorCritic, key: jax.Array, obs_dim: int):
    """Initialises network parameters for `obs_dim`-dimensional observations."""
    return network.init(key, jnp.zeros((obs_dim,), jnp.float32))


def gaussian_log_prob(action: jnp.ndarray, mean: jnp.ndarray, log_std: jnp.ndarray) -> jnp.ndarray:
    """Log density of a diagonal Gaussian.

    Args:
        action: float32 [..., A] raw (unclipped) actions.
        mean: float32 [..., A] means.
        log_std: float32 [A] log standard deviations.

    Returns:
        float32 [...] log densities summed over action dimensions.
    """
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def gaussian_entropy(log_std: jnp.ndarray) -> jnp.ndarray:
    """Entropy of a diagonal Gaussian, float32 [] from log_std [A]."""
    return jnp.sum(log_std + 0.5 * math.log(2.0 * math.pi * math.e))


def sample_action(
    key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Samples raw actions and their log densities.

    Args:
        key: PRNG key.
        mean: float32 [..., A] means.
        log_std: float32 [A] log standard deviations.

    Returns:
        action: float32 [..., A] raw samples (the env clips them to [-1, 1]).
        log_prob: float32 [...] log densities of the raw samples.
    """
    return action_from_noise(jax.random.normal(key, mean.shape, mean.dtype), mean, log_std)


def action_from_noise(
    noise: jnp.ndarray, mean: jnp.ndarray, log_std: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`sample_action` with its standard normal draws given: float32 noise [..., A].

    Returns:
        (raw actions float32 [..., A], their log densities float32 [...]).
    """
    action = mean + jnp.exp(log_std) * noise
    return action, gaussian_log_prob(action, mean, log_std)


def deterministic_action(mean: jnp.ndarray) -> jnp.ndarray:
    """Deterministic action: the (tanh-free) mean clipped to [-1, 1]."""
    return jnp.clip(mean, -1.0, 1.0)
