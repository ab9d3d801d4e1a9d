"""The plant's OPC UA address space: the machine object, its typed variables and methods.

One object, ``PackagingLine`` (namespace ``urn:packline:plant``), with PackML's
``Status`` and ``Admin`` where a PackML name fits, and ``Control`` for what a hosted
policy reads and answers. Every variable declares its VariantType and carries an
``EngineeringUnits`` property (EUInformation, UNECE codes). Values are written only
through :class:`TypedVariable`, which refuses a value of another type instead of
coercing it (asyncua itself only logs a refused write).

:data:`VARIABLES` is the table of fixed variables (``docs/deploy.md`` shows it);
the observation spec's typed nodes follow the spec dict (:func:`spec_variables`), and
the machine's layout (its machine file's name, lanes, robots, layers, patterns and
hash) is published under ``Layout`` (:data:`LAYOUT`, :func:`layout_variables`).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from asyncua import Server, ua

from packline.machine import load_machine

NAMESPACE = "urn:packline:plant"
MACHINE = "PackagingLine"
UNECE = "http://www.opcfoundation.org/UA/units/un/cefact"
VT = ua.VariantType


@dataclasses.dataclass(frozen=True)
class Unit:
    """A UNECE Recommendation 20 unit, as OPC UA's EUInformation carries it."""

    code: str
    display: str
    description: str

    @property
    def unit_id(self) -> int:
        """OPC UA's UnitId of a UNECE code: its (up to three) characters as bytes."""
        uid = 0
        for ch in self.code:
            uid = (uid << 8) | ord(ch)
        return uid

    def eu(self) -> ua.EUInformation:
        return ua.EUInformation(
            NamespaceUri=UNECE,
            UnitId=self.unit_id,
            DisplayName=ua.LocalizedText(self.display),
            Description=ua.LocalizedText(self.description),
        )


ONE = Unit("C62", "", "dimensionless")
STEP = Unit("C62", "step", "control steps (dimensionless count)")
PIECE = Unit("H87", "pcs", "piece")
M_PER_S = Unit("MTS", "m/s", "metre per second")
M_PER_S2 = Unit("MSK", "m/s^2", "metre per second squared")
METRE = Unit("MTR", "m", "metre")
SECOND = Unit("SEC", "s", "second")
PACKAGES_PER_MIN = Unit("C94", "packages/min", "boxes out per minute (reciprocal minute)")
PRODUCTS_PER_MIN = Unit("C94", "products/min", "products per minute (reciprocal minute)")
TEXT = Unit("C62", "", "no unit (text)")


@dataclasses.dataclass(frozen=True)
class VarDef:
    """One variable: path under the machine object, declared type, unit, meaning.

    ``length`` makes it a one-dimensional array of that length (0: the
    observation's length, known when the plant starts).
    """

    path: str
    vtype: ua.VariantType
    unit: Unit
    meaning: str
    length: int | None = None


VARIABLES: tuple[VarDef, ...] = (
    VarDef("Status/StateCurrent", VT.Int32, ONE,
           "PackML state: 4 Idle (before the first command), 6 Execute, 17 Complete"),
    VarDef("Status/UnitModeCurrent", VT.Int32, ONE, "PackML unit mode: 1 Production"),
    VarDef("Status/CurMachSpeed", VT.Float, PACKAGES_PER_MIN,
           "executed box belt speed at k as boxes per minute (v_B / box pitch x 60)"),
    VarDef("Status/MachSpeed", VT.Float, PACKAGES_PER_MIN,
           "the speed command in force (executing in [k, k+1)) as boxes per minute"),
    VarDef("Status/BeltSpeed", VT.Double, M_PER_S, "executed box belt speed v_B at instant k"),
    VarDef("Status/BeltSpeedCommand", VT.Double, M_PER_S,
           "the command in force: the one executing in [k, k+1)"),
    VarDef("Status/LastCommand", VT.Double, M_PER_S,
           "the last command committed (at step LastCommandStep; executes gamma + delta later)"),
    VarDef("Status/LastCommandStep", VT.Int64, STEP, "the step LastCommand was chosen at"),
    VarDef("Status/InCommand", VT.String, TEXT,
           "who commanded the last step: policy, fallback or shadow"),
    VarDef("Status/CommandedBy", VT.String, TEXT,
           "the session (user, client application URI) whose command the last step "
           "executed; empty when the fallback commanded it"),
    VarDef("Status/ControlOwner", VT.String, TEXT,
           "the session holding control (RequestControl); empty when none does"),
    VarDef("Status/Heartbeat", VT.Int64, ONE, "counts up every 0.25 s while the plant serves"),
    VarDef("Admin/ProdProcessedCount", VT.Int32, PIECE, "PackML: boxes out (the packages)"),
    VarDef("Admin/ProdDefectiveCount", VT.Int32, PIECE,
           "PackML: boxes out partly filled or empty"),
    VarDef("Admin/ProductsDetected", VT.Int32, PIECE, "products the vision detected"),
    VarDef("Admin/ProductsPacked", VT.Int32, PIECE, "products placed in boxes"),
    VarDef("Admin/ProductsLost", VT.Int32, PIECE, "products lost (unpicked or rejected)"),
    VarDef("Admin/ProductsInMachine", VT.Int32, PIECE, "detected, neither packed nor lost yet"),
    VarDef("Admin/BoxesOut", VT.Int32, PIECE, "boxes that left at box checkout"),
    VarDef("Admin/PartialBoxes", VT.Int32, PIECE, "boxes that left partly filled"),
    VarDef("Admin/EmptyBoxes", VT.Int32, PIECE, "boxes that left empty"),
    VarDef("Admin/PolicySteps", VT.Int32, STEP, "steps commanded by the policy"),
    VarDef("Admin/FallbackSteps", VT.Int32, STEP,
           "steps with no valid command in time: commanded by the fallback"),
    VarDef("Admin/ShadowSteps", VT.Int32, STEP,
           "steps the fallback commanded while the policy reported in shadow"),
    VarDef("Admin/RejectedCommands", VT.Int32, ONE,
           "commands and shadow reports rejected by the safety layer"),
    VarDef("Admin/RefusedRequests", VT.Int32, ONE,
           "requests refused: credentials, certificate, anonymous or observer calls, "
           "and commands or control requests of a session not in control"),
    VarDef("Admin/AccelLimitedSteps", VT.Int32, STEP, "commands held to a_B,max (--limit-accel)"),
    VarDef("Admin/MaxAbsAccel", VT.Double, M_PER_S2, "max |a_B| at control instants so far"),
    VarDef("Admin/AccelViolations", VT.Int32, STEP, "control steps with |a_B| > a_B,max"),
    VarDef("Control/ControlStep", VT.Int64, STEP,
           "k: the step whose observation is published and whose command is awaited"),
    VarDef("Control/Observation", VT.Float, ONE,
           "the observation for step k (features in [-1, 1], oldest frame first)", length=0),
    VarDef("Control/TraceName", VT.String, TEXT, "the trace being replayed"),
    VarDef("Control/RunIndex", VT.Int32, ONE, "index of the trace in the suite, from 0"),
    VarDef("Control/RunCount", VT.Int32, ONE, "traces in the suite"),
    VarDef("Control/StepsTotal", VT.Int64, STEP, "control steps of this trace"),
    VarDef("Control/DeadlineS", VT.Double, SECOND,
           "how long the plant waits for a command (-1: forever)"),
    VarDef("Control/ObservationSpec/Json", VT.String, TEXT,
           "the observation spec as JSON (packline.deploy.spec.observation_spec)"),
)  # fmt: skip

# The machine's layout (packline.machine.Machine.record), written once: node path, type,
# unit, the record's key (under "layout" but for name and sha256), meaning. The robot
# arrays have one entry a robot.
LAYOUT: tuple[tuple[str, ua.VariantType, Unit, str, str], ...] = (
    ("Layout/MachineName", VT.String, TEXT, "name",
     "the machine file's name (a shipped one: packline/machines/NAME.toml)"),
    ("Layout/MachineSha256", VT.String, TEXT, "sha256",
     "sha256 of the parsed machine file (its values, not its bytes)"),
    ("Layout/Lanes", VT.Int32, ONE, "n_lanes",
     "product lanes: one inflow feature each in a frame, lane 0 first"),
    ("Layout/Robots", VT.Int32, ONE, "n_robots", "robots along the product belt"),
    ("Layout/Layers", VT.Int32, ONE, "n_layers", "layers of a box"),
    ("Layout/Patterns", VT.Int32, ONE, "n_patterns", "box patterns (box n takes n mod P)"),
    ("Layout/SlotsPerLayer", VT.Int32, PIECE, "slots_per_layer", "slots of a box layer"),
    ("Layout/RobotLayer", VT.Int32, ONE, "robot_layer",
     "the layer each robot fills, in the order of x (0: bottom)"),
    ("Layout/RobotPattern", VT.Int32, ONE, "robot_pattern",
     "the box pattern each robot serves, in the order of x"),
    ("Layout/Json", VT.String, TEXT, "",
     "the machine record as JSON: name, layout, sha256 (a controller compares its policy's)"),
)  # fmt: skip

# Methods under Control: name -> meaning (inputs Step: Int64, Speed: Double m/s).
METHODS = {
    "SetMachSpeed": "command the box belt speed for step Step (executes gamma + delta later)",
    "ReportShadowSpeed": "report what the policy would command for Step; never executed",
}
# Methods under Control without inputs: name -> meaning.
CONTROL_METHODS = {
    "RequestControl": "take control (or renew it): BadLocked while another session holds it",
    "ReleaseControl": "give control back (the fallback commands until a session takes it)",
}

_SPEC_UNITS = {
    "gamma_s": SECOND, "delta_s": SECOND, "control_s": SECOND, "inflow_window_s": SECOND,
    "counter_lead_s": SECOND, "v_min": M_PER_S, "v_max": M_PER_S, "box_pitch": METRE,
    "inflow_hi": PRODUCTS_PER_MIN, "slots_per_layer": PIECE, "history": STEP,
}  # fmt: skip


def camel(name: str) -> str:
    """``gamma_s`` -> ``GammaS``: the node name of a spec key."""
    return "".join(part[:1].upper() + part[1:] for part in name.split("_"))


def _spec_vtype(value: Any) -> tuple[ua.VariantType, int | None]:
    if isinstance(value, bool):
        return VT.Boolean, None
    if isinstance(value, int):
        return VT.Int32, None
    if isinstance(value, float):
        return VT.Double, None
    if isinstance(value, str):
        return VT.String, None
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return VT.String, len(value)
    if isinstance(value, list) and value and all(isinstance(v, float) for v in value):
        return VT.Double, len(value)
    raise TypeError(f"observation spec value {value!r} has no OPC UA type here")


def spec_variables(spec: dict, prefix: str = "Control/ObservationSpec") -> list[tuple]:
    """(VarDef, value) of every typed node of the observation spec; dicts become objects."""
    out = []
    for key, value in spec.items():
        path = f"{prefix}/{camel(key)}"
        if isinstance(value, dict):
            out += spec_variables(value, path)
            continue
        vtype, length = _spec_vtype(value)
        unit = _SPEC_UNITS.get(key, TEXT if vtype == VT.String else ONE)
        out.append((VarDef(path, vtype, unit, f"observation spec: {key}", length), value))
    return out


def layout_variables(record: dict) -> list[tuple]:
    """(VarDef, value) of every ``Layout`` node of a machine record (name, layout, sha256)."""
    import json

    layout = record["layout"]
    out = []
    for path, vtype, unit, key, meaning in LAYOUT:
        if not key:
            value = json.dumps(record, sort_keys=True)
        else:
            value = record[key] if key in ("name", "sha256") else layout[key]
        length = len(value) if isinstance(value, list) else None
        out.append((VarDef(path, vtype, unit, meaning, length), value))
    return out


_INT_RANGE = {VT.Int32: (-(2**31), 2**31 - 1), VT.Int64: (-(2**63), 2**63 - 1)}


def _check_scalar(value: Any, vtype: ua.VariantType, where: str) -> Any:
    """``value`` as the Python value of ``vtype``; TypeError for any other kind."""
    if vtype == VT.Boolean and isinstance(value, (bool, np.bool_)):
        return bool(value)
    if (
        vtype in _INT_RANGE
        and isinstance(value, (int, np.integer))
        and not isinstance(value, (bool, np.bool_))
    ):
        lo, hi = _INT_RANGE[vtype]
        if not lo <= int(value) <= hi:
            raise TypeError(f"{where}: {value} does not fit {vtype.name}")
        return int(value)
    if vtype == VT.Double and isinstance(value, (float, np.floating)):
        return float(value)
    if vtype == VT.Float and isinstance(value, (float, np.floating)):
        f32 = np.float32(value)
        if math.isfinite(float(value)) and float(f32) != float(value):
            raise TypeError(f"{where}: {value!r} is not a float32 value (would be rounded)")
        return float(f32)
    if vtype == VT.String and isinstance(value, str):
        return value
    raise TypeError(f"{where}: {type(value).__name__} {value!r} is not {vtype.name}")


class TypedVariable:
    """A server variable written only with the VariantType it declares."""

    def __init__(self, server: Server, node, d: VarDef):
        self.server, self.node, self.d = server, node, d

    def variant(self, value: Any) -> ua.Variant:
        """``value`` as a Variant of the declared type; TypeError otherwise (no coercion)."""
        d = self.d
        if d.length is None:
            return ua.Variant(_check_scalar(value, d.vtype, d.path), d.vtype)
        if isinstance(value, np.ndarray):
            if d.vtype == VT.Float and value.dtype != np.float32:
                raise TypeError(f"{d.path}: array of {value.dtype}, declared float32")
            if d.vtype == VT.Float and value.shape == (d.length,):
                return ua.Variant(value.tolist(), d.vtype)  # float32 by its dtype: exact
            value = value.tolist()
        if not isinstance(value, (list, tuple)) or len(value) != d.length:
            raise TypeError(f"{d.path}: expected {d.length} values of {d.vtype.name}")
        return ua.Variant([_check_scalar(v, d.vtype, d.path) for v in value], d.vtype)

    async def write(self, value: Any, when: datetime.datetime | None = None) -> None:
        """Write ``value`` with source and server timestamps ``when`` (now if None)."""
        when = when or datetime.datetime.now(datetime.UTC)
        dv = ua.DataValue(self.variant(value), SourceTimestamp=when, ServerTimestamp=when)
        await self.server.write_attribute_value(self.node.nodeid, dv)


MethodHandler = Callable[..., Awaitable[Any]]


@dataclasses.dataclass
class MachineNodes:
    """The built address space: typed variables by path, and the namespace index."""

    ns: int
    variables: dict[str, TypedVariable]

    def __getitem__(self, path: str) -> TypedVariable:
        return self.variables[path]


def _initial(d: VarDef) -> Any:
    zero = {VT.Boolean: False, VT.String: "", VT.Int32: 0, VT.Int64: 0}.get(d.vtype, 0.0)
    return zero if d.length is None else [zero] * d.length


async def _folder(server: Server, parent, ns: int, path: str, cache: dict):
    """The object at ``path`` (made on first use), e.g. ``Control/ObservationSpec``."""
    if path in cache:
        return cache[path]
    head, _, name = path.rpartition("/")
    up = await _folder(server, parent, ns, head, cache) if head else parent
    node = await up.add_object(ua.NodeId(f"{MACHINE}.{path.replace('/', '.')}", ns), name)
    cache[path] = node
    return node


async def _add_variable(server: Server, parent, ns: int, d: VarDef, value: Any, cache: dict):
    head, _, name = d.path.rpartition("/")
    folder = await _folder(server, parent, ns, head, cache)
    nodeid = ua.NodeId(f"{MACHINE}.{d.path.replace('/', '.')}", ns)
    placeholder = TypedVariable(server, None, d)
    var = placeholder.variant(value)
    if d.length is not None:
        var = ua.Variant(var.Value, d.vtype, Dimensions=[d.length])
    node = await folder.add_variable(nodeid, name, var, datatype=ua.NodeId(d.vtype.value))
    await node.add_property(
        ua.NodeId(f"{MACHINE}.{d.path.replace('/', '.')}.EngineeringUnits", ns),
        "EngineeringUnits",
        ua.Variant(d.unit.eu(), VT.ExtensionObject),
        datatype=ua.NodeId(ua.ObjectIds.EUInformation),
    )
    description = ua.DataValue(ua.Variant(ua.LocalizedText(d.meaning), VT.LocalizedText))
    await node.write_attribute(ua.AttributeIds.Description, description)
    return TypedVariable(server, node, d)


def _arguments() -> list[ua.Argument]:
    step = ua.Argument(Name="Step", DataType=ua.NodeId(VT.Int64.value), ValueRank=-1)
    step.Description = ua.LocalizedText("the control step the command answers")
    speed = ua.Argument(Name="Speed", DataType=ua.NodeId(VT.Double.value), ValueRank=-1)
    speed.Description = ua.LocalizedText("box belt speed, m/s, in [v_min, v_max]")
    return [step, speed]


async def build(
    server: Server,
    obs_dim: int,
    spec: dict,
    methods: dict[str, MethodHandler],
    record: dict | None = None,
) -> MachineNodes:
    """Add the machine object to ``server``: variables, spec and layout nodes, methods.

    Args:
        server: an initialised asyncua server.
        obs_dim: D, the observation's length.
        spec: the observation spec (written once into its JSON and typed nodes).
        methods: a handler for each name of :data:`METHODS` and
            :data:`CONTROL_METHODS`, called with the parent's NodeId and the input
            Variants.
        record: the machine's record (``packline.machine.Machine.record``), written
            once into the ``Layout`` nodes; None: the reference line's.

    Returns:
        The typed variables by path (the spec's and the layout's included, already
        written).
    """
    import json

    record = load_machine().record() if record is None else record
    ns = await server.register_namespace(NAMESPACE)
    machine = await server.nodes.objects.add_object(ua.NodeId(MACHINE, ns), MACHINE)
    cache: dict = {}
    out = {}
    fixed = [dataclasses.replace(d, length=obs_dim) if d.length == 0 else d for d in VARIABLES]
    for d in fixed:
        value = json.dumps(spec, sort_keys=True) if d.path.endswith("/Json") else _initial(d)
        out[d.path] = await _add_variable(server, machine, ns, d, value, cache)
    for d, value in spec_variables(spec) + layout_variables(record):
        out[d.path] = await _add_variable(server, machine, ns, d, value, cache)
    control = await _folder(server, machine, ns, "Control", cache)
    for name in METHODS:
        await control.add_method(
            ua.NodeId(f"{MACHINE}.Control.{name}", ns), name, methods[name], _arguments(), []
        )
    for name in CONTROL_METHODS:
        await control.add_method(ua.NodeId(f"{MACHINE}.Control.{name}", ns), name, methods[name])
    return MachineNodes(ns, out)


def node_id(ns: int, path: str) -> ua.NodeId:
    """The NodeId of a variable, object or method at ``path`` under the machine object."""
    return ua.NodeId(f"{MACHINE}.{path.replace('/', '.')}", ns)


def markdown_table() -> str:
    """The fixed variables and methods as a Markdown table (node, type, unit, meaning)."""
    rows = ["| node | type | unit | meaning |", "|---|---|---|---|"]
    for d in VARIABLES:
        kind = d.vtype.name + ("[D]" if d.length == 0 else "")
        unit = f"{d.unit.code} ({d.unit.display})" if d.unit.display else d.unit.code
        rows.append(f"| `{d.path}` | {kind} | {unit} | {d.meaning} |")
    for name, meaning in METHODS.items():
        rows.append(f"| `Control/{name}(Step, Speed)` | method (Int64, Double) | MTS (m/s) | "
                    f"{meaning} |")  # fmt: skip
    for name, meaning in CONTROL_METHODS.items():
        rows.append(f"| `Control/{name}()` | method (no inputs) | C62 | {meaning} |")
    for path, vtype, unit, key, meaning in LAYOUT:
        kind = vtype.name + ("[n_robots]" if key.startswith("robot_") else "")
        shown = f"{unit.code} ({unit.display})" if unit.display else unit.code
        rows.append(f"| `{path}` | {kind} | {shown} | {meaning} |")
    return "\n".join(rows)
