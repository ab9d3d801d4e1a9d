"""Every shipped machine runs the same line: shapes from its file, jit equals eager, vmap
equals a loop, conservation every tick and per tag, the observation's lanes, and the
scheduler's rules on hand-built lines (issue 39, item 7)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import boxes as bx
from packline import controllers as pc
from packline import critic_features as pv
from packline import env, scheduler
from packline import products as pr
from packline import robots as rbt
from packline.config import EnvConfig, machine_config
from packline.machine import load_machine
from packline.timing import ticks

MACHINES = ["tray", "wide", "tall"]
# One control step a tick (the state inspected after every tick), no planned delay: the
# line of every test below but the hand-built ones, so that the jit, vmap and
# conservation tests share one reset and one step program per machine. The command
# ring holds the 1-s control delay (20 ticks) and no more: the travel table's segments
# (max_delay_steps + 4) set how long the step takes to compile.
TICK = EnvConfig(control_s=0.05, max_delay_steps=20, warmup_s=30.0, history=2)


@pytest.fixture(scope="module", params=MACHINES)
def name(request):
    return request.param


@pytest.fixture(scope="module")
def params(name):
    return env.make_params(TICK, machine=name, gamma_s=1.0, delta_s=0.0)


def test_shapes_follow_the_machine_file(name, params):
    m = load_machine(name)
    cfg = params.cfg
    assert (cfg.n_lanes, cfg.n_robots, cfg.n_layers, cfg.n_patterns) == (
        m.n_lanes,
        m.n_robots,
        m.n_layers,
        m.n_patterns,
    )
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0), params)
    assert s.robots.free.shape == (m.n_robots,)
    assert s.robots.q_pick.shape == (m.n_robots, cfg.queue_capacity)
    assert s.boxes.placed.shape == (cfg.box_capacity, m.n_layers)
    assert s.boxes.bottom_last.shape == (cfg.box_capacity * (m.n_layers - 1),)
    assert s.inflow.rate.shape == (m.n_lanes,)
    assert s.inflow.infeed.det.shape == (m.n_lanes, cfg.infeed_capacity)
    assert s.counts.shape == (cfg.inflow_steps, m.n_lanes)
    assert s.history.shape == (cfg.history, 8 + m.n_lanes)
    assert env.obs_dim(params) == cfg.history * (8 + m.n_lanes)
    want = cfg.box_capacity * (3 + m.n_layers) + pv.PRODUCT_BINS + 2 * m.n_robots
    assert env.actor_extra_dim(params) == want + cfg.max_delay_steps + 1
    assert env.critic_extra_dim(params) == env.actor_extra_dim(params) + 41 * m.n_lanes


@pytest.fixture(scope="module")
def compiled(params):
    """The line's jitted reset and step (compiled once per machine)."""
    return jax.jit(env.reset), jax.jit(env.step)


def test_jit_equals_eager(params, compiled):
    reset_j, step_j = compiled
    s = reset_j(jax.random.PRNGKey(0), params)
    a = jnp.float32(0.3)
    chex.assert_trees_all_close(env.step(s, a, params), step_j(s, a, params))


def test_vmap_equals_loop_and_the_observation_counts_each_lane(params, compiled):
    reset_j, step_j = compiled
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    act = pc.counter_feed_forward()
    lines = [reset_j(k, params) for k in keys]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *lines)  # the lines' own resets
    step_v = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)))
    for _ in range(6):
        actions = jnp.stack([act(s, params) for s in lines])
        out = [step_j(s, a, params) for s, a in zip(lines, actions)]
        lines = [o[0] for o in out]
        batch, obs_v, *_ = step_v(batch, actions, params)
        for i, o in enumerate(out):
            chex.assert_trees_all_close(jax.tree.map(lambda x, i=i: x[i], batch), o[0], atol=1e-6)
            chex.assert_trees_all_close(obs_v[i], o[1], atol=1e-6)
    s, obs = lines[0], out[0][1]
    n, f = params.cfg.n_lanes, params.cfg.n_features
    frame = np.asarray(obs).reshape(params.cfg.history, f)[-1]
    counted = np.asarray(s.counts).sum(axis=0) * 60.0 / params.cfg.inflow_window_s
    np.testing.assert_allclose(frame[2 : 2 + n], 2.0 * counted / 200.0 - 1.0, atol=1e-6)
    assert np.all(counted > 0)  # every lane delivers
    ff = env.feed_forward_action(obs, params)
    speed = float(pc.feed_forward_speed(s, params, counter=True))
    assert float(ff) == pytest.approx(float(env.clipped_action_of_speed(speed, params)), abs=1e-5)


@jax.jit
def _residuals(s):
    """The conservation residuals (products, boxes, infeed: int32 [2]) and the counter of
    detected products (int32 [2]) of a state, by tag."""
    return (*env.balance(s), env.infeed_balance(s), s.counters.detected)


def test_conservation_every_tick_and_tag(params, compiled):
    reset_j, step_j = compiled  # the module's programs, a step per tick
    n = 1600  # 80 s of ticks, the belt's speed random from tick to tick
    actions = jax.random.uniform(jax.random.PRNGKey(5), (n,), minval=-1, maxval=1)
    s, rows = reset_j(jax.random.PRNGKey(3), params), []
    for a in np.asarray(actions):
        s = step_j(s, jnp.float32(a), params)[0]
        rows.append(_residuals(s))  # after every tick
    p, b, infeed, detected = (np.stack(x) for x in zip(*jax.device_get(rows)))
    np.testing.assert_array_equal(np.asarray(p), 0)
    np.testing.assert_array_equal(np.asarray(b), 0)
    np.testing.assert_array_equal(np.asarray(infeed), 0)
    assert int(detected[-1, 0]) > 100 and int(detected[-1, 1]) > 0  # both tags seen
    assert int(s.counters.packed[0]) > 0


# ------------------------------------------------------------------ hand-built lines


def _line(name):
    """A still box belt holding a box every pitch from checkout back to the infeed, one
    unassigned product at the planning point, idle robots."""
    params = env.make_params(machine=name)
    cfg, tk = params.cfg, ticks(params)
    pitch = float(params.box_pitch)
    span = float(params.box_checkout_x - params.box_infeed_x)
    count = int(span / pitch)
    travel = jnp.float32(span - 0.01)  # box 0 just before checkout
    boxes = bx.init(cfg.box_capacity, cfg.n_layers)
    slots = jnp.arange(cfg.box_capacity)
    boxes = boxes.replace(
        index=jnp.where(slots < count, slots, -1).astype(jnp.int32),
        active=slots < count,
        bottom_last=jnp.full(boxes.bottom_last.shape, -(2**30), jnp.int32),
        next_index=jnp.int32(count),
    )
    n_table = cfg.segments * cfg.ticks_per_step + 1
    table = jnp.full((n_table,), travel)  # the belt stands: what is in a window stays
    tick = jnp.int32(1000)
    det = tick - tk.plan
    pool = pr.init(cfg.product_capacity)
    pool, _ = pr.insert(
        pool, jnp.array([True]), jnp.array([det]), jnp.array([0]), jnp.array([False])
    )
    robots = rbt.init(cfg.queue_capacity, cfg.n_robots)
    return params, tk, pool, robots, boxes, table, tick, travel


def _attempt(params, tk, pool, robots, boxes, table, tick):
    return scheduler.attempt(pool, robots, boxes, table, 0, tick, jnp.uint32(0), params, tk)


def _in_window(boxes, travel, params, r):
    lo, hi = rbt.window(params)
    x = np.asarray(bx.box_x(boxes.index, travel, params))
    return np.asarray(boxes.active) & (x >= float(lo[r])) & (x <= float(hi[r]))


def test_one_product_goes_to_the_first_robot_of_the_bottom_layer(name):
    params, tk, pool, robots, boxes, table, tick, travel = _line(name)
    pool, robots, boxes = _attempt(params, tk, pool, robots, boxes, table, tick)
    booked = np.asarray(robots.q_tail)
    assert booked.tolist() == [1] + [0] * (params.cfg.n_robots - 1)  # R1: layer 0, pattern 0
    assert not bool(pool.active.any())
    reach = _in_window(boxes, travel, params, 0)
    pattern0 = np.asarray(boxes.index) % params.cfg.n_patterns == 0
    oldest = np.asarray(boxes.index)[reach & pattern0].min()  # the most downstream
    assert int(robots.q_box[0, 0]) == oldest
    reserved = np.asarray(boxes.reserved)
    assert reserved.sum() == 1 and reserved[oldest, 0] == 1


def test_a_layer_is_completed_before_the_next_is_started(name):
    params, tk, pool, robots, boxes, table, tick, travel = _line(name)
    bottom = np.asarray(params.robot_layer) == 0
    busy = robots.replace(free=jnp.where(jnp.asarray(bottom), tick + 10_000, robots.free))
    if params.cfg.n_layers == 1:  # tray: no layer above; every robot is a bottom robot
        _, rb, _ = _attempt(params, tk, pool, busy, boxes, table, tick)
        assert int(rb.q_tail.sum()) == 0
        return
    # Every bottom robot busy and every bottom layer empty: no upper robot may take it.
    _, rb, _ = _attempt(params, tk, pool, busy, boxes, table, tick)
    assert int(rb.q_tail.sum()) == 0
    # The bottom of one box in reach of the first layer-1 robot placed: that robot books it.
    r = int(np.argmax(np.asarray(params.robot_layer) == 1))
    p = int(params.robot_pattern[r])
    reach = _in_window(boxes, travel, params, r) & (
        np.asarray(boxes.index) % params.cfg.n_patterns == p
    )
    box = int(np.asarray(boxes.index)[reach].min())
    placed = boxes.placed.at[box, 0].set(params.slots_per_layer)
    _, rb, b2 = _attempt(params, tk, pool, busy, boxes.replace(placed=placed), table, tick)
    assert np.asarray(rb.q_tail).tolist() == [int(i == r) for i in range(params.cfg.n_robots)]
    assert int(rb.q_box[r, 0]) == box and int(b2.reserved[box, 1]) == 1


def test_products_are_lost_past_the_last_robots_pick_window(name):
    params, tk, pool, robots, boxes, table, tick, travel = _line(name)
    m = load_machine(name)
    assert int(tk.checkout) == round((m.robot_x[-1] + m.pick_half) / m.v_product / 0.05)
    busy = robots.replace(free=jnp.full(robots.free.shape, tick + 10_000))
    pool, rb, _ = _attempt(params, tk, pool, busy, boxes, table, tick)
    assert int(rb.q_tail.sum()) == 0 and bool(pool.active.any())
    det = int(pool.det[0])
    kept, lost = pr.checkout(pool, jnp.int32(det + int(tk.checkout) - 1), tk)
    assert int(lost.sum()) == 0 and bool(kept.active.any())
    gone, lost = pr.checkout(pool, jnp.int32(det + int(tk.checkout)), tk)
    assert lost.tolist() == [1, 0] and not bool(gone.active.any())


def test_machine_config_keeps_explicit_choices():
    cfg = machine_config("wide", EnvConfig(history=5, dt=0.025))
    assert (cfg.history, cfg.dt, cfg.n_lanes, cfg.max_delay_steps) == (5, 0.025, 3, 17)
