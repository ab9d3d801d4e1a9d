"""GAE, PPO loss, Gaussian policy helpers and the running normaliser, by hand."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import losses, networks
from train.normalize import init_norm, normalize, update_norm
from train.rollout import Batch


def _gae_example():
    rewards = jnp.array([1.0, 2.0, 3.0, 4.0])
    values = jnp.array([0.5, 1.0, 1.5, 2.0])
    # next_values[1] = V(final obs of a truncated episode); next_values[3] is the
    # value of a terminal observation and must not be used.
    next_values = jnp.array([1.0, 10.0, 2.0, 3.0])
    terminated = jnp.array([False, False, False, True])
    truncated = jnp.array([False, True, False, False])
    return rewards, values, next_values, terminated, truncated


def test_gae_hand_computed_truncation_and_termination():
    gamma, lam = 0.9, 0.8
    adv, ret = losses.compute_gae(*_gae_example(), gamma, lam)
    # deltas: 1 + .9*1 - .5 = 1.4; 2 + .9*10 - 1 = 10 (bootstrap on truncation);
    #         3 + .9*2 - 1.5 = 3.3; 4 + 0 - 2 = 2 (terminal: no bootstrap).
    # A3 = 2; A2 = 3.3 + .72*2 = 4.74; A1 = 10 (episode ends); A0 = 1.4 + .72*10 = 8.6.
    np.testing.assert_allclose(adv, [8.6, 10.0, 4.74, 2.0], rtol=1e-6)
    np.testing.assert_allclose(ret, [9.1, 11.0, 6.24, 4.0], rtol=1e-6)


def test_gae_last_step_bootstraps_and_batches():
    rewards, values, next_values, _, truncated = _gae_example()
    terminated = jnp.zeros(4, bool)
    adv, _ = losses.compute_gae(rewards, values, next_values, terminated, truncated, 0.9, 0.8)
    # Last step not done: delta = 4 + .9*3 - 2 = 4.7; A2 = 3.3 + .72*4.7.
    np.testing.assert_allclose(adv[3], 4.7, rtol=1e-6)
    np.testing.assert_allclose(adv[2], 3.3 + 0.72 * 4.7, rtol=1e-6)
    # [T, N] with N = 2 gives each column its own result.
    ex = _gae_example()
    stacked = [jnp.stack([x, x], axis=1) for x in ex]
    adv2, _ = losses.compute_gae(*stacked, 0.9, 0.8)
    adv1, _ = losses.compute_gae(*ex, 0.9, 0.8)
    np.testing.assert_allclose(adv2, jnp.stack([adv1, adv1], axis=1), rtol=1e-6)


def test_ppo_loss_terms_hand_computed():
    new_lp = jnp.log(jnp.array([1.5, 0.5]))
    old_lp = jnp.zeros(2)
    adv = jnp.array([1.0, -1.0])
    loss, aux = losses.ppo_loss_terms(
        new_lp,
        old_lp,
        adv,
        jnp.array([1.0, 2.0]),
        jnp.array([0.0, 4.0]),
        jnp.float32(0.7),
        clip_eps=0.2,
        vf_coef=0.5,
        ent_coef=0.01,
    )
    # min(1.5*1, 1.2*1) = 1.2; min(0.5*-1, 0.8*-1) = -0.8 -> pg = -(1.2 - 0.8)/2 = -0.2.
    np.testing.assert_allclose(aux["pg_loss"], -0.2, rtol=1e-6)
    np.testing.assert_allclose(aux["v_loss"], 0.5 * (1.0 + 4.0) / 2, rtol=1e-6)
    np.testing.assert_allclose(loss, -0.2 + 0.5 * 1.25 - 0.01 * 0.7, rtol=1e-6)
    np.testing.assert_allclose(aux["clip_frac"], 1.0)
    kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2
    np.testing.assert_allclose(aux["approx_kl"], kl, rtol=1e-5)


def test_ppo_loss_with_network_at_collection_params():
    net = networks.make_network((8,), init_log_std=-0.3)
    params = networks.init_params(net, jax.random.PRNGKey(0), 3)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    mean, log_std, value = net.apply(params, obs)
    action, log_prob = networks.sample_action(jax.random.PRNGKey(2), mean, log_std)
    adv = jnp.arange(5.0) - 2.0
    batch = Batch(obs=obs, action=action, log_prob=log_prob, advantages=adv, returns=value + 1.0)
    loss, aux = losses.ppo_loss(params, net, batch, 0.2, 0.5, 0.0)
    np.testing.assert_allclose(aux["pg_loss"], -adv.mean(), atol=1e-6)  # ratio = 1
    np.testing.assert_allclose(aux["v_loss"], 0.5, rtol=1e-5)
    np.testing.assert_allclose(aux["approx_kl"], 0.0, atol=1e-6)
    np.testing.assert_allclose(loss, -adv.mean() + 0.25, rtol=1e-5)


def test_gaussian_helpers():
    a, m, ls = jnp.array([[0.3]]), jnp.array([[0.1]]), jnp.array([-0.5])
    s = math.exp(-0.5)
    expected = -0.5 * ((0.3 - 0.1) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(networks.gaussian_log_prob(a, m, ls), [expected], rtol=1e-6)
    np.testing.assert_allclose(
        networks.gaussian_entropy(ls), 0.5 * math.log(2 * math.pi * math.e * s * s), rtol=1e-6
    )
    np.testing.assert_allclose(
        networks.deterministic_action(jnp.array([-3.0, 0.2, 7.0])), [-1.0, 0.2, 1.0]
    )


def test_running_norm_matches_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=(200, 4)).astype(np.float32)
    norm = update_norm(update_norm(init_norm(4), jnp.asarray(x[:50])), jnp.asarray(x[50:]))
    np.testing.assert_allclose(norm.mean, x.mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.var, x.var(0), rtol=1e-3)
    z = normalize(norm, jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(z).mean(0), 0.0, atol=1e-3)
    assert float(jnp.max(jnp.abs(normalize(norm, jnp.full((4,), 1e6), clip=5.0)))) == 5.0


@pytest.mark.parametrize("shape", [(3,), (2, 3)])
def test_network_output_shapes(shape):
    net = networks.make_network((4, 4))
    params = networks.init_params(net, jax.random.PRNGKey(0), 3)
    mean, log_std, value = net.apply(params, jnp.zeros(shape))
    assert mean.shape == shape[:-1] + (1,) and log_std.shape == (1,) and value.shape == shape[:-1]
