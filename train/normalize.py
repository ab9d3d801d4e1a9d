"""Running observation mean / variance (Welford / Chan parallel update)."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningNorm:
    """Running per-feature statistics of observations.

    Attributes:
        count: float32 [] number of observations seen (starts at a tiny epsilon).
        mean: float32 [D] running mean.
        m2: float32 [D] running sum of squared deviations (var = m2 / count).
    """

    count: jnp.ndarray
    mean: jnp.ndarray
    m2: jnp.ndarray

    @property
    def var(self) -> jnp.ndarray:
        """float32 [D] running (population) variance."""
        return self.m2 / self.count


def init_norm(obs_dim: int) -> RunningNorm:
    """Identity normaliser for `obs_dim` features (mean 0, var 1, no weight)."""
    eps = jnp.float32(1e-4)
    return RunningNorm(
        count=eps,
        mean=jnp.zeros((obs_dim,), jnp.float32),
        m2=jnp.full((obs_dim,), eps, jnp.float32),
    )


def update_norm(norm: RunningNorm, batch: jnp.ndarray) -> RunningNorm:
    """Folds a batch into the statistics (Chan et al. parallel Welford combine).

    Args:
        norm: current statistics over D features.
        batch: float32 [..., D] observations; all leading axes are samples.

    Returns:
        Updated statistics; equal to the moments of all samples seen so far.
    """
    # Reduced over the sample axes in place: flattening them first would gather a
    # batch that is sharded on one of them onto every device.
    x = batch.astype(jnp.float32)
    axes = tuple(range(x.ndim - 1))
    n_b = jnp.float32(x.size // x.shape[-1])
    mean_b = jnp.mean(x, axis=axes)
    m2_b = jnp.sum(jnp.square(x - mean_b), axis=axes)
    n = norm.count + n_b
    delta = mean_b - norm.mean
    mean = norm.mean + delta * (n_b / n)
    m2 = norm.m2 + m2_b + jnp.square(delta) * (norm.count * n_b / n)
    return RunningNorm(count=n, mean=mean, m2=m2)


def normalize(norm: RunningNorm, obs: jnp.ndarray, clip: float = 10.0) -> jnp.ndarray:
    """Standardises observations with the running statistics.

    Args:
        norm: statistics over D features.
        obs: float32 [..., D] raw observations.
        clip: the result is clipped to [-clip, clip].

    Returns:
        float32 [..., D] (obs - mean) / sqrt(var + 1e-8), clipped.
    """
    z = (obs - norm.mean) / jnp.sqrt(norm.var + 1e-8)
    return jnp.clip(z, -clip, clip).astype(jnp.float32)
