"""The slot balance and the prior that feeds back on it (the default recipe's since
2026-12-25), as the trainer carries them: late options (every earlier file reads back
unchanged), refused where they cannot
work, recorded in the policy file and acted on by ``Policy.act`` as the rollout does, and
by the numpy runtime and the ONNX export as ``Policy.act`` does."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import packline
from packline import env
from packline.deploy.runtime import PolicyRuntime
from train import networks, ppo, rollout
from train.config import PPOConfig
from train.normalize import init_norm
from train.policy import load_policy, save_policy

FEEDBACK = dict(obs_imbalance=True, prior_kp=0.005, prior_ref=56.0)


def test_the_options_are_late_and_on_by_default():
    """The default recipe (2026-12-25) has the feedback prior; a config without it (every
    file written before) leaves the options out, so such a file reads back as trained."""
    ref = PPOConfig()
    assert (ref.obs_imbalance, ref.prior_kp, ref.prior_ref) == (True, 0.005, 56.0)
    assert ref.env_kwargs["obs_imbalance"] is True and ref.env_overrides["obs_imbalance"] is True
    assert {"obs_imbalance", "prior_kp"} <= set(ref.to_dict())
    assert "prior_ref" not in ref.to_dict()  # at its first default, 56
    off = ref.replace(obs_imbalance=False, prior_kp=0.0)
    for key in ("obs_imbalance", "prior_kp", "prior_ref"):
        assert key not in off.to_dict()
    assert "obs_imbalance" not in off.env_kwargs and "obs_imbalance" not in off.env_overrides
    assert PPOConfig.from_dict(off.to_dict()) == off
    assert PPOConfig.from_dict(ref.to_dict()) == ref
    vision = load_policy(str(Path(packline.__file__).parent / "data/policies/ppo_vision.msgpack"))
    assert (vision.config.obs_imbalance, vision.config.prior_kp) == (False, 0.0)


@pytest.mark.parametrize(
    "bad", [dict(obs_imbalance=False), dict(prior_kp=0.01, obs_imbalance=False)]
)
def test_a_feedback_prior_without_the_balance_is_refused(bad):
    with pytest.raises(ValueError, match="prior_kp=0.0.* needs obs_imbalance.*--prior-kp 0"):
        PPOConfig(**bad)
    PPOConfig(**{**bad, "prior_kp": 0.0})  # the prior without its feedback
    PPOConfig(**bad, ff_prior=False)  # no prior: prior_kp, like prior_frames, acts on none


def _untrained(tmp_path, **changes):
    config = PPOConfig(hidden_sizes=(4,), history=2, prior_frames=1, **changes)
    p = env.make_params(**config.env_kwargs)
    actor, full = ppo.input_dims(env, p, config)
    net = ppo.make_network(config, actor)
    params = networks.init_params(net, jax.random.PRNGKey(0), full)
    path = save_policy(str(tmp_path / "policy.msgpack"), params, init_norm(full), config)
    return config, p, actor, path


def test_the_policy_acts_around_the_feedback_prior_as_the_rollout(tmp_path):
    config, p, actor, path = _untrained(tmp_path, **FEEDBACK)
    assert actor == 2 * 11  # ten features and the balance
    policy = load_policy(path)
    assert (policy.prior_kp, policy.prior_ref) == (0.005, 56.0)
    assert load_policy(path).env_overrides["obs_imbalance"] is True
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (6, actor)), jnp.float32)
    obs = obs.at[:, -1].set(jnp.linspace(1.5, 3.0, 6))  # balances of 36-72 products
    prior = rollout.prior_action(obs, env, p, config)
    plain = rollout.prior_action(obs, env, p, config.replace(prior_kp=0.0))
    per_slot = float(p.box_pitch / p.box_capacity_products)
    slow = 0.005 * (np.asarray(obs[:, -1]) * float(p.box_capacity_products) - 56.0) * per_slot
    dv = (np.asarray(plain) - np.asarray(prior)) * float(p.v_max - p.v_min) / 2
    assert dv == pytest.approx(slow, abs=1e-6)  # unclipped here: the speeds stay in range
    mean = policy.act(obs, p) - prior  # the actor's own part: the same with either prior
    without = load_policy(_untrained(tmp_path, obs_imbalance=True, prior_kp=0.0)[3])
    assert np.asarray(mean) == pytest.approx(np.asarray(without.act(obs, p) - plain), abs=1e-6)


def test_the_numpy_runtime_refuses_prior_constants_without_the_balance(tmp_path):
    from packline.deploy.spec import prior_constants

    _, p, actor, path = _untrained(tmp_path, **FEEDBACK)
    runtime = PolicyRuntime.load(path)
    assert (runtime.obs_imbalance, runtime.prior_kp, runtime.prior_ref) == (True, 0.005, 56.0)
    assert runtime.training["obs_imbalance"] is True
    plain = prior_constants(env.make_params(history=2))
    with pytest.raises(ValueError, match="prior constants are for 2 frames of 10"):
        runtime.act(np.zeros(actor, np.float32), plain)
    with pytest.raises(ValueError, match="needs frames with the slot balance"):
        from packline.deploy.runtime import PriorF32, prior_action

        prior_action(np.zeros((1, 20), np.float32), PriorF32.of(plain), 1, 0.005)
    ok = prior_constants(p)
    assert ok.slot_balance and "slot_balance" not in plain.to_dict()
    assert np.isfinite(runtime.act(np.zeros(actor, np.float32), ok))


def _line_observations(p, n: int) -> np.ndarray:
    """``n`` observations of a line with the slot balance, ``counterff:fb`` driving it
    (its balance moves over the feedback's range), float32 [n, D]."""
    from packline import engineered

    fb = engineered.feedback(kp=0.005, ref=56.0, tau_s=3.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    step, act = jax.jit(env.step), jax.jit(fb)
    out = []
    for _ in range(n):
        state, *_ = step(state, act(state, p), p)
        out.append(np.asarray(env.observe(state, p)))
    return np.stack(out)


def test_the_numpy_runtime_and_the_onnx_export_act_as_the_policy(tmp_path):
    """A feedback-prior policy (history 30, five prior frames): ``Policy.act``, the numpy
    runtime and onnxruntime agree within 1e-5 on a line's observations, and the plant's
    spec with the balance is the one the runtime asks for (the default spec is refused)."""
    import onnxruntime as ort

    from packline.deploy.spec import observation_spec, prior_constants
    from train.export import default_prior, export_onnx

    config = PPOConfig(hidden_sizes=(8,), **FEEDBACK)
    p = env.make_params(**config.env_kwargs, warmup_s=30.0)
    actor, full = ppo.input_dims(env, p, config)
    net = ppo.make_network(config, actor)
    params = networks.init_params(net, jax.random.PRNGKey(1), full)
    path = save_policy(str(tmp_path / "fb.msgpack"), params, init_norm(full), config)
    obs = _line_observations(p, 40)
    want = np.asarray(load_policy(path).act(jnp.asarray(obs), p))
    runtime = PolicyRuntime.load(path)
    prior = prior_constants(p)
    assert prior.slot_balance and prior == default_prior(runtime)
    assert np.max(np.abs(runtime.act_batch(obs, prior) - want)) <= 1e-5
    balance = obs[:, -1] * float(p.box_capacity_products)
    assert np.ptp(balance) > 1.0  # the feedback has something to act on
    session = ort.InferenceSession(str(export_onnx(path, tmp_path / "fb.onnx")))
    assert np.max(np.abs(session.run(None, {"obs": obs})[0] - want)) <= 1e-5
    spec = observation_spec(p)
    assert spec["feature_names"][-1] == "slot_balance" and spec["obs_imbalance"] is True
    runtime.check_spec(spec)
    with pytest.raises(ValueError, match="slot_balance"):
        runtime.check_spec(observation_spec(env.make_params()))
