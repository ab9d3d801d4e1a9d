"""The engineered controllers: the low-pass's step response, the feedback's sign, the MPC's
causality, and each under jit equal to its eager run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import controllers, delays, engineered, env, mpc
from packline.config import EnvConfig
from packline.timing import ticks
from tests.packline.helpers import synthetic_trace, trace_params

CFG = EnvConfig(warmup_s=5.0, history=5)  # test_controllers' shapes
# Four candidates (hold, counterff, each for 10 s then back or held) over the full horizon:
# a shorter one never sees a command's consequences and always holds.
SMALL_MPC = mpc.MPCConfig(candidates=4, horizon_s=46.0, spread=0.02, seg_s=10.0)


@pytest.fixture(scope="module")
def line():
    times, lanes = synthetic_trace([(200.0, 127.5)], 120.0, seed=3)
    p = trace_params(times, lanes, CFG)
    return p, jax.jit(env.reset)(jax.random.PRNGKey(0), p)


def _speed(act, state, p):
    return float(env.speed_of_action(act(state, p), p))


def test_low_pass_step_response_is_first_order(line):
    # From y0 towards a fixed input u the filter gives u + (y0 - u)(1 - dk/tau)^n; the
    # rate limit holds each step to rate x a_max x dk while the gap is larger.
    p, state = line
    d = ticks(p).delay_steps
    u = float(controllers.feed_forward_speed(state, p, counter=True))
    y0 = u - 0.06
    state = state.replace(commands=delays.init(state.commands.shape[0], y0))
    for tau, rate in ((10.0, 0.0), (4.0, 0.1)):
        s, y, limited = state, y0, y0
        for n in range(1, 13):
            y = float(engineered.filtered(u, s, p, tau, rate))
            limited += min((u - limited) / tau, rate * 0.05) if rate else 0.0
            expect = limited if rate else u + (y0 - u) * (1.0 - 1.0 / tau) ** n
            assert y == pytest.approx(expect, abs=2e-6), (tau, rate, n)
            s = s.replace(commands=delays.commit(s.commands, s.step, d, y), step=s.step + 1)
        assert abs(y - u) < abs(y0 - u)


def test_low_pass_of_a_short_time_constant_is_counterff(line):
    p, state = line
    ff = controllers.counter_feed_forward()(state, p)
    assert float(engineered.low_pass(1.0)(state, p)) == pytest.approx(float(ff), abs=1e-6)


def test_feedback_slows_the_belt_for_free_slots(line):
    # Emptying every box on the belt adds usable free slots: the imbalance grows and
    # the feedback slows the belt by kp x (its growth) x pitch / 12; kp = 0 is counterff.
    p, state = line
    empty = state.replace(
        boxes=state.boxes.replace(
            placed=jnp.zeros_like(state.boxes.placed),
            reserved=jnp.zeros_like(state.boxes.reserved),
        )
    )
    grow = float(engineered.imbalance(empty, p) - engineered.imbalance(state, p))
    assert grow > 0
    fb = engineered.feedback(kp=0.05, ref=0.0)
    drop = _speed(fb, state, p) - _speed(fb, empty, p)
    assert drop == pytest.approx(0.05 * grow * 0.4 / 12, rel=1e-4)
    more = state.replace(
        products=state.products.replace(active=jnp.ones_like(state.products.active))
    )
    assert _speed(fb, more, p) > _speed(fb, state, p)  # products with no slot: faster
    ff = controllers.counter_feed_forward()
    assert _speed(engineered.feedback(kp=0.0), empty, p) == pytest.approx(_speed(ff, empty, p))


def test_each_controller_under_jit_equals_its_eager_run(line):
    p, state = line
    step = jax.jit(env.step)
    acts = [engineered.low_pass(8.0, 0.5), engineered.feedback(0.05, 2.0, 5.0)]
    jitted = [jax.jit(a) for a in acts]
    for _ in range(4):
        out = [float(j(state, p)) for j in jitted]
        assert out == pytest.approx([float(a(state, p)) for a in acts], abs=1e-6)
        # A float32 array, not a Python float (a weak type: another program): the step
        # of test_controllers' and test_critic_features' lines, bit for bit.
        state, *_ = step(state, jnp.float32(out[0]), p)
    first = float(_mpc_actions(p, 1)[0])  # the MPC in its jitted run, and eagerly
    assert first == pytest.approx(float(mpc.mpc(SMALL_MPC)(line[1], p)), abs=1e-6)


MPC_STEPS = 120


@jax.jit
def _mpc_actions(p, n):
    """The small MPC's first ``n`` (at most ``MPC_STEPS``) commands from a reset, zeros
    after them: one compiled program for all (``n`` is an argument, so a test that needs
    the first command alone runs one step of it, not ``MPC_STEPS``)."""
    act = mpc.mpc(SMALL_MPC)
    state = env.reset(jax.random.PRNGKey(0), p)

    def body(k, carry):
        s, out = carry
        a = act(s, p)
        s, *_ = env.step(s, a, p)
        return s, out.at[k].set(a)

    return jax.lax.fori_loop(0, n, body, (state, jnp.zeros((MPC_STEPS,), jnp.float32)))[1]


def test_mpc_commands_do_not_depend_on_the_trace_beyond_the_counter():
    # The counter at k = 90 s has counted the products detected before k + 8 s = 98 s.
    # Two traces equal before 98 s (and over the first minute, the warm-up's rate) and
    # different after (lane 1 stops) give the same commands up to k, and not after
    # (the MPC follows the counted stop).
    times, lanes = synthetic_trace([(200.0, 127.5)], 150.0, seed=4)
    k, seen = 90, 98.0
    stop = (lanes == 1) & (times >= seen)
    a = np.asarray(_mpc_actions(trace_params(times, lanes, CFG), MPC_STEPS))
    b = np.asarray(_mpc_actions(trace_params(times[~stop], lanes[~stop], CFG), MPC_STEPS))
    np.testing.assert_array_equal(a[: k + 1], b[: k + 1])
    assert np.any(a[k + 1 :] != b[k + 1 :])


def test_the_mpc_levels_hold_the_command_and_offer_counterff():
    lv = np.asarray(mpc.levels(jnp.float32(0.14), jnp.float32(0.13), 16, 0.02))
    np.testing.assert_allclose(lv, [*(0.13 + 0.02 * np.linspace(-1, 1, 15)), 0.14], atol=1e-7)
    np.testing.assert_allclose(mpc.levels(0.14, 0.13, 2, 0.02), [0.13, 0.14], atol=1e-7)


def test_the_model_replaces_the_scenario(line):
    p, state = line
    ms, mp = mpc.model(state, p)
    assert bool(p.scenario.use_trace) and not bool(mp.scenario.use_trace)
    assert mp.scenario.trace_ticks.shape[1] == 1  # no trace to read
    np.testing.assert_array_equal(ms.inflow.infeed.det, state.inflow.infeed.det)
    rate = np.asarray(mpc.counted_rate(state, p))
    np.testing.assert_allclose(np.asarray(ms.inflow.base), rate)
