"""The packaging line as a gymnax-style environment: ``reset`` and ``step``.

One ``step`` is one control step dk (20 ticks by default): the command chosen now
enters the delay ring for k + (gamma + delta) / dk, the committed travel table is
rebuilt, and the ticks run. Everything is a pure function of (state, action,
params), jit- and vmap-compatible; jit only at the entry points that call it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from packline import belts, delays
from packline import boxes as bx
from packline import critic_features as pv
from packline import infeed as ifd
from packline import metrics as mt
from packline import observation as ob
from packline import products as pr
from packline import robots as rbt
from packline import scenarios as sc
from packline import slot_balance as sb
from packline.batching import batched_like
from packline.config import EnvParams, make_params, matched_speed
from packline.reward import reward as penalty
from packline.scheduler import plan
from packline.timing import Ticks, ticks

__all__ = [
    "EnvState", "make_params", "reset", "reset_logged", "step", "observe", "obs_dim",
    "speed_of_action",
]  # fmt: skip


@struct.dataclass
class EnvState:
    """The whole line at a control instant."""

    key: jax.Array  # PRNG key of the episode (scenario draws)
    step: jnp.ndarray  # int32 [] control step k; t = k dk (negative in the warm-up)
    travel: jnp.ndarray  # float32 [] box belt travel at instant k, m
    v: jnp.ndarray  # float32 [] executed box belt speed at k
    v_prev: jnp.ndarray  # float32 [] executed speed at k - 1
    commands: jnp.ndarray  # float32 [L] command ring by execution step
    products: pr.ProductPool
    robots: rbt.Robots
    boxes: bx.Boxes
    inflow: sc.InflowState
    buckets: jnp.ndarray  # int32 [W, n_lanes] detections per lane in each of the last W steps
    counts: jnp.ndarray  # int32 [W, n_lanes] infeed-counter passes per lane, the last W steps
    history: jnp.ndarray  # float32 [H, F] observation frames (F = cfg.n_features), oldest first
    counters: mt.Counters


def obs_dim(params: EnvParams) -> int:
    """Length of the flat observation."""
    return params.cfg.history * params.cfg.n_features


def observe(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """Flat observation float32 [history * F], oldest frame first (F = cfg.n_features)."""
    return state.history.reshape(-1)


def critic_extra_dim(params: EnvParams) -> int:
    """Length of :func:`critic_extra`."""
    return pv.feature_count(params.cfg)


def critic_extra(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """Privileged critic features, float32 [critic_extra_dim] (training only).

    The hidden line (box fills, products, robot queues, commands in flight) and the
    randomised scenario's next seconds of inflow: see :mod:`packline.critic_features`.
    Never part of the agent's observation.
    """
    return pv.features(state, ticks(params).delay_steps, params)


def actor_extra_dim(params: EnvParams) -> int:
    """Length of :func:`actor_extra`: the first features of :func:`critic_extra`."""
    return pv.state_feature_count(params.cfg)


def actor_extra(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """The line's hidden state, float32 [actor_extra_dim] (not the spec's observation).

    Box fills, unassigned products, robot queues and commands in flight at k,
    without the scenario's future: what a policy trained with
    ``PPOConfig.actor_state`` reads after the observation, a diagnostic of how much
    the spec's observation leaves out. Equal to ``critic_extra(state,
    params)[:actor_extra_dim(params)]``.
    """
    return pv.state_features(state, ticks(params).delay_steps, params)


def speed_of_action(action, params: EnvParams) -> jnp.ndarray:
    """Map an action in [-1, 1] linearly to [v_min, v_max]."""
    return params.v_min + (action + 1.0) * 0.5 * (params.v_max - params.v_min)


def action_of_speed(speed, params: EnvParams) -> jnp.ndarray:
    """Inverse of :func:`speed_of_action`."""
    return 2.0 * (speed - params.v_min) / jnp.maximum(params.v_max - params.v_min, 1e-9) - 1.0


def clipped_action_of_speed(speed, params: EnvParams) -> jnp.ndarray:
    """The action of ``speed`` held to the belt's range [v_min, v_max] (a rule's command)."""
    return action_of_speed(jnp.clip(speed, params.v_min, params.v_max), params)


def feed_forward_action(
    obs: jnp.ndarray, params: EnvParams, frames: int = 1, kp: float = 0.0, ref: float = 56.0
) -> jnp.ndarray:
    """The action of the matched speed for the inflow the observation measured.

    Reads the inflow features (products/min over the inflow window, 10 s by default)
    back from [-1, 1], of the newest frame or averaged over the newest ``frames``
    frames of the history; a prior a policy may act around (see
    ``PPOConfig.ff_prior`` and ``PPOConfig.prior_frames``). With ``kp`` (an
    ``obs_imbalance`` observation) the speed is ``counterff:fb``'s without its filter:
    the matched speed less ``kp (e - ref)`` slots' pitch, ``e`` the newest frame's
    slot balance (:func:`packline.engineered.feedback`'s correction).

    Args:
        obs: float32 [..., D] flat observations, D >= ``obs_dim(params)`` (any
            extra trailing inputs are ignored).
        params: machine parameters.
        frames: static, 1 <= frames <= history: how many of the newest frames the
            inflow is averaged over (1: the newest frame alone).
        kp: static gain, 1/s (0: the matched speed alone); needs ``cfg.obs_imbalance``.
        ref: static set point of the slot balance, products.

    Returns:
        float32 [...] action in [-1, 1].
    """
    history, n_feat, n_lanes = params.cfg.history, params.cfg.n_features, params.cfg.n_lanes
    if not 1 <= frames <= history:
        raise ValueError(f"prior frames must be in [1, history={history}], got {frames}")
    if kp and not params.cfg.obs_imbalance:
        raise ValueError("a prior with feedback (kp) needs an obs_imbalance observation")
    framed = obs[..., : history * n_feat].reshape(obs.shape[:-1] + (history, n_feat))
    features = jnp.mean(framed[..., history - frames :, 2 : 2 + n_lanes], axis=-2)
    rate = (features + 1.0) * 0.5 * params.inflow_hi  # per min
    speed = matched_speed(jnp.sum(rate, axis=-1) / 60.0, params)
    if kp:
        balance = framed[..., -1, -1] * params.box_capacity_products
        speed = speed - kp * (balance - ref) * params.box_pitch / params.box_capacity_products
    return clipped_action_of_speed(speed, params)


def _tick(carry, i, table, step_tick, params: EnvParams, tk: Ticks):
    """One simulation tick (``i`` ticks after the control instant)."""
    pool, rb, boxes, inflow, c, arrived, passed = carry
    tick = step_tick + i
    travel = table[i]
    n_lanes = params.cfg.n_lanes
    warm = jnp.arange(2) == (tick < 0).astype(jnp.int32)  # the tag of what enters now
    boxes, out, box_over = bx.checkout_and_infeed(boxes, travel, tick, params)
    entered = (boxes.next_index > carry[2].next_index).astype(jnp.int32)
    inflow, counted, arrive = sc.arrivals(inflow, tick, tk.lead, params)
    n_new = jnp.sum(arrive).astype(jnp.int32)
    rb, boxes, packed, invalid, committed = rbt.places(rb, boxes, travel, tick, params, tk)
    rb, boxes, replanned, rejected = rbt.replan(rb, boxes, table, i, tick, params, tk)
    rb, boxes, (back, b_det, b_lane, b_warm) = rbt.picks(rb, boxes, tick, params, tk)
    pool, p_over = pr.insert(
        pool,
        jnp.concatenate([arrive, back]),
        jnp.concatenate([jnp.full((n_lanes,), tick), b_det]),
        jnp.concatenate([jnp.arange(n_lanes, dtype=jnp.int32), b_lane]),
        jnp.concatenate([jnp.full((n_lanes,), tick < 0), b_warm]),
    )
    pool, lost = pr.checkout(pool, tick, tk)
    pool, rb, boxes = plan(pool, rb, boxes, table, i, tick, inflow.seed, params, tk)
    c = c.replace(
        counted=c.counted + mt.by_tag(counted, jnp.full((n_lanes,), tick + tk.lead < 0)),
        detected=c.detected + warm * n_new,
        packed=c.packed + packed,
        lost_unpicked=c.lost_unpicked + lost,
        rejected=c.rejected + rejected,
        overflow_lost=c.overflow_lost + p_over,
        invalidated=c.invalidated + invalid,
        invalidated_committed=c.invalidated_committed + committed,
        replanned=c.replanned + replanned,
        boxes_entered=c.boxes_entered + warm * entered,
        boxes_out=c.boxes_out + out,
        box_overflow=c.box_overflow + box_over.astype(jnp.int32),
        infeed_overflow=c.infeed_overflow + inflow.infeed.dropped - carry[3].infeed.dropped,
    )
    arrived = arrived + arrive.astype(jnp.int32)
    carry = (pool, rb, boxes, inflow, c, arrived, passed + counted.astype(jnp.int32))
    return carry, arrive.astype(jnp.int32)


def _run_ticks(state: EnvState, table, params: EnvParams, tk: Ticks):
    """The ticks of one control step: (state, detections int32 [T, n_lanes])."""
    n = params.cfg.ticks_per_step
    step_tick = state.step * n
    lanes = params.cfg.n_lanes
    carry = (
        state.products,
        state.robots,
        state.boxes,
        state.inflow,
        state.counters,
        *batched_like((jnp.zeros((lanes,), jnp.int32),) * 2, state.counts),
    )
    carry, detections = jax.lax.scan(
        lambda cr, i: _tick(cr, i, table, step_tick, params, tk), carry, jnp.arange(n)
    )
    pool, rb, boxes, inflow, c, arrived, passed = carry
    return state.replace(
        products=pool,
        robots=rb,
        boxes=boxes,
        inflow=inflow,
        counters=c,
        buckets=jnp.concatenate([state.buckets[1:], arrived[None]], axis=0),
        counts=jnp.concatenate([state.counts[1:], passed[None]], axis=0),
    ), detections


def advance(state: EnvState, speed, params: EnvParams, tk: Ticks):
    """Commit ``speed`` (m/s) for k + d and run one control step.

    Returns:
        (state, table, log): the state at k + 1 (observation history included), the
        committed travel table used (float32 [S*T+1] from instant k), and what the
        step did: ``detections`` int32 [T, n_lanes] (the vision's, per tick and lane),
        ``executing`` float32 [] (the command executing in [k, k + 1)) and ``speed``
        float32 [] (the executed speed at k).
    """
    cfg = params.cfg
    k = state.step
    commands = delays.commit(state.commands, k, tk.delay_steps, speed)
    targets = delays.targets(commands, k, k + tk.delay_steps, cfg.segments)
    table, v_next = belts.travel_table(state.travel, state.v, targets, params)
    log = dict(executing=targets[0], speed=state.v)
    state, log["detections"] = _run_ticks(state.replace(commands=commands), table, params, tk)
    counters = mt.add_accel(state.counters, v_next, state.v, k >= 0, params.a_max, cfg.control_s)
    state = state.replace(
        step=k + 1,
        travel=table[cfg.ticks_per_step],
        v=v_next,
        v_prev=state.v,
        counters=counters,
        inflow=sc.update_rate(state.inflow, (k + 1) * cfg.ticks_per_step + tk.lead, params),
    )
    newest = k + tk.delay_steps
    speeds = jnp.array(
        [
            [delays.latest(commands, newest), delays.latest(commands, newest, 1)],
            [state.v, state.v_prev],
        ]
    )
    fr = ob.frame(
        speeds,
        jnp.sum(inflow_buckets(state, params), axis=0),
        state.products,
        state.boxes,
        table,
        cfg.ticks_per_step,
        state.step * cfg.ticks_per_step,
        params,
        _balance(state, params),
    )
    return state.replace(history=ob.push(state.history, fr)), table, log


def slot_balance(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """:func:`packline.slot_balance.imbalance` of the line at k (float32 [], products):
    usable free slots against the products known for them."""
    return sb.imbalance(
        state.boxes, state.travel, state.counts, state.inflow.infeed, state.products, params
    )


def _balance(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """The slot balance the frame reads with ``cfg.obs_imbalance`` (float32 [])."""
    if not params.cfg.obs_imbalance:
        return jnp.float32(0.0)
    return slot_balance(state, params)


def inflow_buckets(state: EnvState, params: EnvParams) -> jnp.ndarray:
    """What the agent's inflow features count, int32 [W, n_lanes] per step and lane.

    The infeed counter's passes (``cfg.inflow_source == "counter"``, the spec) or the
    vision's detections (``"vision"``, the paper's literal features).
    """
    return state.counts if params.cfg.inflow_source == "counter" else state.buckets


def warm_speed(inflow: sc.InflowState, params: EnvParams) -> jnp.ndarray:
    """Box belt speed of the warm-up: matched to its inflow unless set."""
    matched = matched_speed(jnp.sum(inflow.warm_rate), params)
    return jnp.where(params.warm_speed >= 0, params.warm_speed, matched)


def reset(key: jax.Array, params: EnvParams) -> EnvState:
    """A warm line at t = 0: :func:`reset_logged` without its log."""
    return _reset(key, params, 0)[0]


def reset_logged(key: jax.Array, params: EnvParams):
    """A warm line at t = 0: a new scenario drawn from ``key``, after the warm-up.

    The warm-up runs ``params.warmup_steps`` control steps of steady inflow at the
    scenario's mean rate over its first minute, with the box belt at the matched
    speed and the delay ring filled with it; what entered then is tagged and left
    out of every metric. The infeed starts full (the detections of the warm-up's
    first ``counter_lead_s``), and in the warm-up's last ``counter_lead_s`` the
    counter counts the scenario's first products. The counter's window starts with
    the passes of the products on that full infeed, so its counts are those of a
    running line from the first step (``config.validate`` refuses a warm-up too
    short for the window to be full at t = 0: ``warmup_s + counter_lead_s <
    inflow_window_s``).

    A start-up episode (``scenario.startup_prob``, :func:`packline.scenarios.episode_kind`)
    starts empty instead: the warm-up has no inflow (no product on the belts or the
    infeed at t = 0), its box belt runs at rest or at the nominal speed (half each),
    and the inflow ramps up from zero, passing the counter from t = 0.

    With ``cfg.warmup_array`` the warm-up's length is ``params.warmup_steps`` (an
    array: lines of several warm-ups run in one program) and its log holds
    ``cfg.warmup_steps`` rows, the first of them (rows past a shorter warm-up stay
    zero); otherwise it is ``cfg.warmup_steps``, a static loop.

    Returns:
        (state, log): the line at t = 0 and the warm-up's steps as :func:`advance`
        logs them, each leaf with a leading axis of ``cfg.warmup_steps``.
    """
    return _reset(key, params, params.cfg.warmup_steps)


def _reset(key: jax.Array, params: EnvParams, log_rows: int):
    """:func:`reset_logged`, its log ``log_rows`` long (0: no log)."""
    cfg = params.cfg
    tk = ticks(params)
    n_warm = params.warmup_steps if cfg.warmup_array else cfg.warmup_steps
    k_scen, k_state = jax.random.split(key)
    first_tick = -n_warm * cfg.ticks_per_step
    inflow, counted = sc.fill_infeed(sc.draw(k_scen, params), first_tick, tk.lead, params)
    kind = sc.episode_kind(inflow.seed, params)
    v_start = jnp.clip(
        jnp.where(kind.belt_moving, params.v_nominal, 0.0), params.v_min, params.v_max
    )
    v0 = jnp.where(kind.startup, v_start, warm_speed(inflow, params))
    state = EnvState(
        key=k_state,
        step=jnp.int32(-n_warm),
        travel=jnp.float32(0.0),
        v=v0,
        v_prev=v0,
        commands=delays.init(cfg.max_delay_steps + 4, v0),
        products=pr.init(cfg.product_capacity),
        robots=rbt.init(cfg.queue_capacity, cfg.n_robots),
        boxes=bx.init(cfg.box_capacity, cfg.n_layers),
        inflow=inflow,
        buckets=jnp.zeros((cfg.inflow_steps, cfg.n_lanes), jnp.int32),
        counts=ifd.window_counts(
            inflow.infeed, first_tick, tk.lead, cfg.ticks_per_step, cfg.inflow_steps
        ),
        history=jnp.zeros((cfg.history, cfg.n_features), jnp.float32),
        counters=mt.init().replace(counted=counted, infeed_overflow=inflow.infeed.dropped),
    )
    # The line's contents, batched as the scenario is (see batching.batched_like); the
    # step counter stays as it is (a cond reads it).
    state = batched_like(state.replace(step=None), (k_state, inflow)).replace(step=state.step)
    if not cfg.warmup_array:  # the static loop the shipped policies trained with

        def warm_scan(s, _):
            s, _, row = advance(s, v0, params, tk)
            return s, row

        return jax.lax.scan(warm_scan, state, None, length=cfg.warmup_steps)
    shapes = jax.eval_shape(lambda s: advance(s, v0, params, tk)[2], state)
    log = jax.tree_util.tree_map(lambda a: jnp.zeros((log_rows,) + a.shape, a.dtype), shapes)

    def warm_step(i, carry):
        s, log = carry
        s, _, row = advance(s, v0, params, tk)
        if log_rows:
            log = jax.tree_util.tree_map(lambda b, r: b.at[i].set(r, mode="drop"), log, row)
        return s, log

    return jax.lax.fori_loop(0, n_warm, warm_step, (state, log))


def step(state: EnvState, action, params: EnvParams):
    """Advance one control step with ``action`` in [-1, 1].

    A NaN or infinite action is counted in ``actions_nonfinite`` and the previous
    command is held; an action outside [-1, 1] is clipped and counted in
    ``actions_clipped``.

    Returns:
        (state, obs, reward, terminated, truncated, info).
    """
    tk = ticks(params)
    action = jnp.asarray(action, jnp.float32)
    finite = jnp.isfinite(action)
    clipped = finite & (jnp.abs(action) > 1.0)
    prev = delays.latest(state.commands, state.step - 1 + tk.delay_steps)
    speed = jnp.where(finite, speed_of_action(jnp.clip(action, -1.0, 1.0), params), prev)
    c0 = state.counters.replace(
        actions_clipped=state.counters.actions_clipped + clipped.astype(jnp.int32),
        actions_nonfinite=state.counters.actions_nonfinite + (~finite).astype(jnp.int32),
    )
    before = c0
    state, _, log = advance(state.replace(counters=c0), speed, params, tk)
    c = state.counters
    lost = jnp.sum(mt.lost(c) - mt.lost(before))
    empty = jnp.sum(c.boxes_out[1] - before.boxes_out[1])
    partial = jnp.sum(c.boxes_out[2] - before.boxes_out[2])
    r = penalty(lost, empty, partial, speed - prev, params)
    episode_steps = jnp.round(params.episode_s / params.cfg.control_s).astype(jnp.int32)
    truncated = state.step >= episode_steps
    info = dict(
        lost_products=lost,
        lost_empty_boxes=empty,
        lost_partial_boxes=partial,
        packed_products=jnp.sum(c.packed - before.packed),
        performance_pct=mt.summary(c)["performance_pct"],
        episode_step=state.step,
        detections=log["detections"],  # int32 [T, n_lanes]: the vision's, per tick and lane
        executing_speed=log["executing"],  # float32 []: the command executing in [k, k+1)
    )
    return state, observe(state, params), r, jnp.bool_(False), truncated, info


def in_machine(state: EnvState):
    """Products and boxes in the machine, counted directly (int32 [2] each, by tag)."""
    products = pr.count(state.products) + rbt.count(state.robots)
    return products, bx.count(state.boxes)


def balance(state: EnvState):
    """Conservation residuals (int32 [2] each, by tag): zero when it holds.

    products: detected - packed - lost - in the machine;
    boxes: entered - out - in the machine.
    """
    c = state.counters
    products, boxes = in_machine(state)
    p = c.detected - c.packed - mt.lost(c) - products
    b = c.boxes_entered - jnp.sum(c.boxes_out, axis=0) - boxes
    return p, b


def infeed_balance(state: EnvState) -> jnp.ndarray:
    """The infeed's account (int32 [2], by tag): zero when it holds.

    counted - detected - on the infeed - dropped (``infeed_overflow``, products
    counted while the infeed's ring was full: 0 in a valid configuration).
    """
    c = state.counters
    return c.counted - c.detected - sc.on_infeed(state.inflow) - c.infeed_overflow
