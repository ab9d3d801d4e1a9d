"""The PPO trainer on the toy env: determinism, one compilation, files, resume, CLI."""

from __future__ import annotations

import json
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toy_env
from flax import serialization

from train import checkpoint, ppo
from train.config import PPOConfig, add_config_args, config_from_args
from train.evaluate import constant_action, evaluate
from train.logger import read_metrics
from train.normalize import init_norm, normalize
from train.policy import load_policy, make_policy, save_policy

TINY = PPOConfig(
    history=4,
    episode_s=16,
    num_envs=4,
    rollout_len=8,
    num_minibatches=2,
    update_epochs=2,
    total_env_steps=6 * 32,
    hidden_sizes=(8, 8),
    lr=1e-3,
    checkpoint_every=3,
    log_every=1,
    seed=3,
    ff_prior=False,  # the toy task has no feed-forward
    obs_imbalance=False,  # nor the line's slot balance, nor a feedback on it
    prior_kp=0.0,
)
WALL = ("wall_s", "steps_per_s")


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in WALL} for r in rows]


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run_a"))
    return ppo.train(TINY, env=toy_env, out_dir=out, progress=False, tensorboard=False)


def test_same_seed_same_metrics(run_a):
    again = ppo.train(TINY, env=toy_env, save=False, progress=False)
    assert len(run_a.rows) == TINY.num_updates == 6
    np.testing.assert_equal(_strip(again.rows), _strip(run_a.rows))
    assert any(r["episodes"] > 0 for r in run_a.rows)  # truncations happened
    other = ppo.train(TINY.replace(seed=4), env=toy_env, save=False, progress=False)
    assert _strip(other.rows) != _strip(run_a.rows)


def test_update_step_compiled_once(run_a):
    assert ppo.trace_count(toy_env, TINY) == 1
    params = toy_env.make_params(**TINY.env_kwargs)
    state = run_a.state
    shards = ppo.line_shards(TINY)  # as `train` calls it
    for _ in range(3):
        state, _ = ppo.update_step(state, params, env=toy_env, config=TINY, shards=shards)
    assert ppo.trace_count(toy_env, TINY) == 1
    assert int(state.update) == 9 and int(state.env_steps) == 9 * TINY.batch_size


def test_checkpoint_roundtrip_identical(run_a, tmp_path):
    path = checkpoint.save_checkpoint(str(tmp_path), run_a.state, {"config": TINY.to_dict()}, 6)
    meta, leaves = checkpoint.read_checkpoint(str(tmp_path))
    assert meta["update"] == 6 and PPOConfig.from_dict(meta["config"]) == TINY
    params = toy_env.make_params(**TINY.env_kwargs)
    template = jax.eval_shape(lambda: ppo.init_train_state(TINY, toy_env, params))
    restored = checkpoint.restore_into(template, leaves)
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, run_a.state)
    assert checkpoint.latest_checkpoint(str(tmp_path)) == path


def test_policy_roundtrip_identical_actions(run_a, tmp_path):
    state = run_a.state
    path = save_policy(str(tmp_path / "p.msgpack"), state.params, state.norm, TINY)
    assert os.path.getsize(path) < 50_000
    pol = load_policy(path)
    jax.tree_util.tree_map(np.testing.assert_array_equal, pol.params, state.params)
    want = {"gamma_s": 1.0, "delta_s": 8.0, "obs_matching": True, "history": 4}
    assert pol.env_overrides == {**want, "inflow_window_s": 10.0, "inflow_source": "counter"}
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (32, pol.obs_dim))
    a = jax.jit(jax.vmap(pol.act))(obs)
    assert a.dtype == jnp.float32 and a.shape == (32,)
    assert float(jnp.max(jnp.abs(a))) <= 1.0
    a1 = jax.jit(pol.act)(obs[0])
    assert a1.shape == () and a1.dtype == jnp.float32
    direct = make_policy(state.params, state.norm, TINY)
    np.testing.assert_array_equal(jax.jit(jax.vmap(direct.act))(obs), a)
    pol2 = load_policy(os.path.join(run_a.out_dir, "policy.msgpack"))
    np.testing.assert_array_equal(jax.jit(jax.vmap(pol2.act))(obs), a)


def test_resume_continues_from_saved_step(run_a, tmp_path):
    out = str(tmp_path / "run_b")
    first = ppo.train(
        TINY, env=toy_env, out_dir=out, progress=False, stop_at_update=3, tensorboard=False
    )
    assert [int(r["update"]) for r in first.rows] == [1, 2, 3]
    resumed = ppo.train(resume=out, progress=False, tensorboard=False)  # env from the file
    assert [int(r["update"]) for r in resumed.rows] == [4, 5, 6]
    assert int(resumed.state.env_steps) == 6 * TINY.batch_size
    np.testing.assert_equal(_strip(read_metrics(out)), _strip(read_metrics(run_a.out_dir)))
    jax.tree_util.tree_map(np.testing.assert_array_equal, resumed.state.params, run_a.state.params)


def _rewrite(path, change):
    with open(path, "rb") as f:
        payload = serialization.msgpack_restore(f.read())
    change(payload)
    with open(path, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))


def test_bad_files_are_refused(run_a, tmp_path):
    ckpt = checkpoint.latest_checkpoint(run_a.out_dir)
    pol = os.path.join(run_a.out_dir, "policy.msgpack")
    garbage = tmp_path / "garbage.msgpack"
    garbage.write_bytes(b"\x00not msgpack at all\xff" * 10)
    with pytest.raises(ValueError):
        load_policy(str(garbage))
    with pytest.raises(ValueError):
        checkpoint.read_checkpoint(str(garbage))
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(open(ckpt, "rb").read()[:500])
    with pytest.raises(ValueError):
        checkpoint.read_checkpoint(str(cut))
    with pytest.raises(ValueError, match="not a packline.train.checkpoint"):
        checkpoint.read_checkpoint(pol)
    bad_version = str(tmp_path / "v99.msgpack")
    open(bad_version, "wb").write(open(pol, "rb").read())
    _rewrite(bad_version, lambda p: p.update(version=99))
    with pytest.raises(ValueError, match="version 99"):
        load_policy(bad_version)


def test_wrong_shapes_are_refused(run_a, tmp_path):
    pol = str(tmp_path / "shape.msgpack")
    open(pol, "wb").write(open(os.path.join(run_a.out_dir, "policy.msgpack"), "rb").read())

    def widen(p):
        dense = p["params"]["params"]["actor"]["Dense_0"]
        dense["bias"] = np.zeros(9, np.float32)

    _rewrite(pol, widen)
    with pytest.raises(ValueError, match="shape"):
        load_policy(pol)
    # A checkpoint of this run does not fit a network of another size.
    bigger = TINY.replace(hidden_sizes=(16, 16))
    with pytest.raises(ValueError, match="shape"):
        ppo.train(bigger, env=toy_env, resume=run_a.out_dir, save=False, progress=False)


def test_privileged_critic_actor_reads_only_the_observation(tmp_path):
    cfg = TINY.replace(privileged_critic=True, total_env_steps=3 * 32)
    result = ppo.train(cfg, env=toy_env, out_dir=str(tmp_path), progress=False, tensorboard=False)
    assert ppo.trace_count(toy_env, cfg) == 1
    d = toy_env.obs_dim(toy_env.make_params(**cfg.env_kwargs))
    state = result.state
    assert state.norm.mean.shape == (d + 4,)
    pol = load_policy(str(tmp_path / "policy.msgpack"))
    assert pol.obs_dim == d
    jax.tree_util.tree_map(np.testing.assert_array_equal, pol.params, state.params)
    k_obs, k1, k2 = jax.random.split(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(k_obs, (16, d))
    net = ppo.make_network(cfg, d)
    outs = []
    for k in (k1, k2):  # two different privileged inputs beside the same observation
        full = jnp.concatenate([obs, jax.random.normal(k, (16, 4))], axis=-1)
        outs.append(net.apply(state.params, normalize(state.norm, full, cfg.obs_clip)))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])  # same actor output
    assert not np.allclose(outs[0][2], outs[1][2])  # the critic reads them
    expected = np.clip(np.asarray(outs[0][0])[:, 0], -1.0, 1.0)
    np.testing.assert_allclose(jax.jit(jax.vmap(pol.act))(obs), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expects observations"):
        pol.act(jnp.zeros((d + 4,)))


def _toy_with_actor_extra():
    """The toy env plus `actor_extra`: the first two critic features (level, sin)."""
    toy = types.ModuleType("toy_with_actor_extra")
    for name in dir(toy_env):
        if not name.startswith("__"):
            setattr(toy, name, getattr(toy_env, name))
    toy.actor_extra_dim = lambda params: 2
    toy.actor_extra = lambda state, params: toy_env.critic_extra(state, params)[:2]
    return toy


def test_actor_state_actor_reads_the_state_prefix_of_the_critic_features(tmp_path):
    toy = _toy_with_actor_extra()
    cfg = TINY.replace(privileged_critic=True, actor_state=True, total_env_steps=3 * 32)
    result = ppo.train(cfg, env=toy, out_dir=str(tmp_path), progress=False, tensorboard=False)
    d = toy_env.obs_dim(toy_env.make_params(**cfg.env_kwargs))
    pol = load_policy(str(tmp_path / "policy.msgpack"))
    assert pol.actor_state and pol.obs_dim == d + 2 and pol.config.actor_state
    state = result.state
    net = ppo.make_network(cfg, d + 2)
    k_obs, k1, k2 = jax.random.split(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(k_obs, (16, d + 2))

    def actor(tail):
        full = jnp.concatenate([obs, tail], axis=-1)
        return net.apply(state.params, normalize(state.norm, full, cfg.obs_clip))[0]

    base = jax.random.normal(k1, (16, 2))
    np.testing.assert_array_equal(actor(base), actor(jax.random.normal(k2, (16, 2))))
    other = obs.at[:, d:].add(1.0)  # the state features are the actor's input
    moved = net.apply(state.params, normalize(state.norm, jnp.concatenate([other, base], -1)))
    assert not np.allclose(moved[0], actor(base))
    expected = np.clip(np.asarray(actor(base))[:, 0], -1.0, 1.0)
    np.testing.assert_allclose(jax.vmap(pol.act)(obs), expected, rtol=1e-5, atol=1e-6)


def test_actor_state_needs_actor_extra_and_a_privileged_critic():
    with pytest.raises(ValueError, match="actor_extra"):
        ppo.train(
            TINY.replace(privileged_critic=True, actor_state=True),
            env=toy_env,
            save=False,
            progress=False,
        )
    with pytest.raises(ValueError, match="privileged_critic"):
        PPOConfig(actor_state=True, privileged_critic=False)


def test_privileged_critic_needs_critic_extra():
    bare = types.ModuleType("bare_toy")
    for name in ("make_params", "reset", "observe", "step", "obs_dim"):
        setattr(bare, name, getattr(toy_env, name))
    with pytest.raises(ValueError, match="critic_extra"):
        ppo.train(TINY.replace(privileged_critic=True), env=bare, save=False, progress=False)


def test_ff_prior_needs_feed_forward_action():
    with pytest.raises(ValueError, match="feed_forward_action"):
        ppo.train(
            TINY.replace(ff_prior=True, prior_frames=1), env=toy_env, save=False, progress=False
        )


def test_rollout_centres_actions_on_the_prior_only_with_ff_prior():
    from train import rollout

    prior_env = types.SimpleNamespace(feed_forward_action=lambda obs, p, n: obs[..., 0] * 0.5)
    obs = jnp.array([[0.4, 9.0], [-1.0, 9.0]])
    off = rollout.prior_action(obs, prior_env, None, TINY)
    on = rollout.prior_action(obs, prior_env, None, TINY.replace(ff_prior=True, prior_frames=1))
    np.testing.assert_array_equal(off, [0.0, 0.0])
    np.testing.assert_allclose(on, [0.2, -0.5])
    framed_env = types.SimpleNamespace(feed_forward_action=lambda o, p, n=1: o[..., 0] * n)
    three = rollout.prior_action(obs, framed_env, None, TINY.replace(ff_prior=True, prior_frames=3))
    np.testing.assert_allclose(three, [1.2, -3.0])  # prior_frames reaches the env's prior
    with pytest.raises(ValueError, match="prior_frames must be in"):
        TINY.replace(ff_prior=True, prior_frames=5)  # more than the history of 4


def _critic_setup(n_obs=5):
    net = ppo.networks.make_network((8,), -1.0)
    params = ppo.networks.init_params(net, jax.random.PRNGKey(0), n_obs)
    norm = init_norm(n_obs)
    return net, params, norm, TINY.replace(obs_clip=5.0)


def test_with_values_bootstraps_from_the_next_step_except_where_done():
    from train import rollout

    net, params, norm, cfg = _critic_setup()
    T, N = 3, 2
    obs = jax.random.normal(jax.random.PRNGKey(1), (T, N, 5))
    last_obs = jax.random.normal(jax.random.PRNGKey(2), (N, 5))
    truncated = jnp.zeros((T, N), bool).at[1, 0].set(True)
    zeros = jnp.zeros((T, N))
    tr = rollout.Transition(
        obs=obs,  # already normalised; `last_obs` is raw
        raw_obs=obs,
        action=jnp.zeros((T, N, 1)),
        log_prob=zeros,
        value=zeros,
        next_value=jnp.where(truncated, 7.0, 0.0),  # V of line 0's pre-reset obs at t=1
        reward=zeros,
        terminated=jnp.zeros((T, N), bool),
        truncated=truncated,
    )
    out = rollout.with_values(tr, last_obs, params=params, norm=norm, network=net, config=cfg)
    v = np.asarray(net.apply(params, obs)[2])
    v_last = np.asarray(net.apply(params, normalize(norm, last_obs, cfg.obs_clip))[2])
    np.testing.assert_allclose(out.value, v, rtol=1e-6, atol=1e-6)
    want = np.concatenate([v[1:], v_last[None]], axis=0)
    want[1, 0] = 7.0
    np.testing.assert_allclose(out.next_value, want, rtol=1e-6, atol=1e-6)


def test_terminal_values_only_where_done():
    from train import rollout

    net, params, norm, cfg = _critic_setup()
    next_obs = jax.random.normal(jax.random.PRNGKey(3), (3, 5))
    kw = dict(params=params, norm=norm, network=net, config=cfg)
    done = jnp.array([False, True, False])
    v = np.asarray(net.apply(params, normalize(norm, next_obs, cfg.obs_clip))[2])
    got = rollout.terminal_values(next_obs, done, **kw)
    np.testing.assert_allclose(got, [0.0, v[1], 0.0], rtol=1e-6, atol=1e-6)
    none = rollout.terminal_values(next_obs, jnp.zeros(3, bool), **kw)
    np.testing.assert_array_equal(none, np.zeros(3))


@pytest.mark.parametrize("shards", [1, 2, 4])
def test_minibatch_indices_keep_each_device_block_apart(shards):
    cfg = TINY.replace(num_envs=8, rollout_len=4, num_minibatches=2)  # batch 32
    b = cfg.batch_size
    batch = ppo.Batch(
        obs=jnp.arange(b)[:, None] * jnp.ones((1, 3)),
        action=jnp.arange(b)[:, None].astype(jnp.float32),
        log_prob=jnp.arange(b),
        advantages=jnp.arange(b),
        returns=jnp.arange(b),
    )

    def gather(key):  # the minibatches as each SGD step gathers them (ppo.epoch)
        idx = ppo.minibatch_indices(key, cfg, shards)
        return jax.tree_util.tree_map(lambda x: x[idx], batch)

    mb = gather(jax.random.PRNGKey(0))
    idx = np.asarray(mb.log_prob)
    assert idx.shape == (cfg.num_minibatches, cfg.minibatch_size)
    assert sorted(idx.ravel()) == list(range(b))  # every sample once per epoch
    np.testing.assert_array_equal(np.asarray(mb.obs)[..., 0], idx)  # fields stay aligned
    np.testing.assert_array_equal(np.asarray(mb.action)[..., 0], idx)
    per = b // shards
    share = np.repeat(np.arange(shards), per // cfg.num_minibatches)
    for m in range(cfg.num_minibatches):  # an equal share of each block, in block order
        np.testing.assert_array_equal(idx[m] // per, share)
    assert not np.array_equal(idx.ravel(), np.arange(b))  # shuffled
    other = gather(jax.random.PRNGKey(1))
    assert not np.array_equal(np.asarray(other.log_prob), idx)


def test_ff_prior_policy_acts_around_the_feed_forward(tmp_path):
    penv = pytest.importorskip("packline.env")
    from packline.config import EnvConfig

    cfg = PPOConfig(
        ff_prior=True, privileged_critic=False, hidden_sizes=(8,), history=3, prior_frames=3
    )
    p = penv.make_params(EnvConfig(history=3), **cfg.env_kwargs)
    d = penv.obs_dim(p)
    params = ppo.networks.init_params(ppo.make_network(cfg, d), jax.random.PRNGKey(0), d)
    norm = init_norm(d)
    path = save_policy(str(tmp_path / "ff.msgpack"), params, norm, cfg)
    pol = load_policy(path)
    assert pol.ff_prior
    obs = jax.random.uniform(jax.random.PRNGKey(2), (5, d), minval=-1.0, maxval=1.0)
    mean = ppo.make_network(cfg, d).apply(params, normalize(norm, obs, cfg.obs_clip))[0][:, 0]
    prior = penv.feed_forward_action(obs, p, 3, cfg.prior_kp, cfg.prior_ref)  # the default's
    want = np.clip(np.asarray(mean + prior), -1.0, 1.0)
    np.testing.assert_allclose(pol.act(obs, p), want, rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(mean)).max() > 0  # the prior is added to a real output
    with pytest.raises(ValueError, match="env params"):
        pol.act(obs)


def test_config_flags_and_json():
    import argparse

    parser = argparse.ArgumentParser()
    add_config_args(parser)
    args = parser.parse_args(
        [
            "--gamma",
            "2",
            "--delta",
            "0",
            "--history",
            "5",
            "--no-obs-matching",
            "--hidden-sizes",
            "16",
            "16",
            "--total-steps",
            "1024",
            "--lr",
            "1e-3",
            "--seed",
            "7",
            "--inflow-window-s",
            "2",
            "--dt",
            "0.1",
        ]
    )
    cfg = config_from_args(args)
    assert cfg.inflow_window_s == 2.0 and cfg.env_overrides["inflow_window_s"] == 2.0
    penv = pytest.importorskip("packline.env")
    train_cfg = penv.make_params(**cfg.env_kwargs).cfg
    assert train_cfg.inflow_steps == 2
    # The training tick sets the training lines' tick only: a policy is evaluated at
    # the evaluator's tick, so it is no env override.
    assert train_cfg.dt == 0.1 and "dt" not in cfg.env_overrides
    assert (cfg.gamma_s, cfg.delta_s, cfg.history, cfg.obs_matching) == (2.0, 0.0, 5, False)
    assert cfg.hidden_sizes == (16, 16) and cfg.total_env_steps == 1024 and cfg.seed == 7
    assert cfg.num_envs == PPOConfig().num_envs  # flags not given keep the base
    assert PPOConfig.from_dict(json.loads(cfg.to_json())) == cfg
    # A late option stays out of the JSON at its default (old files keep their bytes).
    assert "actor_state" not in cfg.to_dict()
    on = cfg.replace(actor_state=True)
    assert on.to_dict()["actor_state"] is True
    assert PPOConfig.from_dict(json.loads(on.to_json())) == on
    with pytest.raises(ValueError, match="unknown"):
        PPOConfig.from_dict({"bogus": 1})
    # The inflow source is written, and a config from before the counter read the vision.
    assert cfg.to_dict()["inflow_source"] == "counter"
    assert cfg.env_overrides["inflow_source"] == "counter"
    old = {k: v for k, v in cfg.to_dict().items() if k != "inflow_source"}
    assert PPOConfig.from_dict(old).inflow_source == "vision"
    vision = config_from_args(parser.parse_args(["--inflow-source", "vision"]))
    assert penv.make_params(**vision.env_kwargs).cfg.inflow_source == "vision"
    with pytest.raises(ValueError, match="inflow_source"):
        PPOConfig(inflow_source="camera")
    assert penv.make_params(**PPOConfig(stop_prob=0.3).env_kwargs).scenario.stop_prob == 0.3
    with pytest.raises(ValueError, match="divisible"):
        PPOConfig(num_envs=3, rollout_len=5, num_minibatches=4)


def test_cli_train_and_resume(tmp_path):
    out = str(tmp_path / "cli")
    flags = [
        "--env",
        "toy_env",
        "--history",
        "3",
        "--episode-s",
        "12",
        "--num-envs",
        "2",
        "--rollout-len",
        "8",
        "--num-minibatches",
        "2",
        "--update-epochs",
        "1",
        "--hidden-sizes",
        "8",
        "--log-every",
        "1",
        "--no-progress",
        "--no-tensorboard",
        "--no-ff-prior",
    ]
    assert ppo.main(["--out", out, "--total-steps", "32", *flags]) == 0
    assert len(read_metrics(out)) == 2
    assert (
        ppo.main(["--resume", out, "--total-steps", "64", "--no-progress", "--no-tensorboard"]) == 0
    )
    rows = read_metrics(out)
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4]
    meta, _ = checkpoint.read_checkpoint(out)
    assert meta["update"] == 4 and meta["config"]["history"] == 3


def test_learns_toy_tracking():
    cfg = PPOConfig(
        history=4,
        episode_s=64,
        num_envs=8,
        rollout_len=32,
        num_minibatches=4,
        update_epochs=4,
        total_env_steps=8 * 32 * 50,
        lr=3e-3,
        hidden_sizes=(32, 32),
        seed=0,
        log_every=10,
        ff_prior=False,
    )
    result = ppo.train(cfg, env=toy_env, save=False, progress=False)
    params = toy_env.make_params(**cfg.env_kwargs)
    keys = jax.random.split(jax.random.PRNGKey(2024), 16)
    act = make_policy(result.state.params, result.state.norm, cfg).act
    trained = evaluate(toy_env, params, act, keys, 64)["return"].mean()
    const = evaluate(toy_env, params, constant_action(0.0), keys, 64)["return"].mean()
    assert trained > 0.5 * const  # returns are negative: at least halve the loss
    assert result.rows[-1]["reward_mean"] > result.rows[0]["reward_mean"]


_SHARDED_SCRIPT = """
import jax, toy_env
from train import ppo
from train.config import PPOConfig
assert len(jax.devices()) == 2, jax.devices()
cfg = PPOConfig(history=4, episode_s=16, num_envs=4, rollout_len=8, num_minibatches=2,
                update_epochs=2, total_env_steps=4 * 32, hidden_sizes=(8, 8), ff_prior=False)
r = ppo.train(cfg, env=toy_env, save=False, progress=False)
assert ppo.trace_count(toy_env, cfg) == 1
assert r.state.rollout.obs.sharding.spec == jax.sharding.PartitionSpec("lines")
assert int(r.state.update) == 4
assert ppo.line_shards(cfg) == 2
assert ppo.line_shards(cfg.replace(num_envs=3)) == 1  # lines do not split
# lines split, but a device's 3 samples do not fill 6 minibatches evenly
assert ppo.line_shards(cfg.replace(num_envs=2, rollout_len=3, num_minibatches=6)) == 1
print("SHARDED_OK")
"""


def test_lines_sharded_over_two_cpu_devices():
    import subprocess
    import sys

    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(os.path.dirname(here))
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "PYTHONPATH": os.pathsep.join([root, here, os.environ.get("PYTHONPATH", "")]),
        "JAX_PLATFORMS": "cpu",
    }
    out = subprocess.run(
        [sys.executable, "-c", _SHARDED_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "SHARDED_OK" in out.stdout, out.stderr[-3000:]


def test_the_hinge_is_a_late_option_of_the_trainer():
    assert "mu_accel" not in PPOConfig().to_dict()  # a default policy file is unchanged
    assert "mu_accel" not in PPOConfig().env_kwargs
    cfg = PPOConfig(mu_accel=50.0)
    assert cfg.to_dict()["mu_accel"] == 50.0 and cfg.env_kwargs["mu_accel"] == 50.0
    from packline import env as penv

    assert float(penv.make_params(**cfg.env_kwargs).mu_accel) == 50.0


def test_a_file_without_the_late_options_reads_back_as_it_was_trained():
    # The default mix moved (stops, start-ups, the averaged prior); the shipped vision
    # policy, written before those options existed, still reads back as trained.
    from pathlib import Path

    import packline

    path = Path(packline.__file__).parent / "data" / "policies" / "ppo_vision.msgpack"
    old = load_policy(str(path)).config
    late = ("stop_max_s", "both_stop_prob", "surge_lo", "surge_hi", "startup_prob")
    assert [getattr(old, k) for k in late] == [8.0, 0.0, 0.0, 0.0, 0.0]
    assert (old.prior_frames, old.stop_prob) == (1, 0.0)
    new = PPOConfig()
    assert (new.prior_frames, new.startup_prob, new.stop_max_s) == (5, 0.1, 20.0)
    assert PPOConfig.from_dict(new.to_dict()) == new
    legacy = new.replace(stop_max_s=8.0, startup_prob=0.0, prior_frames=1)
    assert not {"stop_max_s", "startup_prob", "prior_frames"} & set(legacy.to_dict())
    assert PPOConfig.from_dict(legacy.to_dict()) == legacy  # absent: the legacy value
