"""A machine file: one packaging line described in TOML, checked once, then compiled.

As MuJoCo's MJCF compiles to ``mjModel``, a machine file (``packline/machines/*.toml``,
read with the standard library's :mod:`tomllib`) compiles to the static shapes of
:class:`packline.config.EnvConfig` (lanes, robots, layers, patterns, capacities) and
the array parameters of :class:`packline.config.EnvParams`. :func:`load_machine`
checks a file before anything compiles and refuses each bad file with the file, the
key and the reason (:class:`MachineError`): an unknown key, a missing one, a wrong
unit or type, a (pattern, layer) pair no robot serves, a window that does not fit
the belt, robots too slow for the nominal inflow, a planned delay that lets plans
use speeds not yet committed without saying so (``shared/design/machine.md``,
"Other machines").

Every key carries its unit in its name (``pitch_m``, ``speed_m_per_s``,
``cycle_s``); a key of a known quantity in another unit (``pitch_mm``) is refused
as a wrong unit. ``docs/machines.md`` lists every key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import tomllib
from typing import Any

FORMAT = 1
MACHINES_DIR = pathlib.Path(__file__).parent / "machines"
DEFAULT_MACHINE = "reference"
DT_S = 0.05  # the tick machine files are checked against (EnvConfig's default)
CONTROL_S = 1.0  # the control step (EnvConfig's default)
CAPACITY_MARGIN = 1.1  # robots' picks per minute over the inflow each (pattern, layer) needs


REQUIRED = "<required>"  # a Key's default: the file must give it


class MachineError(ValueError):
    """A machine file that cannot describe a line: names the file, the key and why."""

    def __init__(self, source: str, key: str, reason: str):
        self.source, self.key, self.reason = source, key, reason
        super().__init__(f"{source}: {key}: {reason}")


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a machine file: its type, unit, plausible range and default."""

    kind: type  # float, int, bool, str, or list (of floats or ints: item)
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    default: Any = REQUIRED  # REQUIRED: must be given; None: derived from the layout
    item: type = float
    doc: str = ""


_M = REQUIRED
SCHEMA: dict[str, dict[str, Key]] = {
    "": {
        "format": Key(int, "", 1, 1, _M, doc="machine-file format (1)"),
        "name": Key(str, doc="the machine's name"),
        "description": Key(str, default="", doc="one line for people"),
    },
    "lanes": {
        "count": Key(int, "", 1, 16, doc="product lanes on one product belt"),
        "rate_per_min": Key(
            list, "products/min", 1, 600, doc="nominal inflow range per lane [lo, hi]"
        ),
        "headway_s": Key(float, "s", 0.06, 10, doc="least time between two products of a lane"),
    },
    "product_belt": {
        "speed_m_per_s": Key(float, "m/s", 0.01, 5, doc="product belt speed v_P (constant)"),
        "counter_lead_s": Key(float, "s", 0, 60, None, doc="infeed counter -> vision"),
        "planning_x_m": Key(float, "m", 0, 100, None, doc="planning point (C1)"),
        "checkout_x_m": Key(float, "m", 0, 100, None, doc="product checkout"),
    },
    "boxes": {
        "layers": Key(int, "", 1, 8, doc="layers L of a box"),
        "slots_per_layer": Key(int, "", 1, 64, doc="slots S of a layer"),
        "patterns": Key(int, "", 1, 8, doc="box patterns P (box n takes pattern n mod P)"),
        "pitch_m": Key(float, "m", 0.05, 5, doc="box-belt travel between two boxes"),
        "infeed_x_m": Key(float, "m", 0, 100, doc="box detection (box infeed)"),
        "checkout_x_m": Key(float, "m", 0, 100, None, doc="box checkout"),
    },
    "robots": {
        "x_m": Key(list, "m", 0, 100, doc="robot centres, in the order of x"),
        "layer": Key(list, "", 0, 7, item=int, doc="the layer each robot fills (0: bottom)"),
        "pattern": Key(list, "", 0, 7, item=int, doc="the box pattern each robot serves"),
        "cycle_s": Key(float, "s", 0.05, 10, doc="one pick-and-place cycle"),
        "pick_at_s": Key(float, "s", 0, 10, doc="pick instant into the cycle"),
        "cycle_cv": Key(float, "", 0, 1, 0.0, doc="cycle jitter's coefficient of variation"),
        "cycle_min_s": Key(float, "s", 0.05, 10, doc="shortest jittered cycle"),
        "hold_s": Key(float, "s", 0, 30, doc="longest hold of a product waiting for a slot"),
        "pick_half_m": Key(float, "m", 0.01, 10, doc="half length of a pick window"),
        "place_half_m": Key(float, "m", 0.01, 10, doc="half length of a place window"),
    },
    "box_belt": {
        "v_min_m_per_s": Key(float, "m/s", 0, 5, doc="slowest box-belt command"),
        "v_max_m_per_s": Key(float, "m/s", 0.001, 5, doc="fastest box-belt command"),
        "a_drive_m_per_s2": Key(float, "m/s^2", 0.001, 50, doc="the drive's acceleration limit"),
        "a_max_m_per_s2": Key(float, "m/s^2", 0.0001, 50, doc="smooth-control requirement"),
    },
    "control": {
        "gamma_s": Key(float, "s", 0, 30, doc="control delay"),
        "delta_s": Key(float, "s", 0, 60, None, doc="planned delay of the policy"),
        "allow_uncommitted_plans": Key(bool, default=False, doc="accept a short delta"),
    },
    "capacities": {
        "products": Key(int, "", 8, 100_000, None, doc="unassigned products in the pool"),
        "bookings": Key(int, "", 2, 1024, 16, doc="booked cycles a robot can queue"),
        "boxes": Key(int, "", 4, 10_000, None, doc="boxes on the box belt"),
        "infeed": Key(int, "", 2, 100_000, None, doc="products of one lane on the infeed"),
        "commands": Key(int, "", 1, 1024, None, doc="command ring: most (gamma+delta)/dk"),
        "history": Key(int, "", 1, 1024, 30, doc="control steps of observation history"),
    },
}


@dataclasses.dataclass(frozen=True)
class Machine:
    """A checked machine file: every number of the line, derived ones filled in.

    Attributes are in SI units (m, s, m/s) and products/min; tuples per robot are in
    the order of x. ``source`` is the file it came from (not part of :meth:`digest`).
    """

    name: str
    description: str
    n_lanes: int
    rate_lo: float
    rate_hi: float
    headway_s: float
    v_product: float
    counter_lead_s: float
    plan_x: float
    product_checkout_x: float
    n_layers: int
    slots_per_layer: int
    n_patterns: int
    pitch: float
    box_infeed_x: float
    box_checkout_x: float
    robot_x: tuple[float, ...]
    robot_layer: tuple[int, ...]
    robot_pattern: tuple[int, ...]
    cycle_s: float
    pick_at_s: float
    cycle_cv: float
    cycle_min_s: float
    hold_s: float
    pick_half: float
    place_half: float
    v_min: float
    v_max: float
    a_drive: float
    a_max: float
    gamma_s: float
    delta_s: float
    allow_uncommitted_plans: bool
    product_capacity: int
    queue_capacity: int
    box_capacity: int
    infeed_capacity: int
    max_delay_steps: int
    history: int
    source: str = dataclasses.field(default="", compare=False)

    @property
    def n_robots(self) -> int:
        return len(self.robot_x)

    @property
    def nominal_rate(self) -> float:
        """Products/min per lane of the nominal speed: the middle of the range."""
        return 0.5 * (self.rate_lo + self.rate_hi)

    @property
    def matched_speed(self) -> float:
        """Box belt speed of the nominal inflow, m/s."""
        boxes_per_s = (
            self.n_lanes * self.nominal_rate / 60.0 / (self.n_layers * self.slots_per_layer)
        )
        return boxes_per_s * self.pitch

    def layout(self) -> dict[str, Any]:
        """What fixes a policy's shapes and meaning: lanes, robots, layers, patterns, slots."""
        return dict(
            n_lanes=self.n_lanes,
            n_robots=self.n_robots,
            n_layers=self.n_layers,
            n_patterns=self.n_patterns,
            slots_per_layer=self.slots_per_layer,
            robot_layer=list(self.robot_layer),
            robot_pattern=list(self.robot_pattern),
        )

    def to_dict(self) -> dict[str, Any]:
        """Every parsed value (lists for tuples), without ``source``."""
        d = dataclasses.asdict(self)
        d.pop("source")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def digest(self) -> str:
        """sha256 (hex) of the parsed values: the same line gives the same hash, whatever
        the file's comments, order or number formatting."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()

    def record(self) -> dict[str, Any]:
        """What a policy file records of its machine: name, layout and digest."""
        return dict(name=self.name, layout=self.layout(), sha256=self.digest())

    def cfg_fields(self) -> dict[str, Any]:
        """The :class:`packline.config.EnvConfig` fields the machine fixes."""
        return dict(
            n_lanes=self.n_lanes,
            n_robots=self.n_robots,
            n_layers=self.n_layers,
            n_patterns=self.n_patterns,
            product_capacity=self.product_capacity,
            queue_capacity=self.queue_capacity,
            box_capacity=self.box_capacity,
            infeed_capacity=self.infeed_capacity,
            max_delay_steps=self.max_delay_steps,
            history=self.history,
        )

    def param_fields(self) -> dict[str, Any]:
        """The :class:`packline.config.EnvParams` fields (and scenario ranges) it sets."""
        return dict(
            v_product=self.v_product,
            product_headway_s=self.headway_s,
            counter_lead_s=self.counter_lead_s,
            robot_x=list(self.robot_x),
            robot_pattern=list(self.robot_pattern),
            robot_layer=list(self.robot_layer),
            pick_half=self.pick_half,
            place_half=self.place_half,
            plan_x=self.plan_x,
            product_checkout_x=self.product_checkout_x,
            box_infeed_x=self.box_infeed_x,
            box_checkout_x=self.box_checkout_x,
            box_pitch=self.pitch,
            slots_per_layer=self.slots_per_layer,
            cycle_s=self.cycle_s,
            pick_at_s=self.pick_at_s,
            cycle_cv=self.cycle_cv,
            cycle_min_s=self.cycle_min_s,
            hold_s=self.hold_s,
            v_min=self.v_min,
            v_max=self.v_max,
            a_drive=self.a_drive,
            a_max=self.a_max,
            gamma_s=self.gamma_s,
            delta_s=self.delta_s,
            nominal_rate=self.nominal_rate,
            rate_lo=self.rate_lo,
            rate_hi=self.rate_hi,
        )


def layout_difference(layout: dict[str, Any], machine: str | os.PathLike | Machine) -> str:
    """How ``layout`` (a :meth:`Machine.layout`, as a policy file records it) differs
    from ``machine``'s: "k theirs vs mine; ..." ("" when it does not)."""
    return compare_layouts(layout, load_machine(machine).layout())


def compare_layouts(layout: dict[str, Any], other: dict[str, Any]) -> str:
    """How ``layout`` differs from ``other`` (both :meth:`Machine.layout` dicts, as a policy
    file records them or a plant publishes them): "k layout's vs other's; ..." ("" when
    it does not)."""
    return "; ".join(f"{k} {layout.get(k)} vs {v}" for k, v in other.items() if layout.get(k) != v)


def machine_names() -> list[str]:
    """The machines shipped with the package (``packline/machines/*.toml``)."""
    return sorted(p.stem for p in MACHINES_DIR.glob("*.toml"))


def machine_path(name_or_file: str | os.PathLike) -> pathlib.Path:
    """The file of a shipped machine's name, or the path given.

    Raises:
        MachineError: neither a shipped machine nor an existing file.
    """
    text = os.fspath(name_or_file)
    shipped = MACHINES_DIR / f"{text}.toml"
    if os.sep not in text and not text.endswith(".toml") and shipped.is_file():
        return shipped
    path = pathlib.Path(text)
    if path.is_file():
        return path
    raise MachineError(
        text, "file", f"no such machine file, nor a shipped machine ({', '.join(machine_names())})"
    )


_CACHE: dict[tuple[str, float], Machine] = {}


def load_machine(machine: str | os.PathLike | Machine | None = None) -> Machine:
    """Read and check a machine file (a shipped name or a path; None: the reference).

    Raises:
        MachineError: the file, the key and the reason of the first problem found.
    """
    if isinstance(machine, Machine):
        return machine
    path = machine_path(DEFAULT_MACHINE if machine is None else machine)
    stamp = (str(path.resolve()), path.stat().st_mtime)
    if stamp not in _CACHE:
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise MachineError(str(path), "toml", f"not valid TOML: {e}") from None
        _CACHE[stamp] = parse_machine(raw, str(path))
    return _CACHE[stamp]


def parse_machine(raw: dict[str, Any], source: str = "<machine>") -> Machine:
    """Check a parsed TOML table and compile it to a :class:`Machine`.

    Raises:
        MachineError: the first problem, naming ``source`` and the key.
    """
    values = _read_schema(raw, source)
    return _derive(values, source)


def _fail(source: str, key: str, reason: str):
    raise MachineError(source, key, reason)


_UNIT_TOKENS = {"m", "mm", "cm", "km", "s", "ms", "h", "hz", "per", "s2", "in", "ft"}


def _suffix(key: str) -> tuple[str, str]:
    """(quantity, unit) of a key: ``speed_mm_per_s`` -> (``speed``, ``mm_per_s``)."""
    parts = key.split("_")
    for i in range(1, len(parts)):
        if parts[i] in _UNIT_TOKENS or (parts[i] == "min" and parts[i - 1] == "per"):
            return "_".join(parts[:i]), "_".join(parts[i:])
    return key, ""


def _unknown(source: str, section: str, key: str, known: dict[str, Key]):
    """Refuse an unknown key: a known quantity in another unit, or no key at all."""
    name = f"{section}.{key}" if section else key
    stem, unit = _suffix(key)
    for other in known:
        if unit and _suffix(other)[0] == stem and other != key:
            _fail(source, name, f"wrong unit: {section}.{other} is in {known[other].unit or '1'}")
    _fail(source, name, f"unknown key (known in [{section or 'top'}]: {', '.join(known)})")


def _read_schema(raw: dict[str, Any], source: str) -> dict[str, Any]:
    """Every key of :data:`SCHEMA`, typed and in range (None where derived later)."""
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key in SCHEMA[""] or key in SCHEMA:
            continue
        if not isinstance(value, dict):
            _unknown(source, "", key, SCHEMA[""])
        _fail(source, key, f"unknown section (known: {', '.join(s for s in SCHEMA if s)})")
    for section, keys in SCHEMA.items():
        table = raw if not section else raw.get(section, {})
        if not isinstance(table, dict):
            _fail(source, section, "must be a table ([section])")
        for key in table:
            if key not in keys and (section or key not in SCHEMA):
                _unknown(source, section, key, keys)
        for key, spec in keys.items():
            name = f"{section}.{key}" if section else key
            if key not in table:
                if spec.default is _M:
                    _fail(
                        source, name, f"missing ({spec.doc}{', ' + spec.unit if spec.unit else ''})"
                    )
                out[name] = spec.default
                continue
            out[name] = _typed(source, name, table[key], spec)
    return out


def _typed(source: str, name: str, value: Any, spec: Key) -> Any:
    """``value`` checked against ``spec``'s type and range."""
    unit = f" {spec.unit}" if spec.unit else ""

    def scalar(v, kind):
        if kind is bool:
            if not isinstance(v, bool):
                _fail(source, name, f"must be true or false, got {v!r}")
            return v
        if kind is str:
            if not isinstance(v, str):
                _fail(source, name, f"must be a string, got {v!r}")
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(source, name, f"must be a number{unit}, got {v!r}")
        if kind is int and (isinstance(v, float) and not v.is_integer()):
            _fail(source, name, f"must be a whole number, got {v!r}")
        v = kind(v)
        if not math.isfinite(v):
            _fail(source, name, f"must be finite, got {v!r}")
        if (spec.lo is not None and v < spec.lo) or (spec.hi is not None and v > spec.hi):
            _fail(
                source,
                name,
                f"{v:g}{unit} is outside the plausible [{spec.lo:g}, {spec.hi:g}]{unit}",
            )
        return v

    if spec.kind is list:
        if not isinstance(value, list) or not value:
            _fail(source, name, f"must be a non-empty list of numbers{unit}, got {value!r}")
        return tuple(scalar(v, spec.item) for v in value)
    return scalar(value, spec.kind)


def _ticks(seconds: float) -> int:
    return round(seconds / DT_S)


def _derive(v: dict[str, Any], source: str) -> Machine:
    """Fill the derived values and check the layout as a whole."""
    robots = _robots(v, source)
    x, layer, pattern = robots
    ph, plh = v["robots.pick_half_m"], v["robots.place_half_m"]
    plan_x = _default(v, "product_belt.planning_x_m", round(x[0] - ph, 9))
    product_co = _default(v, "product_belt.checkout_x_m", round(x[-1] + ph, 9))
    box_co = _default(v, "boxes.checkout_x_m", round(x[-1] + plh, 9))
    _check_windows(v, source, x, plan_x, product_co, box_co)
    lo, hi = _rate_range(v, source)
    gamma = v["control.gamma_s"]
    delta = _delta(v, source, plan_x, product_co)
    lead = _default(v, "product_belt.counter_lead_s", max(gamma + delta - CONTROL_S, 0.0))
    for key, seconds in (("control.gamma_s", gamma), ("control.delta_s", delta)):
        if abs(seconds / CONTROL_S - round(seconds / CONTROL_S)) > 1e-9:
            _fail(
                source,
                key,
                f"{seconds:g} s is not a whole number of control steps ({CONTROL_S:g} s)",
            )
    if abs(lead / DT_S - _ticks(lead)) > 1e-6:
        _fail(
            source,
            "product_belt.counter_lead_s",
            f"{lead:g} s is not a whole number of ticks ({DT_S:g} s)",
        )
    _check_capacity(v, source, layer, pattern, hi)
    _check_speeds(v, source, lo, hi)
    caps = _capacities(v, source, lead, delta, product_co, box_co)
    return Machine(
        name=v["name"],
        description=v["description"],
        n_lanes=v["lanes.count"],
        rate_lo=lo,
        rate_hi=hi,
        headway_s=v["lanes.headway_s"],
        v_product=v["product_belt.speed_m_per_s"],
        counter_lead_s=lead,
        plan_x=plan_x,
        product_checkout_x=product_co,
        n_layers=v["boxes.layers"],
        slots_per_layer=v["boxes.slots_per_layer"],
        n_patterns=v["boxes.patterns"],
        pitch=v["boxes.pitch_m"],
        box_infeed_x=v["boxes.infeed_x_m"],
        box_checkout_x=box_co,
        robot_x=x,
        robot_layer=layer,
        robot_pattern=pattern,
        cycle_s=v["robots.cycle_s"],
        pick_at_s=v["robots.pick_at_s"],
        cycle_cv=v["robots.cycle_cv"],
        cycle_min_s=v["robots.cycle_min_s"],
        hold_s=v["robots.hold_s"],
        pick_half=ph,
        place_half=plh,
        v_min=v["box_belt.v_min_m_per_s"],
        v_max=v["box_belt.v_max_m_per_s"],
        a_drive=v["box_belt.a_drive_m_per_s2"],
        a_max=v["box_belt.a_max_m_per_s2"],
        gamma_s=gamma,
        delta_s=delta,
        allow_uncommitted_plans=v["control.allow_uncommitted_plans"],
        source=source,
        **caps,
    )


def _default(v: dict[str, Any], key: str, derived):
    return derived if v[key] is None else v[key]


def _robots(v: dict[str, Any], source: str):
    """Robot centres, layers and patterns: equal lengths, sorted by x, every pair served."""
    x, layer, pattern = v["robots.x_m"], v["robots.layer"], v["robots.pattern"]
    for key, arr in (("robots.layer", layer), ("robots.pattern", pattern)):
        if len(arr) != len(x):
            _fail(source, key, f"{len(arr)} entries for {len(x)} robots (robots.x_m)")
    if any(b <= a for a, b in zip(x, x[1:])):
        _fail(source, "robots.x_m", f"robot centres must increase along the belt, got {list(x)}")
    n_layers, n_patterns = v["boxes.layers"], v["boxes.patterns"]
    for key, arr, n, what in (
        ("robots.layer", layer, n_layers, "boxes.layers"),
        ("robots.pattern", pattern, n_patterns, "boxes.patterns"),
    ):
        bad = [a for a in arr if a >= n]
        if bad:
            _fail(source, key, f"{bad[0]} is not below {what} = {n}")
    served = set(zip(pattern, layer))
    for p in range(n_patterns):
        for lay in range(n_layers):
            if (p, lay) not in served:
                _fail(source, "robots", f"no robot serves pattern {p}, layer {lay}")
    return x, layer, pattern


def _check_windows(v, source, x, plan_x, product_co, box_co):
    """Pick windows between the planning point and product checkout; place windows on
    the box belt between box infeed and checkout."""
    ph, plh, infeed = v["robots.pick_half_m"], v["robots.place_half_m"], v["boxes.infeed_x_m"]
    eps = 1e-9
    if x[0] - ph < plan_x - eps:
        _fail(
            source,
            "product_belt.planning_x_m",
            f"{plan_x:g} m is past robot 1's pick window "
            f"({x[0] - ph:g} m): products would be planned inside it",
        )
    if x[-1] + ph > product_co + eps:
        _fail(
            source,
            "product_belt.checkout_x_m",
            f"{product_co:g} m cuts the last robot's pick window (it ends at {x[-1] + ph:g} m)",
        )
    if x[0] - plh < infeed - eps:
        _fail(
            source,
            "robots.place_half_m",
            f"robot 1's place window starts at {x[0] - plh:g} m, "
            f"before the box infeed ({infeed:g} m): it does not fit the box belt",
        )
    if x[-1] + plh > box_co + eps:
        _fail(
            source,
            "boxes.checkout_x_m",
            f"{box_co:g} m cuts the last robot's place window (it ends at {x[-1] + plh:g} m)",
        )
    if box_co - infeed < 2 * v["boxes.pitch_m"]:
        _fail(source, "boxes.pitch_m", "the box belt from infeed to checkout holds under two boxes")
    if v["robots.pick_at_s"] >= v["robots.cycle_s"]:
        _fail(source, "robots.pick_at_s", "the pick must come before the cycle's end")
    if v["robots.cycle_min_s"] > v["robots.cycle_s"]:
        _fail(source, "robots.cycle_min_s", "exceeds the nominal cycle_s")


def _rate_range(v, source) -> tuple[float, float]:
    rates = v["lanes.rate_per_min"]
    if len(rates) != 2 or not rates[0] <= rates[1]:
        _fail(source, "lanes.rate_per_min", f"must be [lo, hi] with lo <= hi, got {list(rates)}")
    most = 60.0 / v["lanes.headway_s"]
    if rates[1] > 0.95 * most:
        _fail(
            source,
            "lanes.rate_per_min",
            f"{rates[1]:g}/min is over 95 % of what the headway allows ({most:g}/min)",
        )
    return float(rates[0]), float(rates[1])


def transit_ticks(plan_x: float, product_co: float, v_product: float) -> int:
    """Ticks from the planning point to product checkout at v_P."""
    return _ticks((product_co - plan_x) / v_product)


def _delta(v, source, plan_x, product_co) -> float:
    """The planned delay: the file's, or the smallest whole second with gamma + delta
    covering the transit from the planning point to product checkout."""
    gamma, step = v["control.gamma_s"], round(CONTROL_S / DT_S)
    need = transit_ticks(plan_x, product_co, v["product_belt.speed_m_per_s"])
    default = max(-(-need // step) * CONTROL_S - gamma, 0.0)
    delta = _default(v, "control.delta_s", default)
    if _ticks(gamma + delta) < need and not v["control.allow_uncommitted_plans"]:
        _fail(
            source,
            "control.delta_s",
            f"gamma + delta = {gamma + delta:g} s is under the "
            f"{need * DT_S:g} s from the planning point to product checkout: plans would use "
            "speeds not yet committed (set allow_uncommitted_plans = true to mean it)",
        )
    return float(delta)


def _check_capacity(v, source, layer, pattern, rate_hi):
    """Each (pattern, layer)'s robots pick at least 1.1 x the products it needs."""
    n_lanes, n_layers, n_patterns = v["lanes.count"], v["boxes.layers"], v["boxes.patterns"]
    need = n_lanes * rate_hi / (n_layers * n_patterns)
    per_robot = 60.0 / v["robots.cycle_s"]
    for p in range(n_patterns):
        for lay in range(n_layers):
            n = sum(1 for a, b in zip(pattern, layer) if (a, b) == (p, lay))
            if n * per_robot < CAPACITY_MARGIN * need:
                _fail(
                    source,
                    "robots.cycle_s",
                    f"pattern {p}, layer {lay}: {n} robot(s) pick "
                    f"{n * per_robot:.1f}/min, under {CAPACITY_MARGIN} x the {need:.1f}/min "
                    f"the nominal inflow's top ({rate_hi:g}/min per lane) needs",
                )


def _check_speeds(v, source, lo, hi):
    v_min, v_max = v["box_belt.v_min_m_per_s"], v["box_belt.v_max_m_per_s"]
    if v_min > v_max:
        _fail(source, "box_belt.v_min_m_per_s", f"{v_min:g} exceeds v_max_m_per_s {v_max:g}")
    slots = v["boxes.layers"] * v["boxes.slots_per_layer"]
    matched = v["lanes.count"] * hi / 60.0 / slots * v["boxes.pitch_m"]
    if matched > v_max:
        _fail(
            source,
            "box_belt.v_max_m_per_s",
            f"{v_max:g} m/s is under the matched speed of the "
            f"nominal range's top ({matched:.3f} m/s)",
        )
    if v_max * DT_S >= v["boxes.pitch_m"]:
        _fail(source, "box_belt.v_max_m_per_s", "v_max x dt must stay under the box pitch")


def _capacities(v, source, lead, delta, product_co, box_co) -> dict[str, int]:
    """The static array sizes: the file's, or what the layout and rates need."""
    headway = v["lanes.headway_s"]
    delay_steps = round((v["control.gamma_s"] + delta) / CONTROL_S)
    worst_infeed = _ticks(lead) // max(math.floor(headway / DT_S), 1) + 1
    span = (box_co - v["boxes.infeed_x_m"]) / v["boxes.pitch_m"]
    pool = v["lanes.count"] * product_co / v["product_belt.speed_m_per_s"] / headway
    derived = dict(
        product_capacity=16 * math.ceil(1.25 * pool / 16),
        queue_capacity=v["capacities.bookings"],
        box_capacity=math.ceil(span - 1e-9) + 3,
        infeed_capacity=8 * math.ceil((worst_infeed + 4) / 8),
        max_delay_steps=delay_steps + 3,
        history=v["capacities.history"],
    )
    keys = dict(
        product_capacity="products",
        box_capacity="boxes",
        infeed_capacity="infeed",
        max_delay_steps="commands",
    )
    caps = dict(derived)
    for field, key in keys.items():
        given = v[f"capacities.{key}"]
        caps[field] = derived[field] if given is None else given
    if caps["max_delay_steps"] < delay_steps:
        _fail(
            source,
            "capacities.commands",
            f"{caps['max_delay_steps']} is under (gamma + delta) / dk = {delay_steps}",
        )
    if caps["box_capacity"] < math.ceil(span - 1e-9) + 2:
        _fail(
            source,
            "capacities.boxes",
            f"{caps['box_capacity']} slots are too few for {span:.1f} box pitches on the belt",
        )
    if caps["infeed_capacity"] < worst_infeed:
        _fail(
            source,
            "capacities.infeed",
            f"up to {worst_infeed} products of a lane can be on "
            f"the infeed; {caps['infeed_capacity']} is too few",
        )
    return caps
