"""The rollout's env layouts (``PPOConfig.env_one_at_a_time``): the lines one at a time
give the vmapped lines' transitions (bit for bit on these steps; not on every step of a
long run, see ``train.rollout``). The packaging line's own step in both layouts:
``tests/eval/test_bench.py``."""

from __future__ import annotations

import functools

import jax
import numpy as np
import toy_env

from train import ppo, rollout
from train.config import PPOConfig


def _same_bits(a, b) -> None:
    leaves = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    for x, y in leaves:
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_a_rollout_one_line_at_a_time_gives_the_vmapped_transitions():
    """The trainer's rollout (policy batched, resets included) in either layout, on the
    toy env: the same transitions, episode ends and final state, bit for bit, but for
    the toy's reward (and the returns summing it) to its last bit: a line's own program
    rounds ``-err**2 - 0.01 * |da|`` otherwise than vmapped lines on some steps (1 ulp,
    seen on 5 of 21 rewards; likely fused multiply-adds placed otherwise)."""
    config = PPOConfig(
        episode_s=3.0,
        history=4,
        num_envs=3,
        rollout_len=7,
        num_minibatches=1,
        hidden_sizes=(8,),
        ff_prior=False,
    )
    params = toy_env.make_params(**config.env_kwargs)
    state = ppo.init_train_state(config, toy_env, params)
    network = ppo.make_network(config, ppo.input_dims(toy_env, params, config)[0])

    def run(each):
        fn = functools.partial(
            rollout.rollout,
            network=network,
            env=toy_env,
            env_params=params,
            config=config.replace(env_one_at_a_time=each),
        )
        return jax.jit(fn)(state.params, state.norm, state.rollout, jax.random.PRNGKey(7))

    (state_a, tr_a, ends_a), (state_b, tr_b, ends_b) = run(True), run(False)
    assert float(ends_a.done.sum()) == 6.0  # every line ended twice
    np.testing.assert_allclose(tr_a.reward, tr_b.reward, rtol=1e-6)
    np.testing.assert_allclose(ends_a.ret, ends_b.ret, rtol=1e-6)
    _same_bits((state_a, tr_a.replace(reward=0.0)), (state_b, tr_b.replace(reward=0.0)))
    _same_bits(ends_a.replace(ret=0.0), ends_b.replace(ret=0.0))
