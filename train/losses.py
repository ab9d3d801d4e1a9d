"""GAE(lambda) with truncation bootstrapping, and the clipped PPO loss."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from train import networks


def compute_gae(
    rewards: jnp.ndarray,
    values: jnp.ndarray,
    next_values: jnp.ndarray,
    terminated: jnp.ndarray,
    truncated: jnp.ndarray,
    discount: float,
    gae_lambda: float,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Generalised advantage estimation over a rollout.

    `next_values[t]` is V of the observation that step t produced *before* any
    auto-reset. A terminated step does not bootstrap (its next value counts 0); a
    truncated step bootstraps on V(final obs). Either ends the lambda-trace, so no
    advantage leaks across an episode boundary. The last step of the rollout
    bootstraps on its own `next_values` (the trace beyond it is empty).

    Args:
        rewards: float32 [T, ...] rewards r_t.
        values: float32 [T, ...] V(s_t).
        next_values: float32 [T, ...] V(s'_t), s'_t the pre-reset next observation.
        terminated: bool [T, ...] s'_t is terminal.
        truncated: bool [T, ...] the episode was cut after step t (time limit).
        discount: discount factor.
        gae_lambda: GAE lambda.

    Returns:
        advantages: float32 [T, ...].
        returns: float32 [T, ...] value targets, advantages + values.
    """
    not_term = 1.0 - terminated.astype(jnp.float32)
    not_done = 1.0 - jnp.logical_or(terminated, truncated).astype(jnp.float32)
    deltas = rewards + discount * not_term * next_values - values

    def backward(carry, xs):
        delta, cont = xs
        adv = delta + discount * gae_lambda * cont * carry
        return adv, adv

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True
    )
    return advantages, advantages + values


def ppo_loss_terms(
    new_log_prob: jnp.ndarray,
    old_log_prob: jnp.ndarray,
    advantages: jnp.ndarray,
    new_value: jnp.ndarray,
    returns: jnp.ndarray,
    entropy: jnp.ndarray,
    clip_eps: float,
    vf_coef: float,
    ent_coef: float,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """Clipped-surrogate PPO loss from per-sample quantities.

    loss = -mean(min(rho A, clip(rho, 1-eps, 1+eps) A))
           + vf_coef * 0.5 * mean((V - R)^2) - ent_coef * mean(entropy),
    rho = exp(new_log_prob - old_log_prob).

    Args:
        new_log_prob, old_log_prob: float32 [B] log pi(a|s) now / at collection.
        advantages: float32 [B] (already normalised if wanted).
        new_value: float32 [B] V(s) now.
        returns: float32 [B] value targets.
        entropy: float32 [] or [B] policy entropy.
        clip_eps, vf_coef, ent_coef: PPO coefficients.

    Returns:
        loss: float32 [] total loss.
        aux: dict of float32 [] diagnostics (pg_loss, v_loss, entropy, approx_kl,
            clip_frac).
    """
    log_ratio = new_log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    surr1 = ratio * advantages
    surr2 = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    pg_loss = -jnp.mean(jnp.minimum(surr1, surr2))
    v_loss = 0.5 * jnp.mean(jnp.square(new_value - returns))
    ent = jnp.mean(entropy)
    loss = pg_loss + vf_coef * v_loss - ent_coef * ent
    aux = {
        "pg_loss": pg_loss,
        "v_loss": v_loss,
        "entropy": ent,
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
    }
    return loss, aux


def ppo_loss(params, network, batch, clip_eps: float, vf_coef: float, ent_coef: float):
    """PPO loss of `network` with `params` on a minibatch.

    Args:
        params: network parameters.
        network: `networks.ActorCritic` module.
        batch: `rollout.Batch` with leading axis B (obs [B, D], action [B, A],
            log_prob, advantages, returns [B]).
        clip_eps, vf_coef, ent_coef: PPO coefficients.

    Returns:
        (loss [], aux dict) as `ppo_loss_terms`.
    """
    mean, log_std, value = network.apply(params, batch.obs)
    new_log_prob = networks.gaussian_log_prob(batch.action, mean, log_std)
    entropy = networks.gaussian_entropy(log_std)
    return ppo_loss_terms(
        new_log_prob,
        batch.log_prob,
        batch.advantages,
        value,
        batch.returns,
        entropy,
        clip_eps,
        vf_coef,
        ent_coef,
    )
