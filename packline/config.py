"""Static configuration (shapes) and array-valued machine parameters.

Two tiers, as in Jumanji/gymnax:

* :class:`EnvConfig` holds Python numbers that fix array shapes and loop lengths
  (capacities, buffer lengths, the tick and the control period). Changing one
  recompiles.
* :class:`EnvParams` holds every machine number of ``shared/design/machine.md`` as
  arrays, so that a sweep can ``vmap`` over them. It carries its ``EnvConfig`` as a
  static (non-pytree) field.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from flax import struct

from packline.machine import load_machine

# Every module reads the layout of its own line from EnvConfig (LAYOUT_FIELDS).
LAYOUT_FIELDS = ("n_lanes", "n_robots", "n_layers", "n_patterns")
N_FEATURES = 10  # the reference's frame: 8 + one inflow feature per lane
FRAME_FIXED = 8  # features of a frame besides the inflow features (6 values, 3 flags, - 1)
INFLOW_SOURCES = ("counter", "vision")
PRODUCT_HEADWAY_S = 0.34  # the reference machine's minimum gap of one lane (170 mm at v_P)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Shape-fixing configuration (hashable, static under jit).

    Attributes:
        n_lanes: product lanes (each with its counter, inflow and trace column).
        n_robots: robots along the product belt, in the order of x.
        n_layers: layers of a box.
        n_patterns: box patterns (box n takes pattern n mod n_patterns).
        dt: simulation tick in seconds (loop lengths depend on it).
        control_s: control step dk in seconds; must be a whole number of ticks.
        warmup_s: warm-up before t = 0, whole control steps.
        product_capacity: slots for unassigned products on the product belt.
        queue_capacity: future bookings each robot can hold.
        box_capacity: box slots on the box belt (ring, FIFO).
        max_delay_steps: largest (gamma + delta) / dk the command ring supports.
        history: control steps of observation history.
        plan_attempts: planning attempts per tick (new and retried products).
        replan_candidates: candidate instants tried by one re-plan (spread over hold).
        inflow_window_s: window of the inflow measurement, whole control steps.
        trace_capacity: padded length of a replayed trace per lane.
        scenario_events: randomised dips, gaps and stoppages per lane per episode
            (slots of each kind).
        infeed_capacity: products one lane's infeed (counter to vision) can hold.
        inflow_source: what the agent's inflow features count: ``"counter"`` (the
            infeed counter, ``counter_lead_s`` ahead of the vision; the spec) or
            ``"vision"`` (the detections, the paper's literal features; an ablation).
        obs_imbalance: the frame ends with one more feature, the box slots' balance
            (:func:`packline.slot_balance.imbalance` in boxes' worth of slots, what
            ``counterff:fb`` feeds back on; not the spec's observation, opt-in).
        warmup_array: the warm-up's length is ``EnvParams.warmup_steps`` (an array:
            lines of several warm-ups share one program, ``eval.sweeps``) instead of
            ``warmup_s`` (a static loop, the default: the program the shipped
            policies were trained with, bit for bit). Both give the same line.
    """

    n_lanes: int = 2
    n_robots: int = 4
    n_layers: int = 2
    n_patterns: int = 2
    dt: float = 0.05
    control_s: float = 1.0
    warmup_s: float = 60.0
    product_capacity: int = 96
    queue_capacity: int = 16
    box_capacity: int = 16
    max_delay_steps: int = 12
    history: int = 30
    plan_attempts: int = 3
    replan_candidates: int = 8
    inflow_window_s: float = 10.0
    trace_capacity: int = 1
    scenario_events: int = 8
    infeed_capacity: int = 32
    inflow_source: str = "counter"
    obs_imbalance: bool = False
    warmup_array: bool = False

    def __post_init__(self):
        for name in LAYOUT_FIELDS:
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {getattr(self, name)!r}")
        if self.inflow_source not in INFLOW_SOURCES:
            raise ValueError(
                f"inflow_source must be one of {INFLOW_SOURCES}, got {self.inflow_source!r}"
            )
        if self.dt <= 0 or self.control_s <= 0:
            raise ValueError(f"dt and control_s must be positive, got {self.dt}, {self.control_s}")
        for name in ("control_s", "warmup_s", "inflow_window_s"):
            ratio = getattr(self, name) / (self.dt if name == "control_s" else self.control_s)
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                unit = "dt" if name == "control_s" else "control_s"
                raise ValueError(f"{name}={getattr(self, name)} must be a whole multiple of {unit}")

    @property
    def n_features(self) -> int:
        """Features of one observation frame: 8, one inflow feature per lane, and the
        slot balance with ``obs_imbalance``."""
        return FRAME_FIXED + self.n_lanes + int(self.obs_imbalance)

    @property
    def ticks_per_step(self) -> int:
        """Ticks in one control step."""
        return round(self.control_s / self.dt)

    @property
    def warmup_steps(self) -> int:
        return round(self.warmup_s / self.control_s)

    @property
    def inflow_steps(self) -> int:
        return round(self.inflow_window_s / self.control_s)

    @property
    def segments(self) -> int:
        """Control segments covered by the committed-travel table."""
        return self.max_delay_steps + 4


@struct.dataclass
class ScenarioParams:
    """Where the inflow comes from: a replayed trace or in-graph randomisation.

    Attributes:
        use_trace: bool [] replay ``trace_ticks`` instead of randomising.
        trace_ticks: int32 [n_lanes, C] detection ticks per lane (t = 0 at tick 0),
            padded with a large sentinel.
        trace_len: int32 [n_lanes] valid entries per lane.
        warm_rate: float32 [n_lanes] products/s of the warm-up when replaying (mean over
            the trace's first minute); ignored when randomising.
        rate_lo, rate_hi: float32 [] per-lane base rate range, products/min.
        cv_lo, cv_hi: float32 [] interarrival spread range (shifted exponential mix).
        drift_amp, osc_amp, step_amp: float32 [] maximum relative amplitudes.
        dip_depth: float32 [] maximum relative dip depth.
        gap_min_s, gap_max_s: float32 [] length range of a short one-lane gap, s
            (no catch-up; 0 ``gap_max_s``: none).
        stop_max_s: float32 [] longest one-lane stoppage, s (followed by a catch-up).
        event_prob: float32 [] probability that each dip and each gap slot is active.
        stop_prob: float32 [] probability that each stoppage slot is active (0: off).
        steady: bool [] steady inflow only (interarrival jitter ``cv_lo``), no events.
        both_stop_prob: float32 [] probability that an active stoppage of lane 0
            stops both lanes (lane 1 the same length, up to 5 s earlier or later;
            0: one-lane stoppages only, as before).
        surge_lo, surge_hi: float32 [] range of a stoppage's catch-up rate, as a
            multiple of the lane's rate (the stop set's 1.2), drawn per lane and
            episode, never faster than the minimum headway; 0: at the minimum
            headway, as before.
        startup_prob: float32 [] probability that an episode is a start-up: an empty
            line (no product on the belts or the infeed, the box belt at rest or at
            its nominal speed) whose inflow ramps up from zero (0: none).
        ramp_lo_s, ramp_hi_s: float32 [] range of a start-up's ramp, s.
        rec_ticks: int32 [R, n_lanes, C] detection ticks of R recordings a training
            episode may replay windows of (``train.recordings``; R = 0: none),
            padded with a large sentinel.
        rec_first: int32 [R, n_lanes, S] index of each lane's first detection at or
            after each whole second s of a recording.
        rec_len: int32 [R, n_lanes] valid entries per lane.
        rec_span_s: int32 [R] a recording's duration, whole seconds.
        rec_fraction: float32 [] probability that an episode replays a window of
            a recording (needs R > 0).
    """

    use_trace: jnp.ndarray
    trace_ticks: jnp.ndarray
    trace_len: jnp.ndarray
    warm_rate: jnp.ndarray
    rate_lo: jnp.ndarray
    rate_hi: jnp.ndarray
    cv_lo: jnp.ndarray
    cv_hi: jnp.ndarray
    drift_amp: jnp.ndarray
    osc_amp: jnp.ndarray
    step_amp: jnp.ndarray
    dip_depth: jnp.ndarray
    gap_min_s: jnp.ndarray
    gap_max_s: jnp.ndarray
    stop_max_s: jnp.ndarray
    event_prob: jnp.ndarray
    stop_prob: jnp.ndarray
    steady: jnp.ndarray
    both_stop_prob: jnp.ndarray
    surge_lo: jnp.ndarray
    surge_hi: jnp.ndarray
    startup_prob: jnp.ndarray
    ramp_lo_s: jnp.ndarray
    ramp_hi_s: jnp.ndarray
    rec_ticks: jnp.ndarray
    rec_first: jnp.ndarray
    rec_len: jnp.ndarray
    rec_span_s: jnp.ndarray
    rec_fraction: jnp.ndarray


@struct.dataclass
class EnvParams:
    """Array-valued machine parameters (all float32 [] unless noted).

    Layout is one axis in metres; both belts run towards +x.
    """

    cfg: EnvConfig = struct.field(pytree_node=False)
    scenario: ScenarioParams = None
    v_product: jnp.ndarray = None  # product belt speed, m/s
    product_headway_s: jnp.ndarray = None  # min time between products of one lane
    counter_lead_s: jnp.ndarray = None  # infeed counter -> vision, s (4.0 m at v_P)
    robot_x: jnp.ndarray = None  # float32 [R] robot centres, increasing
    robot_pattern: jnp.ndarray = None  # int32 [R] box pattern served (box n: n mod P)
    robot_layer: jnp.ndarray = None  # int32 [R] layer filled (0 bottom .. L - 1 top)
    pick_half: jnp.ndarray = None  # half length of a pick window, m
    place_half: jnp.ndarray = None  # half length of a place window, m
    plan_x: jnp.ndarray = None  # planning point
    product_checkout_x: jnp.ndarray = None
    box_infeed_x: jnp.ndarray = None
    box_checkout_x: jnp.ndarray = None
    box_pitch: jnp.ndarray = None  # m of box-belt travel between boxes
    slots_per_layer: jnp.ndarray = None  # int32
    cycle_s: jnp.ndarray = None  # robot cycle
    pick_at_s: jnp.ndarray = None  # pick instant into the cycle
    cycle_cv: jnp.ndarray = None  # jitter coefficient of variation (0: off)
    cycle_min_s: jnp.ndarray = None
    hold_s: jnp.ndarray = None  # longest hold of a product waiting for a slot
    v_min: jnp.ndarray = None
    v_max: jnp.ndarray = None
    a_drive: jnp.ndarray = None  # drive's physical acceleration limit, m/s^2
    a_max: jnp.ndarray = None  # smooth-control requirement, m/s^2
    gamma_s: jnp.ndarray = None  # control delay
    delta_s: jnp.ndarray = None  # planned delay
    obs_matching: jnp.ndarray = None  # bool: observe k + gamma + delta
    nominal_rate: jnp.ndarray = None  # products/min per lane of the nominal speed
    warm_speed: jnp.ndarray = None  # m/s during warm-up; < 0: matched to warm inflow
    # int32 [] control steps of the warm-up before t = 0 (where the boxes stand when
    # the run starts: the box phase); cfg.warmup_s's by default, an array so that
    # lines of several warm-ups share one compiled program (eval.sweeps)
    warmup_steps: jnp.ndarray = None
    inflow_hi: jnp.ndarray = None  # products/min mapped to +1
    mu_prod: jnp.ndarray = None
    mu_box: jnp.ndarray = None
    mu_partial: jnp.ndarray = None
    zeta: jnp.ndarray = None
    mu_accel: jnp.ndarray = None  # per m/s of a command change over a_max x dk (0: the spec's)
    episode_s: jnp.ndarray = None  # episode length (truncation)

    @property
    def v_nominal(self) -> jnp.ndarray:
        """Box belt speed matched to the nominal inflow, m/s."""
        return matched_speed(float(self.cfg.n_lanes) * self.nominal_rate / 60.0, self)

    @property
    def box_capacity_products(self) -> jnp.ndarray:
        return self.cfg.n_layers * self.slots_per_layer


def matched_speed(products_per_s, params: EnvParams):
    """Box belt speed that supplies one slot per product, m/s."""
    return products_per_s / (float(params.cfg.n_layers) * params.slots_per_layer) * params.box_pitch


# ScenarioParams fields that make_params accepts as overrides (the randomisation).
SCENARIO_RANGES = (
    "rate_lo", "rate_hi", "cv_lo", "cv_hi", "drift_amp", "osc_amp", "step_amp",
    "dip_depth", "gap_min_s", "gap_max_s", "stop_max_s", "event_prob", "stop_prob",
    "both_stop_prob", "surge_lo", "surge_hi", "startup_prob", "ramp_lo_s", "ramp_hi_s",
)  # fmt: skip


def default_scenario(cfg: EnvConfig) -> ScenarioParams:
    """Randomised inflow of the reference line (no trace)."""
    f = jnp.float32
    n = cfg.n_lanes
    return ScenarioParams(
        use_trace=jnp.bool_(False),
        trace_ticks=jnp.full((n, cfg.trace_capacity), 2**30, jnp.int32),
        trace_len=jnp.zeros((n,), jnp.int32),
        warm_rate=jnp.full((n,), 127.5 / 60.0, f),
        rate_lo=f(120.0),
        rate_hi=f(135.0),
        cv_lo=f(0.7),  # interarrival CV 0.19-0.28 at 127.5/min: the traces' 0.23-0.26
        cv_hi=f(1.0),
        drift_amp=f(0.04),
        osc_amp=f(0.07),
        step_amp=f(0.06),
        dip_depth=f(0.35),
        gap_min_s=f(1.0),
        gap_max_s=f(2.0),
        stop_max_s=f(8.0),
        event_prob=f(0.5),
        stop_prob=f(0.0),
        steady=jnp.bool_(False),
        both_stop_prob=f(0.0),
        surge_lo=f(0.0),
        surge_hi=f(0.0),
        startup_prob=f(0.0),
        ramp_lo_s=f(30.0),
        ramp_hi_s=f(60.0),
        rec_ticks=jnp.zeros((0, n, 1), jnp.int32),
        rec_first=jnp.zeros((0, n, 1), jnp.int32),
        rec_len=jnp.zeros((0, n), jnp.int32),
        rec_span_s=jnp.zeros((0,), jnp.int32),
        rec_fraction=f(0.0),
    )


# EnvParams fields no machine file sets (the reward, the warm-up, the episode).
_FLOAT_FIELDS = dict(
    warm_speed=-1.0,
    inflow_hi=200.0,
    mu_prod=1.0,
    mu_box=5.0,
    mu_partial=5.0,
    zeta=20.0,
    mu_accel=0.0,
    episode_s=1800.0,
)
_INT_FIELDS = ("robot_pattern", "robot_layer", "slots_per_layer")
_ARRAY_FIELDS = ("robot_x", "robot_pattern", "robot_layer")


def machine_config(machine, cfg: EnvConfig | None = None) -> EnvConfig:
    """The static configuration of a machine (a name, a file or a ``Machine``).

    The layout (lanes, robots, layers, patterns) is the machine's; a capacity or the
    history set in ``cfg`` away from :class:`EnvConfig`'s default is kept (an explicit
    choice), the others are the machine's.

    Raises:
        ValueError: ``cfg``'s layout differs from the machine's.
        packline.machine.MachineError: a bad machine file.
    """
    m = load_machine(machine)
    cfg = cfg or EnvConfig()
    base = EnvConfig()
    changes = {}
    for name, value in m.cfg_fields().items():
        mine = getattr(cfg, name)
        if mine == getattr(base, name) or mine == value:
            changes[name] = value
        elif name in LAYOUT_FIELDS:
            raise ValueError(
                f"EnvConfig {name}={mine} differs from machine {m.name!r}'s {value} "
                f"({m.source}): the layout comes from the machine file"
            )
    return dataclasses.replace(cfg, **changes)


def make_params(
    cfg: EnvConfig | None = None,
    scenario: ScenarioParams | None = None,
    machine=None,
    **overrides,
):
    """Build a machine's parameters, with overrides.

    Args:
        cfg: static configuration; the machine's (:func:`machine_config`) by default.
            Static fields may also be given as overrides (``dt=0.025``, ``history=30``).
        scenario: inflow source; randomised by default (at the machine's nominal
            inflow range).
        machine: a shipped machine's name (``"reference"``, ``"tray"``, ...), a
            machine file's path, or a :class:`packline.machine.Machine`; None: the
            reference line (``packline/machines/reference.toml``).
        **overrides: any field of :class:`EnvParams` (floats, arrays) or EnvConfig,
            or a randomisation range of :class:`ScenarioParams` (``SCENARIO_RANGES``).

    Returns:
        EnvParams.

    Raises:
        ValueError: for an unknown field or values the machine cannot run with.
        packline.machine.MachineError: a bad machine file (file, key and reason).
    """
    m = load_machine(machine)
    cfg_fields = {f.name for f in dataclasses.fields(EnvConfig)}
    cfg_over = {k: overrides.pop(k) for k in list(overrides) if k in cfg_fields}
    bad = sorted(k for k in cfg_over if k in LAYOUT_FIELDS)
    if bad:
        raise ValueError(f"{bad} come from the machine file, not from overrides")
    cfg = machine_config(m, cfg)
    if cfg_over:
        cfg = dataclasses.replace(cfg, **cfg_over)
    machine_values = m.param_fields()
    ranges = {k: machine_values.pop(k) for k in ("rate_lo", "rate_hi")}
    if scenario is None:
        scenario = default_scenario(cfg)
        scenario = scenario.replace(**{k: jnp.float32(v) for k, v in ranges.items()})
    sc_over = {k: overrides.pop(k) for k in list(overrides) if k in SCENARIO_RANGES}
    if sc_over:
        cast = {k: jnp.asarray(v, getattr(scenario, k).dtype) for k, v in sc_over.items()}
        scenario = scenario.replace(**cast)
    values = {k: jnp.float32(v) for k, v in _FLOAT_FIELDS.items()}
    for k, v in machine_values.items():
        dtype = jnp.int32 if k in _INT_FIELDS else jnp.float32
        values[k] = jnp.asarray(v, dtype) if k in _ARRAY_FIELDS else dtype(v)
    values.update(obs_matching=jnp.bool_(True), warmup_steps=jnp.int32(cfg.warmup_steps))
    for k, v in overrides.items():
        if k not in values:
            raise ValueError(f"unknown machine parameter {k!r}")
        values[k] = jnp.asarray(v, dtype=values[k].dtype)
    params = EnvParams(cfg=cfg, scenario=scenario, **values)
    validate(params)
    return params


def validate(params: EnvParams) -> None:
    """Refuse parameters the fixed shapes or the tick cannot represent (host side)."""
    cfg = params.cfg
    _validate_layout(params)
    d = (float(params.gamma_s) + float(params.delta_s)) / cfg.control_s
    if abs(d - round(d)) > 1e-6 or d < 0:
        raise ValueError(
            f"gamma + delta = {float(params.gamma_s) + float(params.delta_s)} s must be a "
            f"non-negative whole number of control steps ({cfg.control_s} s)"
        )
    if round(d) > cfg.max_delay_steps:
        raise ValueError(f"gamma + delta = {d} steps exceeds max_delay_steps={cfg.max_delay_steps}")
    if float(params.v_max) * cfg.dt >= float(params.box_pitch):
        raise ValueError("v_max * dt must be below the box pitch (one box per tick at most)")
    sc = params.scenario
    for name in ("event_prob", "stop_prob", "both_stop_prob", "startup_prob", "rec_fraction"):
        prob = float(getattr(sc, name))
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"{name} {prob} is not in [0, 1]")
    lo, hi = float(sc.surge_lo), float(sc.surge_hi)
    if not (lo == hi == 0.0 or 1.0 < lo <= hi):
        raise ValueError(
            f"surge_lo={lo:g}, surge_hi={hi:g}: a catch-up surge must be faster than the "
            "lane's rate (1 < surge_lo <= surge_hi), or both 0 (at the minimum headway)"
        )
    if not 0.0 < float(sc.ramp_lo_s) <= float(sc.ramp_hi_s):
        raise ValueError("a start-up's ramp needs 0 < ramp_lo_s <= ramp_hi_s")
    if float(sc.rec_fraction) > 0 and sc.rec_ticks.shape[0] == 0:
        raise ValueError("rec_fraction > 0 needs recordings (rec_ticks with R > 0)")
    _validate_infeed(params)
    if float(params.product_headway_s) <= cfg.dt:
        raise ValueError("the product headway must exceed one tick (one product per lane a tick)")
    span = (float(params.box_checkout_x) - float(params.box_infeed_x)) / float(params.box_pitch)
    if math.ceil(span) + 2 > cfg.box_capacity:
        raise ValueError(f"box_capacity={cfg.box_capacity} too small for {span:.1f} box pitches")
    if not float(params.v_min) <= float(params.v_max):
        raise ValueError("v_min must not exceed v_max")


def _validate_layout(params: EnvParams) -> None:
    """Robot arrays of ``n_robots``, layers and patterns in range, one trace row a lane."""
    cfg = params.cfg
    for name in ("robot_x", "robot_pattern", "robot_layer"):
        shape = tuple(np.shape(getattr(params, name)))
        if shape != (cfg.n_robots,):
            raise ValueError(f"{name} has shape {shape}, not ({cfg.n_robots},) (n_robots)")
    for name, n in (("robot_layer", cfg.n_layers), ("robot_pattern", cfg.n_patterns)):
        v = np.asarray(getattr(params, name))
        if v.min() < 0 or v.max() >= n:
            raise ValueError(f"{name} {v.tolist()} must lie in [0, {n})")
    rows = params.scenario.trace_ticks.shape[0]
    if rows != cfg.n_lanes or params.scenario.warm_rate.shape != (cfg.n_lanes,):
        raise ValueError(f"the scenario has {rows} lanes, the machine {cfg.n_lanes}")


def _validate_infeed(params: EnvParams) -> None:
    """The counter's lead is whole ticks, its window full at t = 0, the infeed big enough."""
    cfg = params.cfg
    lead = float(params.counter_lead_s) / cfg.dt
    if abs(lead - round(lead)) > 1e-6 or lead < 0:
        raise ValueError(
            f"counter_lead_s={float(params.counter_lead_s)} must be a non-negative whole "
            f"number of ticks ({cfg.dt} s)"
        )
    window = cfg.inflow_window_s
    warmup_s = int(params.warmup_steps) * cfg.control_s
    if int(params.warmup_steps) < 1:
        raise ValueError(f"warmup_steps={int(params.warmup_steps)}: the warm-up needs a step")
    if not cfg.warmup_array and int(params.warmup_steps) != cfg.warmup_steps:
        raise ValueError(
            f"warmup_steps={int(params.warmup_steps)} differs from warmup_s={cfg.warmup_s:g}: "
            "an array warm-up needs EnvConfig(warmup_array=True)"
        )
    if warmup_s + float(params.counter_lead_s) < window - 1e-6:
        raise ValueError(
            f"warmup_s={warmup_s:g} is too short for the counter's {window:g}-s window "
            f"to be full at t = 0: the infeed starts full with "
            f"counter_lead_s={float(params.counter_lead_s):g} s of products, so the "
            f"warm-up must be at least inflow_window_s - counter_lead_s = "
            f"{window - float(params.counter_lead_s):g} s"
        )
    lead = round(lead)
    headway = max(math.floor(float(params.product_headway_s) / cfg.dt), 1)
    worst = lead // headway + 1  # generated products are at least a headway apart
    sc = params.scenario
    if bool(sc.use_trace):
        ticks = np.asarray(sc.trace_ticks)
        for lane in range(cfg.n_lanes):
            t = ticks[lane, : int(sc.trace_len[lane])]
            if t.size:
                ahead = np.searchsorted(t, t + lead, "right") - np.arange(t.size)
                worst = max(worst, int(ahead.max()))
    if worst > cfg.infeed_capacity:
        raise ValueError(
            f"up to {worst} products of one lane can be on the infeed "
            f"(counter_lead_s={float(params.counter_lead_s):g}); raise infeed_capacity "
            f"(now {cfg.infeed_capacity})"
        )
