"""A SimPy reference model of any machine file's line, replaying a run log open-loop.

Written from ``shared/design/machine.md`` alone (layout, products, boxes, robots,
the default scheduler, the box belt's drive ramp, checkouts, tags, metrics; "Other
machines" for n lanes, any robots, L layers and P patterns), not from the JAX
simulator: the speed peer a user would write instead, and an independent
cross-check of ``packline``. Every number of the line comes from its machine file
(:func:`packline.machine.load_machine`: a shipped name, a path or a ``Machine``),
nothing is re-typed here. It replays what ``python -m eval.run [--machine M] --log
DIR`` wrote for a trace NAME: every detection (``NAME.detections.csv``, the
warm-up's included) and the executed speed profile (``NAME.profile.csv``); the
``NAME.run.json`` beside them names the machine (none: the reference).

The model is event-driven in continuous time: a process per product (planning at
the planning point, a retry every tick while unassigned, loss at product
checkout), one per robot cycle (pick, place, re-plan or rejection), the box
infeed (a box each time the belt has moved one pitch; box n takes pattern n mod P)
and one per box (box checkout). The scheduler is plain Python (:class:`Line`):
robots in the order of x; a layer l + 1 of a box is started only when its layer l
is placed or reserved with earlier place instants. Robots' cycle jitter is off.
Box-belt positions come from the profile in closed form: in control segment k the
drive ramps from the speed at k towards the executing command at a_drive, then
holds; a plan at t reads the *committed* travel (segments up to floor(t) + d
executed, later ones holding the newest command), a place checks the executed
one. Tags: a product counts if detected at t >= 0, a box if it entered at t >= 0.

Where machine.md is silent, the model's choices (each a plain reading of it):

* a cycle starts no earlier than the plan that books it, and fits in any gap
  between the robot's bookings ("the earliest pick instant at which the robot is
  free"; ``Spec.gaps``; ``--no-gaps``: only after the robot's last booked cycle, the
  JAX simulator's reading, an option for diagnosis);
* an invalidated place is re-planned to the earliest instant, within the hold, at
  which a free slot of the robot's layer is in its window (the most downstream box
  first); a robot still holding then voids its next booked cycles that would
  start before the new place (``Spec.hold_blocks``), whose products are
  unassigned again and retried. The default rule (``"pick"``, as the JAX
  simulator) is the one the calibration of machine.md keeps: the stricter
  reading breaks it (``results/hold_rule.md``);
* every place of a layer l + 1 (not only its first) comes after every place of
  layer l of that box, as planned (machine.md's rule for the top layer, read for
  each layer above the bottom);
* a place is checked against the executed position only; products planned in one
  instant are planned in SimPy's event order (detection order, new before retried).

    python -m eval.peers.simpy_line LOG_DIR [--machine M] [--json OUT]
        [--hold-blocks {cycle,pick}]

prints, per trace, the JAX counters (``NAME.run.json``) next to the SimPy ones and
exits 1 when a trace falls outside the tolerance: packed products within 1 %,
empty, partly filled and full boxes out within 2 each.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import simpy
from tqdm import tqdm

from packline import machine as pm

HOLD_RULES = ("cycle", "pick")
EPS = 1e-9  # time and position tolerance (s, m) of the event arithmetic
PACKED_TOL = 0.01  # cross-check: packed products within 1 % of the JAX run
BOX_TOL = 2  # cross-check: empty, partly filled, full boxes out within 2 each
# (counter, label, tolerance kind) of the cross-check table.
ROWS = (
    ("products_packed", "products packed", "pct"),
    ("products_lost", "products lost", None),
    ("products_in_machine", "products in machine", None),
    ("lost_empty_boxes", "empty boxes out", "box"),
    ("lost_partial_boxes", "partly filled boxes out", "box"),
    ("full_boxes_out", "full boxes out", "box"),
    ("places_invalidated", "places invalidated", None),
    ("products_replanned", "re-plans", None),
    ("products_rejected", "rejected", None),
)
MachineLike = str | os.PathLike | pm.Machine | None


def default_params(machine: MachineLike = None) -> dict:
    """The numbers of a machine file (a shipped name, a path or a ``Machine``; None: the
    reference), as :class:`Spec` names them.

    Returns:
        dict of floats (positions in m, times in s, speeds in m/s; ``dt`` and
        ``control_s`` the tick and control step files are checked against), the
        per-robot tuples ``robot_x``, ``robot_pattern``, ``robot_layer``, the counts
        ``n_lanes``, ``n_layers``, ``n_patterns``, ``slots_per_layer``, and
        ``hold_blocks`` (``"pick"``) and ``gaps`` (True; see :class:`Spec`); a new dict
        at each call.

    Raises:
        packline.machine.MachineError: a bad machine file (its file, key and reason).
    """
    m = pm.load_machine(machine)
    return dict(
        name=m.name,
        n_lanes=m.n_lanes,
        v_product=m.v_product,
        robot_x=tuple(m.robot_x),
        robot_pattern=tuple(m.robot_pattern),
        robot_layer=tuple(m.robot_layer),
        pick_half=m.pick_half,
        place_half=m.place_half,
        plan_x=m.plan_x,
        product_checkout_x=m.product_checkout_x,
        box_infeed_x=m.box_infeed_x,
        box_checkout_x=m.box_checkout_x,
        box_pitch=m.pitch,
        n_layers=m.n_layers,
        n_patterns=m.n_patterns,
        slots_per_layer=m.slots_per_layer,
        cycle_s=m.cycle_s,
        pick_at_s=m.pick_at_s,
        cycle_cv=m.cycle_cv,
        hold_s=m.hold_s,
        a_drive=m.a_drive,
        gamma_s=m.gamma_s,
        delta_s=m.delta_s,
        dt=pm.DT_S,
        control_s=pm.CONTROL_S,
        hold_blocks="pick",
        gaps=True,
    )


@dataclasses.dataclass(frozen=True)
class Spec:
    """The machine's numbers as the model uses them (s, m, m/s), from its file.

    ``hold_blocks`` settles what machine.md leaves open: a robot holding a product
    past its planned place (a re-plan) runs into its next booked cycle. ``"pick"``
    (the default, the JAX simulator's rule): a robot holding a product cannot pick,
    so a booking whose pick comes before the re-planned place is voided and its
    product unassigned again; the hand need only be empty at the pick instant, so the
    cycle after a hold may run shorter. ``"cycle"`` (the stricter reading of the
    0.65-s cycle with the pick 0.3 s in): a cycle cannot start while the robot holds.
    The stricter reading breaks the calibration of machine.md (the baseline: up to 10
    partly filled boxes on a trace where it allows 3), so it is an option, not the
    default: ``results/hold_rule.md``.

    ``gaps`` reads "the earliest pick instant at which the robot is free": True (the
    default), a cycle may fill a gap between the robot's booked cycles; False, a
    robot's next cycle starts only after its last booked one (the JAX simulator's
    reading, ``packline.scheduler``: its bookings are a queue in time order), an
    option to measure what the reading is worth (``results/simpy_machines.md``).
    """

    name: str
    n_lanes: int
    v_product: float
    robot_x: tuple
    robot_pattern: tuple
    robot_layer: tuple
    pick_half: float
    place_half: float
    plan_x: float
    product_checkout_x: float
    box_infeed_x: float
    box_checkout_x: float
    box_pitch: float
    n_layers: int
    n_patterns: int
    slots_per_layer: int
    cycle_s: float
    pick_at_s: float
    cycle_cv: float
    hold_s: float
    a_drive: float
    gamma_s: float
    delta_s: float
    dt: float
    control_s: float
    hold_blocks: str = "pick"
    gaps: bool = True

    @property
    def delay_steps(self) -> int:
        """d = (gamma + delta) / dk: a command chosen at k executes at k + d."""
        return round((self.gamma_s + self.delta_s) / self.control_s)

    @property
    def box_size(self) -> int:
        """Products of a full box, L x S."""
        return self.n_layers * self.slots_per_layer


def machine_of(params: dict | None = None, machine: MachineLike = None) -> Spec:
    """The :class:`Spec` of a machine file with ``params`` (any subset of
    :func:`default_params`'s keys) overriding its numbers.

    Raises:
        packline.machine.MachineError: a bad machine file.
        ValueError: an unknown key, jitter switched on, or numbers the model cannot run.
    """
    values = default_params(machine)
    unknown = set(params or {}) - set(values)
    if unknown:
        raise ValueError(f"unknown machine parameter(s) {', '.join(sorted(unknown))}")
    values.update(params or {})
    for k in ("robot_x", "robot_pattern", "robot_layer"):
        values[k] = tuple(values[k])
    m = Spec(**values)
    if m.hold_blocks not in HOLD_RULES:
        raise ValueError(f"hold_blocks must be one of {HOLD_RULES}, got {m.hold_blocks!r}")
    if m.cycle_cv != 0.0:
        raise ValueError("the SimPy model runs without cycle jitter (cycle_cv must be 0)")
    if not len(m.robot_x) == len(m.robot_pattern) == len(m.robot_layer):
        raise ValueError("robot_x, robot_pattern and robot_layer must have one entry per robot")
    if not (set(m.robot_layer) <= set(range(m.n_layers))) or not (
        set(m.robot_pattern) <= set(range(m.n_patterns))
    ):
        raise ValueError("a robot's layer or pattern is outside the machine's layers or patterns")
    d = (m.gamma_s + m.delta_s) / m.control_s
    if abs(d - round(d)) > 1e-6 or d < 0:
        raise ValueError(f"gamma + delta must be a whole number of control steps, got {d}")
    if min(m.dt, m.control_s, m.v_product, m.a_drive, m.box_pitch) <= 0:
        raise ValueError("dt, control_s, v_product, a_drive and box_pitch must be positive")
    return m


# ---------------------------------------------------------------- the box belt


def _ramp(v0: float, c: float, a: float, s: float) -> float:
    """Travel in ``s`` seconds from speed ``v0``, ramping towards ``c`` at ``a``, then holding."""
    diff = c - v0
    tau = min(abs(diff) / a, s)
    sgn = (diff > 0) - (diff < 0)
    return v0 * tau + 0.5 * sgn * a * tau * tau + (v0 + sgn * a * tau) * (s - tau)


def _ramp_inverse(v0: float, c: float, a: float, dx: float) -> float:
    """Seconds until the ramp of :func:`_ramp` has travelled ``dx`` >= 0 (inf: never)."""
    if dx <= 0.0:
        return 0.0
    diff = c - v0
    tau = abs(diff) / a
    sgn = (diff > 0) - (diff < 0)
    ramp = _ramp(v0, c, a, tau)
    if dx <= ramp:  # 0.5 sgn a s^2 + v0 s = dx, the root of the stable form
        root = math.sqrt(max(v0 * v0 + 2.0 * sgn * a * dx, 0.0))
        return 2.0 * dx / (v0 + root) if v0 + root > 0.0 else math.inf
    return tau + (dx - ramp) / c if c > 0.0 else math.inf


@dataclasses.dataclass(frozen=True)
class Belt:
    """The executed box-belt travel of a run, from its speed profile.

    Instants i = 0 .. S stand for control steps k0 + i (t = (k0 + i) dk); segment i
    runs from instant i to i + 1 with command ``c[i]``. Travel is 0 at k0.

    Attributes:
        k0: first control step (-W, the warm-up's first).
        n_steps: replayed control steps from t = 0 (the run ends at n_steps dk).
        dk: control step, s.
        a: drive's acceleration limit, m/s^2.
        delay: d, control steps from a command to its execution.
        x: float [S + 1] travel at the instants, m.
        v: float [S + 1] executed speed at the instants, m/s.
        c: float [S] command executing in each segment (S = W + n_steps + d), m/s.
    """

    k0: int
    n_steps: int
    dk: float
    a: float
    delay: int
    x: tuple
    v: tuple
    c: tuple

    def _index(self, t: float) -> int:
        return math.floor(t / self.dk + EPS) - self.k0

    def _from(self, i: int, t: float) -> float:
        """Travel at ``t`` from instant ``i``, in segment ``i`` (or beyond the last)."""
        i = min(i, len(self.c))
        c = self.c[min(i, len(self.c) - 1)]
        return self.x[i] + _ramp(self.v[i], c, self.a, t - (self.k0 + i) * self.dk)

    def travel(self, t: float) -> float:
        """Executed travel at ``t``, m."""
        return self._from(max(self._index(t), 0), t)

    def _inverse_from(self, i: int, target: float) -> float:
        i = min(i, len(self.c))
        c = self.c[min(i, len(self.c) - 1)]
        return (self.k0 + i) * self.dk + _ramp_inverse(self.v[i], c, self.a, target - self.x[i])

    def time_of(self, target: float) -> float:
        """First instant at which the executed travel reaches ``target`` (inf: never)."""
        if target <= self.x[0]:
            return self.k0 * self.dk
        i = bisect.bisect_left(self.x, target) - 1  # x[i] < target <= x[i + 1]
        return self._inverse_from(i, target)

    def _horizon(self, now: float) -> int:
        """Instant index up to which the travel is committed at ``now``."""
        return min(self._index(now) + self.delay + 1, len(self.c))

    def predicted(self, t: float, now: float) -> float:
        """Travel at ``t`` as the machine predicts it at ``now`` from committed speeds."""
        h = self._horizon(now)
        if t <= (self.k0 + h) * self.dk:
            return self.travel(t)
        return self.x[h] + _ramp(self.v[h], self.c[h - 1], self.a, t - (self.k0 + h) * self.dk)

    def predicted_time_of(self, target: float, now: float) -> float:
        """First instant at which the travel predicted at ``now`` reaches ``target``."""
        h = self._horizon(now)
        if target <= self.x[h]:
            return self.time_of(target)
        dx = target - self.x[h]
        return (self.k0 + h) * self.dk + _ramp_inverse(self.v[h], self.c[h - 1], self.a, dx)


def belt_of(rows: list[tuple], m: Spec, where: str = "profile") -> Belt:
    """Build the :class:`Belt` of profile rows ``(step, command, executing, speed)``.

    Segments n .. n - 1 + d execute the last d commands (chosen before the run
    ended). The executed speed is integrated from the first row's and checked
    against the ``speed_m_per_s`` column, the executing column against the
    command column delayed by d.

    Raises:
        ValueError: steps that are not consecutive through 0, or a profile that
            contradicts the machine (another d, another drive).
    """
    k0, n, d = rows[0][0], rows[-1][0] + 1, m.delay_steps
    if [r[0] for r in rows] != list(range(k0, n)) or k0 > 0 or n < 1:
        raise ValueError(f"{where}: steps must run consecutively from k0 <= 0 to n - 1 >= 0")
    cmd = [r[1] for r in rows]
    execs = [r[2] for r in rows] + [cmd[j - d - k0] for j in range(n, n + d)]
    for i in range(d, len(rows)):
        if math.isfinite(cmd[i - d]) and abs(execs[i] - cmd[i - d]) > 1e-6:
            raise ValueError(
                f"{where}: step {k0 + i} executes {execs[i]:g} m/s but step {k0 + i - d} "
                f"commanded {cmd[i - d]:g}; the profile's delay is not gamma + delta = {d} steps"
            )
    x, v = [0.0], [rows[0][3]]
    for c in execs:
        x.append(x[-1] + _ramp(v[-1], c, m.a_drive, m.control_s))
        diff = c - v[-1]
        v.append(v[-1] + math.copysign(min(abs(diff), m.a_drive * m.control_s), diff))
    for i, r in enumerate(rows):
        if abs(v[i] - r[3]) > 1e-4:
            raise ValueError(
                f"{where}: step {r[0]}: speed {r[3]:g} m/s, but the drive ramp of the "
                f"executing commands gives {v[i]:g}"
            )
    return Belt(k0, n, m.control_s, m.a_drive, d, tuple(x), tuple(v), tuple(execs))


# ---------------------------------------------------------------- the line's state


class Product:
    """A detected product (mutable: its state changes with the run)."""

    __slots__ = ("pid", "t", "lane", "warm", "state")

    def __init__(self, pid: int, t: float, lane: int):
        self.pid, self.t, self.lane = pid, t, lane
        self.warm = t < 0.0
        self.state = "belt"  # belt (unassigned) | booked | held | packed | lost


class Box:
    """A box on the box belt: placed counts and reserved place instants per layer.

    Box ``n`` (the n-th since the run's first instant) takes pattern n mod P.
    """

    __slots__ = ("n", "pattern", "warm", "placed", "reserved", "out")

    def __init__(self, n: int, t_in: float, m: Spec):
        self.n, self.pattern, self.warm, self.out = n, n % m.n_patterns, t_in < 0.0, False
        self.placed = [0] * m.n_layers
        self.reserved = [{} for _ in range(m.n_layers)]  # layer -> {product id: place instant}


class Booking:
    """One robot cycle: its product, its slot's box, and its instants."""

    __slots__ = ("robot", "product", "box", "start", "pick", "place", "latest", "process")

    def __init__(self, robot, product, box, pick: float, place: float, m: Spec):
        self.robot, self.product, self.box = robot, product, box
        self.start, self.pick, self.place = pick - m.pick_at_s, pick, place
        self.latest = place + m.hold_s  # the longest hold waiting for a slot
        self.process = None  # its robot_cycle process


class Robot:
    """A delta robot: its place on the line, its layer and pattern, its bookings."""

    __slots__ = ("r", "x", "pattern", "layer", "bookings")

    def __init__(self, r: int, m: Spec):
        self.r, self.x = r, m.robot_x[r]
        self.pattern, self.layer = m.robot_pattern[r], m.robot_layer[r]
        self.bookings: list[Booking] = []  # by start, never overlapping


class Line:
    """The line's state and the machine's default scheduler, as plain Python.

    ``count`` holds every counter as ``[run, warm-up]`` by tag.
    """

    NAMES = (
        "detected", "packed", "lost_unpicked", "rejected", "invalidated", "replanned",
        "boxes_entered", "full", "empty", "partial", "bumped",
    )  # fmt: skip

    def __init__(self, env: simpy.Environment, m: Spec, belt: Belt):
        self.env, self.m, self.belt = env, m, belt
        self.robots = [Robot(r, m) for r in range(len(m.robot_x))]
        self.boxes: list[Box] = []  # in the machine, most downstream first
        self.products: list[Product] = []
        self.count = {k: [0, 0] for k in self.NAMES}

    def tally(self, name: str, warm: bool) -> None:
        self.count[name][int(warm)] += 1

    # -- planning

    def earliest_pick(self, robot: Robot, p: Product, now: float) -> float | None:
        """The earliest pick instant with the product in the robot's pick window and
        the whole cycle (starting no earlier than now) free of the robot's bookings."""
        m = self.m
        hi = p.t + (robot.x + m.pick_half) / m.v_product
        t = max(p.t + (robot.x - m.pick_half) / m.v_product, now + m.pick_at_s)
        if not m.gaps and robot.bookings:
            t = max(t, max(b.place for b in robot.bookings) + m.pick_at_s)
        for b in robot.bookings:
            if t - m.pick_at_s < b.place - EPS and t - m.pick_at_s + m.cycle_s > b.start + EPS:
                t = b.place + m.pick_at_s
        return t if t <= hi + EPS else None

    def window(self, robot: Robot, box: Box, now: float) -> tuple[float, float]:
        """When the box enters and leaves the robot's place window, predicted at now."""
        m = self.m
        base = box.n * m.box_pitch - m.box_infeed_x
        lo = self.belt.predicted_time_of(base + robot.x - m.place_half, now)
        hi = self.belt.predicted_time_of(base + robot.x + m.place_half + EPS, now)
        return lo, hi

    def layer_ready(self, box: Box, layer: int) -> float | None:
        """The instant after which ``layer`` of ``box`` counts as placed or reserved (its
        last reserved place; -inf when all placed), or None while one of its slots is free."""
        res = box.reserved[layer]
        if box.placed[layer] + len(res) < self.m.slots_per_layer:
            return None
        return max(res.values(), default=-math.inf)

    def choose_box(self, robot: Robot, lo: float, hi: float) -> tuple[Box, float] | None:
        """The most downstream box of the robot's pattern with a free slot in its layer
        that lies in its place window at an instant of [lo, hi] (the earliest one).

        A layer l > 0 needs layer l - 1 placed or reserved with earlier place instants.
        A layer not yet started is not chosen while an older box, in the window at that
        instant, still has a free slot there (the box nearest checkout first).
        """
        now, layer, blockers = self.env.now, robot.layer, []
        for box in self.boxes:
            if box.pattern != robot.pattern:
                continue
            if box.placed[layer] + len(box.reserved[layer]) >= self.m.slots_per_layer:
                continue
            t_in, t_out = self.window(robot, box, now)
            t, end = max(lo, t_in), min(hi, t_out)
            if t > end + EPS:
                continue
            started = box.placed[layer] > 0 or bool(box.reserved[layer])
            if not started and any(a - EPS <= t <= b + EPS for a, b in blockers):
                continue
            if layer > 0:
                ready = self.layer_ready(box, layer - 1)
                if ready is not None and ready >= t - EPS and ready + 1e-6 <= end:
                    t = ready + 1e-6  # a re-plan may wait for the layer below
                if ready is None or ready >= t - EPS:
                    blockers.append((t_in, t_out))
                    continue
            return box, t
        return None

    def plan(self, p: Product) -> bool:
        """Plan a product at the planning point (or a retry): the robots in the order of
        x, the earliest free pick instant, a place at the end of that cycle."""
        now, m = self.env.now, self.m
        for robot in self.robots:
            pick = self.earliest_pick(robot, p, now)
            if pick is None:
                continue
            place = pick + m.cycle_s - m.pick_at_s
            got = self.choose_box(robot, place, place)
            if got is None:
                continue
            booking = Booking(robot, p, got[0], pick, place, m)
            got[0].reserved[robot.layer][p.pid] = place
            bisect.insort(robot.bookings, booking, key=lambda b: b.start)
            p.state = "booked"
            booking.process = self.env.process(robot_cycle(self.env, self, booking))
            return True
        return False

    # -- execution

    def place(self, b: Booking) -> bool:
        """Execute a place at its instant; True when the robot re-planned it (to ``b.place``).

        The slot is checked against the executed position; outside the window the
        robot re-plans to the first free slot of its layer it can reach while holding
        the product (up to the hold), or the product is rejected.
        """
        now, m, robot, p = self.env.now, self.m, b.robot, b.product
        box = b.box
        pos = m.box_infeed_x + self.belt.travel(now) - box.n * m.box_pitch
        del box.reserved[robot.layer][p.pid]
        if not box.out and abs(pos - robot.x) <= m.place_half + 1e-7:
            box.placed[robot.layer] += 1
            p.state = "packed"
            self.tally("packed", p.warm)
            robot.bookings.remove(b)
            return False
        self.tally("invalidated", p.warm)
        got = self.choose_box(robot, now, b.latest)
        if got is None:
            p.state = "lost"
            self.tally("rejected", p.warm)
            robot.bookings.remove(b)
            return False
        b.box, b.place = got
        b.box.reserved[robot.layer][p.pid] = b.place
        self.tally("replanned", p.warm)
        self.bump(robot, b)
        return True

    def bump(self, robot: Robot, b: Booking) -> None:
        """Void the robot's later cycles that would start (or, with ``hold_blocks`` =
        "pick", pick) while it still holds ``b``'s product: their slots are released
        and their products, still on the product belt, are unassigned again (retried
        from now)."""
        pick = self.m.hold_blocks == "pick"
        for later in [
            x
            for x in robot.bookings
            if x is not b and (x.pick if pick else x.start) < b.place - EPS
        ]:
            robot.bookings.remove(later)
            del later.box.reserved[robot.layer][later.product.pid]
            later.process.interrupt("bumped")
            later.product.state = "belt"
            self.tally("bumped", later.product.warm)
            self.env.process(product_life(self.env, self, later.product, retry=True))

    def box_out(self, box: Box) -> None:
        """A box passes box checkout whatever its state."""
        box.out = True
        self.boxes.remove(box)
        full = sum(box.placed)
        kind = "empty" if full == 0 else "full" if full >= self.m.box_size else "partial"
        self.tally(kind, box.warm)


# ---------------------------------------------------------------- processes


def arrivals(env: simpy.Environment, line: Line, detections: list[tuple[float, int]]):
    """The vision detects each product at its time; its life starts there."""
    for pid, (t, lane) in enumerate(detections):
        yield env.timeout(max(t - env.now, 0.0))
        p = Product(pid, t, lane)
        line.products.append(p)
        line.tally("detected", p.warm)
        env.process(product_life(env, line, p))


def product_life(env: simpy.Environment, line: Line, p: Product, retry: bool = False):
    """Planned at the planning point and retried every tick until planned or lost at
    product checkout (``retry``: a bumped product, unassigned again from now)."""
    m = line.m
    t_plan, t_out = p.t + m.plan_x / m.v_product, p.t + m.product_checkout_x / m.v_product
    tick = math.floor((env.now - t_plan) / m.dt + EPS) if retry else 0
    yield env.timeout(max(t_plan + tick * m.dt - env.now, 0.0))
    while not line.plan(p):
        tick += 1
        t_next = t_plan + tick * m.dt
        if t_next >= t_out - EPS:
            yield env.timeout(max(t_out - env.now, 0.0))
            p.state = "lost"
            line.tally("lost_unpicked", p.warm)
            return
        yield env.timeout(max(t_next - env.now, 0.0))


def robot_cycle(env: simpy.Environment, line: Line, b: Booking):
    """One booked cycle: the pick, then the place (and any re-planned place). A cycle
    bumped before its pick (:meth:`Line.bump`) ends there."""
    try:
        yield env.timeout(max(b.pick - env.now, 0.0))
    except simpy.Interrupt:
        return
    b.product.state = "held"
    while True:
        yield env.timeout(max(b.place - env.now, 0.0))
        if not line.place(b):
            return


def box_infeed(env: simpy.Environment, line: Line, end: float):
    """A new empty box each time the belt has moved one pitch (box 0 at travel 0)."""
    n = 0
    while True:
        t = line.belt.time_of(n * line.m.box_pitch)
        if t >= end:
            return
        yield env.timeout(max(t - env.now, 0.0))
        box = Box(n, t, line.m)
        line.boxes.append(box)
        line.tally("boxes_entered", box.warm)
        env.process(box_life(env, line, box))
        n += 1


def box_life(env: simpy.Environment, line: Line, box: Box):
    """The box leaves at box checkout."""
    m = line.m
    t = line.belt.time_of(box.n * m.box_pitch + m.box_checkout_x - m.box_infeed_x)
    if math.isfinite(t):
        yield env.timeout(max(t - env.now, 0.0))
        line.box_out(box)


# ---------------------------------------------------------------- inputs


def _csv_rows(path: Path, need: tuple[str, ...]) -> list[dict]:
    """The rows of a CSV file that has the columns ``need``; ValueError naming the file."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not set(need) <= set(reader.fieldnames or ()):
                raise ValueError(f"{path}: needs the columns {','.join(need)}")
            return list(reader)
    except OSError as err:
        raise ValueError(f"{path}: {err.strerror}") from None


def read_detections(path: str | Path, n_lanes: int = 2) -> list[tuple[float, int]]:
    """``(time_s, lane)`` of every row of a detection log (``time_s,lane``), in order.

    Args:
        path: the CSV file.
        n_lanes: the machine's lanes; a row's lane must be 0 .. n_lanes - 1.

    Raises:
        ValueError: a missing file or column, a bad row (with its line), unsorted times.
    """
    path = Path(path)
    rows = _csv_rows(path, ("time_s", "lane"))
    out = []
    for line, r in enumerate(rows, start=2):
        try:
            t, lane = float(r["time_s"]), int(r["lane"])
        except (TypeError, ValueError):
            raise ValueError(f"{path}, line {line}: bad time_s or lane") from None
        if not math.isfinite(t) or not 0 <= lane < n_lanes or (out and t < out[-1][0]):
            raise ValueError(
                f"{path}, line {line}: time not finite or unsorted, or lane not in 0..{n_lanes - 1}"
            )
        out.append((t, lane))
    return out


def read_profile_rows(path: str | Path) -> list[tuple[int, float, float, float]]:
    """``(step, command, executing, speed)`` of every row of a speed profile.

    Raises:
        ValueError: a missing file or column, or a bad number (with its line).
    """
    path = Path(path)
    need = ("step", "command_m_per_s", "executing_m_per_s", "speed_m_per_s")
    rows = _csv_rows(path, need)
    out = []
    for line, r in enumerate(rows, start=2):
        try:
            step, cmd, ex, v = int(r[need[0]]), *(float(r[k]) for k in need[1:])
        except (TypeError, ValueError):
            raise ValueError(f"{path}, line {line}: bad number") from None
        if not (math.isfinite(ex) and math.isfinite(v)):
            raise ValueError(f"{path}, line {line}: executing and speed must be finite")
        out.append((step, cmd, ex, v))
    if not out:
        raise ValueError(f"{path}: no rows")
    return out


def run_options(profile_csv: str | Path) -> dict:
    """The ``NAME.run.json`` beside ``NAME.profile.csv`` (``{}`` when there is none)."""
    p = Path(profile_csv)
    meta = p.with_name(p.name.removesuffix(".profile.csv") + ".run.json")
    return json.loads(meta.read_text()) if meta.is_file() else {}


def run_machine(opts: dict, machine: MachineLike = None, where: str = "run log") -> MachineLike:
    """The machine a run log replays on: ``machine``, else the one its ``run.json`` names
    (``eval.run`` writes ``machine`` for every machine but the reference).

    Raises:
        ValueError: ``machine`` is not the one the run log names.
        packline.machine.MachineError: a bad machine file.
    """
    logged = opts.get("machine")
    if machine is None:
        return logged
    name = pm.load_machine(machine).name
    if opts and name != (logged or pm.DEFAULT_MACHINE):
        raise ValueError(
            f"{where}: a run of machine '{logged or pm.DEFAULT_MACHINE}', not of '{name}'"
        )
    return machine


def _inputs(detections_csv, profile_csv, params: dict | None, machine: MachineLike = None):
    """Parse and check a run log's inputs: (machine, belt, detections)."""
    params = dict(params or {})
    opts = run_options(profile_csv)
    for ours, theirs in (("gamma_s", "gamma_s"), ("delta_s", "delta_s"), ("dt", "dt_s")):
        if ours not in params and theirs in opts:
            params[ours] = float(opts[theirs])
    m = machine_of(params, run_machine(opts, machine, str(profile_csv)))
    belt = belt_of(read_profile_rows(profile_csv), m, str(profile_csv))
    det = read_detections(detections_csv, m.n_lanes)
    if det and det[0][0] < belt.k0 * m.control_s - EPS:
        raise ValueError(f"{detections_csv}: a detection before the profile's first step")
    return m, belt, det


# ---------------------------------------------------------------- the run


def _run(m: Spec, belt: Belt, detections: list[tuple[float, int]]) -> Line:
    """Simulate from the warm-up's first instant to the end of the replayed part."""
    env = simpy.Environment(initial_time=belt.k0 * m.control_s)
    line = Line(env, m, belt)
    end = belt.n_steps * m.control_s
    env.process(arrivals(env, line, [d for d in detections if d[0] < end]))
    env.process(box_infeed(env, line, end))
    env.run(until=end)
    return line


def _summary(line: Line) -> dict:
    """Table I counters of the run part (tag 0), and the conservation check per tag."""
    c = {k: v[0] for k, v in line.count.items()}
    in_machine = [0, 0]
    for p in line.products:
        if p.state in ("belt", "booked", "held"):
            in_machine[int(p.warm)] += 1
    boxes_in = [sum(1 for b in line.boxes if b.warm == w) for w in (False, True)]
    cnt = line.count
    lost = [cnt["lost_unpicked"][w] + cnt["rejected"][w] for w in (0, 1)]
    out = [cnt["full"][w] + cnt["empty"][w] + cnt["partial"][w] for w in (0, 1)]
    balanced = all(
        cnt["detected"][w] == cnt["packed"][w] + lost[w] + in_machine[w]
        and cnt["boxes_entered"][w] == out[w] + boxes_in[w]
        for w in (0, 1)
    )
    decided = c["packed"] + lost[0]
    return dict(
        products_detected=c["detected"],
        products_packed=c["packed"],
        products_lost=lost[0],
        products_lost_unpicked=c["lost_unpicked"],
        products_rejected=c["rejected"],
        products_in_machine=in_machine[0],
        places_invalidated=c["invalidated"],
        products_replanned=c["replanned"],
        bookings_bumped=c["bumped"],
        performance_pct=100.0 * c["packed"] / decided if decided else None,
        boxes_entered=c["boxes_entered"],
        boxes_out=out[0],
        boxes_in_machine=boxes_in[0],
        full_boxes_out=c["full"],
        lost_empty_boxes=c["empty"],
        lost_partial_boxes=c["partial"],
        quality_pct=100.0 * c["full"] / out[0] if out[0] else None,
        conservation_ok=balanced,
        replayed_s=line.belt.n_steps * line.m.control_s,
    )


def simulate(
    detections_csv, profile_csv, params: dict | None = None, machine: MachineLike = None
) -> dict:
    """Replay a run log open-loop on the SimPy model; its Table I counters.

    Args:
        detections_csv: ``NAME.detections.csv`` (``time_s,lane``; negative times are
            the warm-up's, tagged and left out of every counter).
        profile_csv: ``NAME.profile.csv`` (step k = -W .. n-1, the executing command
            and the executed speed per step).
        params: machine numbers overriding :func:`default_params` (a subset). Where
            ``gamma_s``, ``delta_s`` or ``dt`` are not given, the ``NAME.run.json``
            beside the profile gives them, when there is one.
        machine: the machine file (a shipped name, a path or a ``Machine``); None:
            the one the ``NAME.run.json`` names, the reference without one.

    Returns:
        dict of the run part's counters (the keys of ``eval.run``'s rows:
        products_packed, products_lost, products_in_machine, lost_empty_boxes,
        lost_partial_boxes, full_boxes_out, boxes_out, places_invalidated,
        products_replanned, products_rejected, ...) and ``conservation_ok``.

    Raises:
        ValueError: unreadable inputs, or a profile that contradicts the machine (or a
            run log of another machine).
        packline.machine.MachineError: a bad machine file.
    """
    m, belt, det = _inputs(detections_csv, profile_csv, params, machine)
    return _summary(_run(m, belt, det))


def ms_per_sim_s(
    detections_csv,
    profile_csv,
    repeats: int = 3,
    params: dict | None = None,
    machine: MachineLike = None,
):
    """Wall milliseconds per simulated second of one line (median of ``repeats``).

    As ``eval.run`` times the JAX simulator: a whole run (the warm-up included)
    divided by the replayed seconds; reading the CSVs is left out.
    """
    m, belt, det = _inputs(detections_csv, profile_csv, params, machine)
    times = []
    for _ in range(max(int(repeats), 1)):
        t0 = time.perf_counter()
        _run(m, belt, det)
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times) / (belt.n_steps * m.control_s)


# ---------------------------------------------------------------- the cross-check


def tolerance_failures(jax: dict, ours: dict) -> list[str]:
    """Which counters of the SimPy run fall outside the tolerance of the JAX run's."""
    bad = []
    packed = jax["products_packed"]
    if abs(ours["products_packed"] - packed) > PACKED_TOL * packed:
        bad.append("products_packed")
    for k in ("lost_empty_boxes", "lost_partial_boxes", "full_boxes_out"):
        if abs(ours[k] - jax[k]) > BOX_TOL:
            bad.append(k)
    if not ours["conservation_ok"]:
        bad.append("conservation")
    return bad


def check_one(run_json: Path, params: dict | None = None, machine: MachineLike = None) -> dict:
    """Cross-check the run of one ``NAME.run.json`` (its detections and profile beside it).

    ``params`` override the machine numbers (the run's delays and tick are its own);
    ``machine`` is the run's machine file (None: the one the run log names).
    """
    name = run_json.name.removesuffix(".run.json")
    opts = json.loads(run_json.read_text())
    det = run_json.with_name(f"{name}.detections.csv")
    prof = run_json.with_name(f"{name}.profile.csv")
    params = dict(params or {})
    params.update(gamma_s=float(opts["gamma_s"]), delta_s=float(opts["delta_s"]))
    params["dt"] = float(opts["dt_s"])
    m, belt, detections = _inputs(det, prof, params, machine)
    t0 = time.perf_counter()
    line = _run(m, belt, detections)
    wall = time.perf_counter() - t0
    ours = _summary(line)
    missing = [k for k, _, _ in ROWS if k not in opts]
    if missing:
        raise ValueError(f"{run_json}: no {', '.join(missing)}")
    jax = {k: opts[k] for k, _, _ in ROWS}
    bad = tolerance_failures(jax, ours)
    return dict(
        name=name,
        machine=m.name,
        controller=opts.get("controller"),
        hold_blocks=m.hold_blocks,
        gaps=m.gaps,
        gamma_s=params["gamma_s"],
        delta_s=params["delta_s"],
        dt_s=params["dt"],
        jax=jax,
        simpy=ours,
        diff={k: ours[k] - jax[k] for k in jax},
        failures=bad,
        passed=not bad,
        simpy_ms_per_sim_s=1000.0 * wall / ours["replayed_s"],
        jax_ms_per_sim_s=opts.get("ms_per_sim_s"),
    )


def cross_check(
    log_dir, params: dict | None = None, progress: bool = False, machine: MachineLike = None
) -> list[dict]:
    """The SimPy counters next to the JAX ones for every ``*.run.json`` in ``log_dir``.

    Args:
        log_dir: a folder written by ``python -m eval.run [--machine M] --log``.
        params: machine numbers for the SimPy model (see :func:`simulate`).
        progress: a tqdm bar on stderr.
        machine: the runs' machine file (a shipped name, a path or a ``Machine``);
            None: the one each run log names (the reference without one).

    Returns:
        One dict per trace (sorted by name): ``name``, ``controller``, ``jax``,
        ``simpy`` and ``diff`` (counters), ``failures`` (the counters out of
        tolerance) and ``passed``: packed products within 1 % and empty, partly
        filled and full boxes out within 2 each.

    Raises:
        ValueError: no run log in the folder, one that cannot be read, or one of
            another machine than ``machine``.
        packline.machine.MachineError: a bad machine file.
    """
    metas = sorted(Path(log_dir).glob("*.run.json"))
    if not metas:
        raise ValueError(f"{log_dir}: no *.run.json (write one with python -m eval.run --log DIR)")
    bar = tqdm(metas, desc="simpy", disable=not progress, file=sys.stderr)
    return [check_one(p, params, machine) for p in bar]


def format_check(row: dict) -> str:
    """One trace's table: JAX, SimPy, difference and tolerance per counter."""
    verdict = "pass" if row["passed"] else "FAIL (" + ", ".join(row["failures"]) + ")"
    head = (
        f"{row['name']}  {row['machine']}  {row['controller']}  gamma={row['gamma_s']:g} s  "
        f"delta={row['delta_s']:g} s  dt={row['dt_s']:g} s  hold_blocks={row['hold_blocks']}"
        f"{'' if row['gaps'] else '  gaps=off'}: "
        f"{verdict}"
    )
    lines = [head, f"  {'counter':<24}{'JAX':>8}{'SimPy':>8}{'diff':>7}  tolerance"]
    for key, label, tol in ROWS:
        j, s, d = row["jax"][key], row["simpy"][key], row["diff"][key]
        note = {"pct": f"+-{PACKED_TOL * j:.1f} (1 %)", "box": f"+-{BOX_TOL}", None: "-"}[tol]
        lines.append(f"  {label:<24}{j:>8}{s:>8}{d:>+7}  {note}")
    jms = row["jax_ms_per_sim_s"]
    jms = f"{jms:.2f}" if jms is not None else "-"
    ms = row["simpy_ms_per_sim_s"]
    lines.append(
        f"  {'ms per simulated s':<24}{jms:>8}{ms:>8.2f}  (JAX: median of eval.run; SimPy: one run)"
    )
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.peers.simpy_line", description=__doc__.split("\n")[0]
    )
    p.add_argument("log_dir", metavar="LOG_DIR", help="a folder written by eval.run --log")
    p.add_argument(
        "--machine",
        metavar="FILE_OR_NAME",
        default=None,
        help="the runs' machine file or shipped name (default: the one each run log names; "
        "the reference without one); a run of another machine is refused",
    )
    p.add_argument("--json", metavar="OUT", help="write the rows as JSON")
    p.add_argument(
        "--hold-blocks",
        choices=HOLD_RULES,
        default="pick",
        help="what a robot's hold past its planned place blocks: only its next pick (the "
        "JAX simulator's rule, the one machine.md's calibration keeps; default) or its "
        "next cycle's start (stricter; see results/hold_rule.md)",
    )
    p.add_argument(
        "--no-gaps",
        action="store_true",
        help="a robot's next cycle only after its last booked one (the JAX simulator's "
        "reading; default: a cycle may fill a gap between bookings)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        rows = cross_check(
            args.log_dir,
            dict(hold_blocks=args.hold_blocks, gaps=not args.no_gaps),
            progress=not args.no_progress,
            machine=args.machine,
        )
    except (ValueError, KeyError, json.JSONDecodeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for row in rows:
        print(format_check(row) + "\n")
    n_ok = sum(r["passed"] for r in rows)
    print(f"{n_ok} of {len(rows)} traces within tolerance (packed 1 %, boxes out +-{BOX_TOL})")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if n_ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
