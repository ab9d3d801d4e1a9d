"""The Gymnasium adapter: check_env, seeding, equality with env.step, truncation, errors.

Every env here shares one static configuration (a short warm-up and history, room
for a 512-product trace), so the module compiles reset and step once.
"""

import subprocess
import sys
import warnings

import chex
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from eval.replay import trace_params
from packline import env, traces
from packline.wrappers.gym_env import _RESET, _STEP, ENV_ID, PacklineGymEnv, observation_bounds

KW = dict(warmup_s=10.0, history=5, trace_capacity=512)


def _trace(spacing_s: float, seconds: float) -> traces.Trace:
    """Both lanes detect a product every ``spacing_s``, lane 1 offset by half of it."""
    t0 = np.arange(0.0, seconds, spacing_s)
    times = np.concatenate([t0, t0 + spacing_s / 2])
    lanes = np.concatenate([np.zeros(t0.size, np.int32), np.ones(t0.size, np.int32)])
    order = np.argsort(times, kind="stable")
    return traces.Trace("synthetic", "synthetic.csv", times[order], lanes[order])


@pytest.fixture(scope="module")
def line():
    return PacklineGymEnv(episode_s=30.0, **KW)


def test_check_env_without_warnings():
    made = gym.make(ENV_ID, episode_s=30.0, **KW)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(made.unwrapped)
    assert [str(w.message) for w in caught] == []
    assert made.unwrapped.spec.id == ENV_ID


def test_spaces_and_default_bounds(line):
    assert line.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    space = line.observation_space
    assert space.shape == (env.obs_dim(line.params),) and space.dtype == np.float32
    assert np.all(space.low == -1.0) and np.all(space.high == 1.0)


def test_same_seed_same_episode_other_seed_other_scenario(line):
    runs = []
    for seed in (3, 3, 4):
        obs, _ = line.reset(seed=seed)
        base = np.asarray(line.state.inflow.base)
        steps = [line.step(np.array([a], np.float32)) for a in (-0.1, 0.2, -0.05)]
        runs.append((obs, base, [s[0] for s in steps], [s[1] for s in steps]))
    (o1, b1, s1, r1), (o2, b2, s2, r2), (o3, b3, _, _) = runs
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(np.stack(s1), np.stack(s2))
    assert r1 == r2
    assert not np.array_equal(b1, b3)  # another scenario: other base rates
    assert not np.array_equal(o1, o3)
    first, _ = line.reset()  # no seed: the stream goes on, a new scenario
    assert not np.array_equal(np.asarray(line.state.inflow.base), b2)
    assert first in line.observation_space


def test_step_equals_env_step(line):
    line.reset(seed=7)
    ref_step = jax.jit(env.step)
    first_info = None
    for a in (0.3, -0.2, 1.7, -0.05):
        before = line.state
        ref = ref_step(before, jnp.float32(a), line.params)
        obs, reward, terminated, truncated, info = line.step(np.array([a], np.float32))
        first_info = info if first_info is None else first_info
        chex.assert_trees_all_equal(line.state, ref[0])
        np.testing.assert_array_equal(obs, np.asarray(ref[1]))
        assert obs.dtype == np.float32 and obs.shape == line.observation_space.shape
        assert reward == float(ref[2]) and isinstance(reward, float)
        assert terminated is False and truncated is bool(ref[4])
        assert set(info) == set(ref[5])
        for k, v in ref[5].items():
            if info[k] is None:  # NaN in the env: performance before any fate is decided
                assert np.isnan(v), k
                continue
            np.testing.assert_array_equal(info[k], np.asarray(v), err_msg=k)
            assert isinstance(info[k], np.generic | np.ndarray), k
    assert any(v is None for v in first_info.values())
    assert int(line.state.counters.actions_clipped) == 1  # 1.7 was clipped by the env


def test_one_compilation_for_every_env_of_a_configuration(line):
    line.reset(seed=0)
    line.step(np.array([0.1], np.float32))
    sizes = (_RESET._cache_size(), _STEP._cache_size())
    other = PacklineGymEnv(episode_s=12.0, zeta=5.0, **KW)  # other values, same shapes
    replay = PacklineGymEnv(trace=_trace(0.5, 30.0), **KW)
    for gym_env in (other, replay, line):
        gym_env.reset(seed=1)
        for a in (0.2, -0.4, 0.0):
            gym_env.step(np.array([a], np.float32))
    assert (_RESET._cache_size(), _STEP._cache_size()) == sizes


def test_truncation_at_episode_length():
    short = PacklineGymEnv(episode_s=5.0, **KW)
    short.reset(seed=0)
    flags = [short.step(np.array([0.0], np.float32))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_bad_action_refused(line):
    fresh = PacklineGymEnv(episode_s=30.0, **KW)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(np.zeros(1, np.float32))
    line.reset(seed=1)
    for bad in (np.zeros(2, np.float32), np.zeros((1, 1), np.float32), 0.5, []):
        with pytest.raises(ValueError, match=r"shape \(1,\)"):
            line.step(bad)
    with pytest.raises(ValueError, match="numeric"):
        line.step(["fast"])


def test_bad_options_refused():
    with pytest.raises(ValueError, match="not both"):
        PacklineGymEnv(env.make_params(**KW), episode_s=30.0, dt=0.025)
    with pytest.raises(ValueError, match="episode_s"):
        PacklineGymEnv(episode_s=0.0, **KW)
    with pytest.raises(ValueError, match="render_mode"):
        PacklineGymEnv(render_mode="human", **KW)
    with pytest.raises(ValueError, match="unknown machine parameter"):
        PacklineGymEnv(belt_colour=1.0)
    with pytest.raises(ValueError, match="options"):
        PacklineGymEnv(episode_s=30.0, **KW).reset(seed=0, options={"speed": 1})


def test_trace_replayed_as_eval_runs():
    trace = traces.load_suite("validation")[0]
    cut = traces.Trace(
        "cut", trace.path, trace.times_s[trace.times_s < 40.0], trace.lanes[trace.times_s < 40.0]
    )
    replay = PacklineGymEnv(trace=cut, **KW)
    assert float(replay.params.episode_s) == 40.0  # the trace's replay length
    ref = trace_params(cut, replay.params.cfg, 512, episode_s=40.0)
    chex.assert_trees_all_equal(replay.params, ref)
    obs, _ = replay.reset(seed=5)
    np.testing.assert_array_equal(
        obs, np.asarray(env.observe(jax.jit(env.reset)(replay.key, ref), ref))
    )
    truncated, n = False, 0
    while not truncated:
        truncated = replay.step(np.array([-0.05], np.float32))[3]
        n += 1
    assert n == 40


def test_dense_trace_widens_inflow_bounds():
    dense = _trace(0.28, 60.0)  # 214/min a lane, over inflow_hi = 200
    line = PacklineGymEnv(trace=dense, **KW)
    low, high = observation_bounds(line.params)
    frame_high = high[:10]
    assert frame_high[2] > 1.0 and frame_high[3] > 1.0
    np.testing.assert_array_equal(np.delete(frame_high, [2, 3]), 1.0)
    assert np.all(low == -1.0)
    obs, _ = line.reset(seed=0)
    seen = [obs] + [line.step(np.array([0.2], np.float32))[0] for _ in range(15)]
    assert all(o in line.observation_space for o in seen)
    assert max(float(o[-8]) for o in seen) > 1.0  # the newest frame's lane-0 inflow


def test_import_packline_needs_no_gymnasium():
    code = "import sys, packline, packline.env; assert 'gymnasium' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_slot_balance_has_no_bounds():
    from packline import env as line_env

    low, high = observation_bounds(line_env.make_params(obs_imbalance=True, history=3))
    assert low.shape == (33,) and np.isinf(low[10::11]).all() and np.isinf(high[10::11]).all()
    assert np.isfinite(np.delete(low, [10, 21, 32])).all()
