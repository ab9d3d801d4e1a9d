"""train.evaluate: several policies in one program give each policy's own evaluation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import toy_env

from train.evaluate import constant_action, evaluate, evaluate_each


def test_evaluate_each_gives_each_policys_evaluate():
    params = toy_env.make_params(episode_s=16.0)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    policies = [constant_action(0.5), lambda obs: jnp.tanh(3.0 * obs[0]), constant_action(-0.2)]
    together = evaluate_each(toy_env, params, policies, keys, 16)
    assert len(together) == 3
    for got, act in zip(together, policies):
        want = evaluate(toy_env, params, act, keys, 16)
        assert set(got) == set(want)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert not np.array_equal(together[0]["return"], together[2]["return"])  # policies differ
