"""The virtual plant: the simulator standing in for the machine, served over OPC UA.

:class:`Line` is the simulated machine: a trace replayed exactly from a warm line,
as ``eval.run`` replays it (same params, same reset key), one jitted control step
at a time. :class:`Plant` is its control system: at each step k it publishes the
observation for k (:class:`~.server.PlantServer`), waits for the command answering
k (lockstep: up to a deadline; realtime: until the next tick), passes it through
the safety layer, or else lets the fallback command k, and steps the line with the
action of that speed (the inverse of ``env.speed_of_action``).

Per trace it writes ``NAME.profile.csv`` (``step,action`` and what commanded each
step: ``eval.run --controller profile:NAME.profile.csv`` replays it, the same run
bit for bit) and ``NAME.run.json`` (its options, Table I metrics, fallback and
rejection counts, conservation).
"""

from __future__ import annotations

import asyncio
import collections
import csv
import dataclasses
import json
import logging
import math
import signal
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from packline import controllers as pc
from packline import delays, env
from packline import metrics as mt
from packline import trace_scenario as ts
from packline.config import EnvConfig, machine_config
from packline.deploy import spec as dspec
from packline.deploy.safety import Answer, Source, SpeedLimits, limit_accel
from packline.deploy.server import PACKML_COMPLETE, PACKML_EXECUTE, PlantServer, Security
from packline.machine import DEFAULT_MACHINE, load_machine
from packline.timing import ticks

_log = logging.getLogger("packline.deploy.plant")
FALLBACKS = ("counterff", "baseline")
_PROFILE_COLUMNS = (
    "step", "time_s", "action", "command_m_per_s", "source", "shadow_m_per_s",
    "round_trip_ms", "rejected", "commanded_by",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class MachineOptions:
    """The simulated machine: what ``env.make_params`` gets besides the trace.

    Attributes:
        dt: simulation tick, s.
        warmup_s: steady warm-up before t = 0, s.
        history: observation frames; None: the machine file's (30 on the shipped ones).
        gamma_s, delta_s: control and planned delay, s; None: the machine file's (1 and
            8 on the reference).
        obs_matching: observe the line as predicted for k + gamma + delta.
        inflow_source: ``counter`` or ``vision``.
        obs_imbalance: each frame ends with the slot balance (a policy trained with it).
        seed: PRNG seed of the reset (as ``eval.run --seed``).
        fallback: the machine's own controller, ``counterff`` or ``baseline``.
        machine: the machine file (a shipped name or a path) the line is built from.
    """

    dt: float = 0.05
    warmup_s: float = EnvConfig.warmup_s
    history: int | None = None
    gamma_s: float | None = None
    delta_s: float | None = None
    obs_matching: bool = True
    inflow_source: str = "counter"
    obs_imbalance: bool = False
    seed: int = 0
    fallback: str = "counterff"
    machine: str = DEFAULT_MACHINE

    @classmethod
    def for_policy(cls, training: dict, **options) -> MachineOptions:
        """The plant a policy checks its spec against (``PolicyRuntime.training``).

        Args:
            training: the policy's env options (``PolicyRuntime.training``: delays,
                history, matching, inflow source and, when set, ``obs_imbalance``).
            **options: the other fields (``machine``, ``seed``, ``fallback``, ...).
        """
        return cls(
            history=int(training["history"]),
            gamma_s=float(training["gamma_s"]),
            delta_s=float(training["delta_s"]),
            obs_matching=bool(training["obs_matching"]),
            inflow_source=str(training["inflow_source"]),
            obs_imbalance=bool(training.get("obs_imbalance", False)),
            **options,
        )

    def config(self) -> EnvConfig:
        """The machine's static configuration with these options' tick, history, warm-up."""
        m = load_machine(self.machine)
        cfg = EnvConfig(
            dt=self.dt,
            history=m.history if self.history is None else self.history,
            warmup_s=self.warmup_s,
            inflow_source=self.inflow_source,
            obs_imbalance=self.obs_imbalance,
        )
        return machine_config(m, cfg)

    def overrides(self) -> dict:
        """``env.make_params``'s machine and overrides: the delays, the matching."""
        m = load_machine(self.machine)
        gamma = m.gamma_s if self.gamma_s is None else self.gamma_s
        delta = m.delta_s if self.delta_s is None else self.delta_s
        return dict(machine=m, gamma_s=gamma, delta_s=delta, obs_matching=self.obs_matching)


def _fallback(name: str):
    if name not in FALLBACKS:
        raise ValueError(f"fallback {name!r}: use one of {', '.join(FALLBACKS)}")
    return pc.counter_feed_forward() if name == "counterff" else pc.baseline()


def _view(state, params, act):
    """What the plant reads at instant k (one device-to-host transfer)."""
    d = ticks(params).delay_steps
    k = state.step
    products, boxes = env.balance(state)
    return dict(
        obs=env.observe(state, params),
        speed=state.v,
        in_force=delays.targets(state.commands, k, k - 1 + d, 1)[0],
        last_command=delays.latest(state.commands, k - 1 + d),
        fallback=jax.numpy.asarray(act(state, params), jax.numpy.float32),
        summary=mt.summary(state.counters),
        balance=jax.numpy.stack([products, boxes]),
    )


def _host(view: dict) -> dict:
    """The view on the host: numpy scalars and arrays."""
    return jax.tree.map(lambda x: x[()] if x.ndim == 0 else x, jax.device_get(view))


class Line:
    """The simulated machine, one trace at a time; compiled once for traces of one size.

    Args:
        options: the machine.
        capacity: padded trace length per lane (``trace_scenario.trace_capacity``); every
            trace of a suite gets the suite's, as ``eval.run`` gives it.
    """

    def __init__(self, options: MachineOptions, capacity: int):
        self.options = options
        self.capacity = capacity
        act = _fallback(options.fallback)
        self._start = jax.jit(lambda key, p: self._with_view(env.reset(key, p), p, act))
        self._advance = jax.jit(lambda s, a, p: self._with_view(env.step(s, a, p)[0], p, act))
        self.params = None
        self.state = None
        self.view: dict = {}
        self.steps = 0

    @staticmethod
    def _with_view(state, params, act):
        return state, _view(state, params, act)

    def load(self, trace) -> None:
        """Reset to a warm line replaying ``trace`` (a ``packline.traces.Trace``)."""
        cfg = self.options.config()
        scen, cfg = ts.trace_scenario(trace.times_s, trace.lanes, cfg, trace.path, self.capacity)
        self.params = env.make_params(cfg, scen, **self.options.overrides())
        self.steps = ts.replay_steps(trace.times_s, cfg)
        key = jax.random.PRNGKey(self.options.seed)
        self.state, view = self._start(key, self.params)
        self.view = _host(view)

    def compile(self) -> None:
        """Compile the step now (a step from the loaded state, discarded)."""
        jax.block_until_ready(self._advance(self.state, np.float32(0.0), self.params))

    def step(self, action: np.float32) -> None:
        """One control step with ``action`` (float32, in [-1, 1])."""
        self.state, view = self._advance(self.state, np.float32(action), self.params)
        self.view = _host(view)

    @property
    def k(self) -> int:
        return int(self.state.step)

    def spec(self) -> dict:
        return dspec.observation_spec(self.params)

    def record(self) -> dict:
        """The machine's record the plant publishes (name, layout, sha256)."""
        return load_machine(self.options.machine).record()

    def limits(self) -> SpeedLimits:
        p = self.params
        return SpeedLimits(float(p.v_min), float(p.v_max), float(p.a_max), p.cfg.control_s)

    def action_of_speed(self, speed: float) -> np.float32:
        """The env action of a speed command (inverse of ``env.speed_of_action``)."""
        lo, hi = float(self.params.v_min), float(self.params.v_max)
        return np.float32(2.0 * (speed - lo) / max(hi - lo, 1e-9) - 1.0)

    def speed_of_action(self, action: float) -> float:
        lo, hi = float(self.params.v_min), float(self.params.v_max)
        return lo + (float(np.clip(action, -1.0, 1.0)) + 1.0) * 0.5 * (hi - lo)


@dataclasses.dataclass(frozen=True)
class ClockOptions:
    """How the plant paces control steps.

    Attributes:
        realtime: None for lockstep, else the speed-up factor (1: one step a second).
        deadline_s: how long to wait for a command; None waits forever (lockstep).
        first_deadline_s: the wait for the first command of the first trace (the
            plant is Idle until then); None waits forever.
        limit_accel: hold each command within a_B,max of the previous one.
        linger_s: seconds to keep serving after the last trace (clients read the end).
        wait_for_controller: realtime: stay Idle at step 0 until the first answer
            (up to ``first_deadline_s``), then start the clock (lockstep always waits).
        lease_steps: steps in a row without the holder's command after which its
            control lapses (the fallback commands them meanwhile).
    """

    realtime: float | None = None
    deadline_s: float | None = 1.0
    first_deadline_s: float | None = None
    limit_accel: bool = False
    linger_s: float = 1.0
    wait_for_controller: bool = False
    lease_steps: int = 3

    @property
    def label(self) -> str:
        """``lockstep`` or ``realtime:FACTOR``."""
        return "lockstep" if self.realtime is None else f"realtime:{self.realtime:g}"


@dataclasses.dataclass
class StepRecord:
    """What happened at one control step (a row of the profile)."""

    step: int
    action: np.float32
    command: float
    source: Source
    shadow: float | None
    round_trip_ms: float | None
    rejected: int  # commands rejected that were for this step (whenever they came)
    by: str = ""  # the session whose command executed ("" for the fallback)
    executed: float = math.nan  # executed box belt speed v_B at k, m/s


def _python(v):
    """A numpy scalar as int or float (NaN as None), as ``eval.run`` writes metrics."""
    v = np.asarray(v)
    if v.dtype.kind in "iub":
        return int(v)
    f = float(v)
    return None if math.isnan(f) else f


def _f32(x) -> str:
    """Shortest text that reads back as the same float32 (as ``eval.run --log``)."""
    return repr(float(np.float32(x)))


class Plant:
    """The virtual plant: a :class:`Line` behind a :class:`PlantServer`, paced by a clock.

    Args:
        line: the simulated machine (compiled; reused across plants).
        traces: the traces to serve, one after another.
        endpoint: ``opc.tcp://HOST:PORT``.
        security: users and certificates.
        clock: lockstep or realtime, deadlines, the lease, the accel limit.
        log_dir: where each trace's profile and run.json go (None: nowhere).
        live_port: serve the live view on 127.0.0.1 at this port (None: no view;
            0: a free port, then :attr:`live_url` says which).
    """

    def __init__(self, line: Line, traces: list, endpoint: str, security: Security,
                 clock: ClockOptions, log_dir: Path | None = None,
                 live_port: int | None = None):  # fmt: skip
        self.line, self.traces, self.endpoint = line, traces, endpoint
        self.security, self.clock, self.log_dir = security, clock, log_dir
        self.live_port = live_port
        self.live_url: str | None = None
        self.server: PlantServer | None = None
        self.results: list[dict] = []
        self.records: list[StepRecord] = []
        self.current_step = -1
        self.trace_name = ""
        self.started = False  # a first command came (lockstep) or the clock started
        self._counts = dict(policy=0, fallback=0, shadow=0, limited=0, rejected=0)
        # The counts as the finished trace's row has them (None while it runs): a late
        # command after the last step is still counted by the gate, not in the row.
        self.final_counts: dict | None = None
        self._rejected_at: collections.Counter = collections.Counter()

    async def serve(self) -> list[dict]:
        """Serve every trace, then report Complete; the run.json rows of each trace."""
        from packline.deploy import live

        self.line.load(self.traces[0])
        self.line.compile()
        self.server = PlantServer(self.endpoint, self.line.spec(), self.line.limits(),
                                  self.security, on_reject=self._rejected,
                                  lease_steps=self.clock.lease_steps,
                                  on_beat=self._beat, machine=self.line.record())  # fmt: skip
        await self.server.start()
        view = None
        try:
            if self.live_port is not None:
                view = await live.start(self, self.live_port)
                self.live_url = view.url
                _log.info("live view on %s", view.url)
            for i, trace in enumerate(self.traces):
                self.results.append(await self._run(i, trace))
            self.server.gate.idle()
            await self.server.write({"Status/StateCurrent": PACKML_COMPLETE})
            await asyncio.sleep(self.clock.linger_s)
        finally:
            if view is not None:
                await view.stop()
            await self.server.stop()
        return self.results

    def _rejected(self, step: int) -> None:
        """A rejected command for ``step``: counted in the trace and at that step's row."""
        self._counts["rejected"] += 1
        in_trace = 0 <= step < self.line.steps
        self._rejected_at[step if in_trace else max(self.current_step, 0)] += 1

    async def _run(self, index: int, trace) -> dict:
        """Replay one trace over OPC UA; its run.json row (written on SIGTERM too)."""
        if index > 0:
            self.line.load(trace)
        self._counts = dict.fromkeys(self._counts, 0)
        self.final_counts = None
        self._rejected_at = collections.Counter()
        self.records, self.trace_name = [], trace.name
        deadline = self.clock.deadline_s
        await self.server.write({
            "Control/TraceName": trace.name, "Control/RunIndex": index,
            "Control/RunCount": len(self.traces), "Control/StepsTotal": self.line.steps,
            "Control/DeadlineS": -1.0 if deadline is None else float(deadline),
        })  # fmt: skip
        refused0 = dict(self.server.refusals.counts)
        period = None if self.clock.realtime is None else 1.0 / self.clock.realtime
        t0 = time.monotonic()
        try:
            for k in range(self.line.steps):
                idle = not self.started
                tick = None if period is None else t0 + (k + 1) * period
                self.records.append(await self._control_step(k, idle, tick))
                if idle and period is not None and self.clock.wait_for_controller:
                    t0 = time.monotonic() - period  # the clock starts at the first answer
                    tick = t0 + period
                if tick is not None:
                    await asyncio.sleep(max(tick - time.monotonic(), 0.0))
        except asyncio.CancelledError:
            if self.records:  # SIGTERM: the profile and run file of the trace so far
                self.results.append(self._finish(trace, time.monotonic() - t0, refused0, True))
            raise
        row = self._finish(trace, time.monotonic() - t0, refused0, False)
        await self.server.write(self._status(self.records[-1]))
        return row

    def _finish(self, trace, wall: float, refused0: dict, interrupted: bool) -> dict:
        """The trace's row, its records' rejections by step, and its logs."""
        for r in self.records:
            r.rejected = self._rejected_at.get(r.step, 0)
        refused = collections.Counter(self.server.refusals.counts)
        refused.subtract(refused0)
        row = self._row(trace, wall, {k: v for k, v in refused.items() if v})
        self.final_counts = dict(self._counts)
        row["interrupted"] = interrupted
        if self.log_dir is not None:
            self._write_logs(trace.name, row)
        return row

    def _timeout(self, idle: bool, tick: float | None) -> float | None:
        if idle and (tick is None or self.clock.wait_for_controller):
            return self.clock.first_deadline_s
        wait = self.clock.deadline_s
        if tick is not None:
            left = max(tick - time.monotonic(), 0.0)
            wait = left if wait is None else min(wait, left)
        return wait

    async def _control_step(self, k: int, idle: bool, tick: float | None) -> StepRecord:
        """Publish step k, wait for its command, and step the line with the one chosen."""
        self.current_step = k
        last = self.records[-1] if self.records else None
        gate = self.server.gate
        await self.server.publish(k, self.line.view["obs"], self._status(last))
        answer = await gate.wait(self._timeout(idle, tick))
        if not self.started:
            self.started = True
            await self.server.write({"Status/StateCurrent": PACKML_EXECUTE})
        action, speed, source = self._decide(answer)
        self._counts[source.value] += 1
        executed = float(self.line.view["speed"])
        self.line.step(action)
        policy = source is Source.POLICY
        lapsed = self.server.end_step(policy)
        report = answer if answer is not None and answer.shadow else gate.shadow_report
        shadow = report.speed if report is not None else None
        rtt = answer.round_trip_ms if answer is not None and not idle else None  # Idle: no
        by = answer.by if policy else ""
        if lapsed is not None:
            await self.server.write({"Status/ControlOwner": self.server.owner})
        return StepRecord(k, action, speed, source, shadow, rtt, 0, by, executed)

    def _decide(self, answer: Answer | None) -> tuple[np.float32, float, Source]:
        """(action, speed, source) of the step: the policy's command or the fallback's."""
        line = self.line
        if answer is not None and not answer.shadow:
            speed, source = answer.speed, Source.POLICY
            action = line.action_of_speed(speed)
        else:
            source = Source.SHADOW if answer is not None else Source.FALLBACK
            action = np.float32(line.view["fallback"])
            speed = line.speed_of_action(action)
        if self.clock.limit_accel:
            held = limit_accel(speed, float(line.view["last_command"]), line.limits())
            if held != speed:
                self._counts["limited"] += 1
                speed, action = held, line.action_of_speed(held)
        return action, speed, source

    def _status(self, last: StepRecord | None) -> dict:
        """The Status and Admin variables at the current instant, typed as declared."""
        v, p = self.line.view, self.line.params
        per_min = 60.0 / float(p.box_pitch)
        return {
            "Status/StateCurrent": PACKML_EXECUTE if self.started else 4,
            "Status/CurMachSpeed": float(np.float32(float(v["speed"]) * per_min)),
            "Status/MachSpeed": float(np.float32(float(v["in_force"]) * per_min)),
            "Status/BeltSpeed": float(v["speed"]),
            "Status/BeltSpeedCommand": float(v["in_force"]),
            "Status/LastCommand": float(v["last_command"]),
            "Status/LastCommandStep": self.line.k - 1,
            "Status/InCommand": "" if last is None else last.source.value,
            "Status/CommandedBy": "" if last is None else last.by,
            **self._admin(),
        }

    def _beat(self) -> dict:
        """What the heartbeat publishes when it changed: the counters and the control owner.

        The owner is left out of each step's status (its notifications would reach
        every subscriber each step); the server writes it when control changes hands.
        """
        return {**self._admin(), "Status/ControlOwner": self.server.owner}

    def _admin(self) -> dict:
        """The Admin counters now (published each step, and each heartbeat when changed)."""
        s, c = self.line.view["summary"], self._counts
        return {
            "Admin/ProdProcessedCount": s["boxes_out"],
            "Admin/ProdDefectiveCount": s["lost_empty_boxes"] + s["lost_partial_boxes"],
            "Admin/ProductsDetected": s["products_detected"],
            "Admin/ProductsPacked": s["products_packed"],
            "Admin/ProductsLost": s["products_lost"],
            "Admin/ProductsInMachine": s["products_in_machine"],
            "Admin/BoxesOut": s["boxes_out"],
            "Admin/PartialBoxes": s["lost_partial_boxes"],
            "Admin/EmptyBoxes": s["lost_empty_boxes"],
            "Admin/PolicySteps": c["policy"],
            "Admin/FallbackSteps": c["fallback"],
            "Admin/ShadowSteps": c["shadow"],
            "Admin/RejectedCommands": c["rejected"],
            "Admin/RefusedRequests": self.server.refusals.total,
            "Admin/AccelLimitedSteps": c["limited"],
            "Admin/MaxAbsAccel": float(s["max_abs_accel"]),
            "Admin/AccelViolations": s["accel_violations"],
        }

    def _row(self, trace, wall_s: float, refused: dict) -> dict:
        """The run.json row of a finished trace (eval.run's row keys, and the plant's)."""
        o, p, v = self.line.options, self.line.params, self.line.view
        rtts = [r.round_trip_ms for r in self.records if r.round_trip_ms is not None]
        n = len(self.records)
        row = dict(
            name=trace.name, controller="opcua", gamma_s=float(p.gamma_s),
            delta_s=float(p.delta_s), dt_s=o.dt, inflow_window_s=p.cfg.inflow_window_s,
            obs_matching=bool(p.obs_matching), inflow_source=p.cfg.inflow_source,
            history=p.cfg.history, seed=o.seed, warmup_s=o.warmup_s,
            duration_s=trace.duration_s, fallback=o.fallback,
            clock=self.clock.label,
            deadline_s=self.clock.deadline_s, limit_accel=self.clock.limit_accel,
            a_max=float(p.a_max),
        )  # fmt: skip
        if o.obs_imbalance:  # rows without the option stay as they were
            row["obs_imbalance"] = True
        machine = load_machine(o.machine).name
        if machine != DEFAULT_MACHINE:  # the reference's rows stay as they were
            row["machine"] = machine
        row.update({k: _python(x) for k, x in v["summary"].items()})
        row.update(
            ms_per_sim_s=1000.0 * wall_s / max(n * p.cfg.control_s, 1e-9),
            replayed_s=n * p.cfg.control_s,
            policy_steps=self._counts["policy"],
            fallback_steps=self._counts["fallback"],
            shadow_steps=self._counts["shadow"],
            rejected_commands=self._counts["rejected"],
            refused_requests=sum(refused.values()),
            refused_by_reason=refused,
            commanded_by=dict(collections.Counter(r.by for r in self.records if r.by)),
            lease_steps=self.clock.lease_steps,
            lease_lapses=self.server.lease.lapses,
            accel_limited_steps=self._counts["limited"],
            round_trip_ms_median=statistics.median(rtts) if rtts else None,
            round_trip_ms_p99=float(np.percentile(rtts, 99)) if rtts else None,
            conservation_products=[int(x) for x in v["balance"][0]],
            conservation_boxes=[int(x) for x in v["balance"][1]],
        )
        return row

    def _write_logs(self, name: str, row: dict) -> None:
        """``NAME.profile.csv`` and ``NAME.run.json`` in the log folder."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        dk = self.line.params.cfg.control_s
        with open(self.log_dir / f"{name}.profile.csv", "w", newline="") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(_PROFILE_COLUMNS)
            for r in self.records:
                out.writerow([
                    r.step, f"{r.step * dk:g}", _f32(r.action), repr(r.command), r.source.value,
                    "" if r.shadow is None else repr(r.shadow),
                    "" if r.round_trip_ms is None else f"{r.round_trip_ms:.3f}", r.rejected,
                    r.by,
                ])  # fmt: skip
        (self.log_dir / f"{name}.run.json").write_text(json.dumps(row, indent=2))


def run_plant(plant: Plant) -> list[dict]:
    """Serve in a new event loop until done or SIGTERM/SIGINT; the finished traces' rows."""

    async def main():
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        return await plant.serve()

    try:
        return asyncio.run(main())
    except (asyncio.CancelledError, KeyboardInterrupt):
        return plant.results
