"""Replay controllers on traces: the one library every evaluation command calls.

A replay runs a trace in full (``duration_s`` control steps) from a warm line with
one controller (:class:`eval.controller_specs.ControllerSpec`) and gives the paper's
Table I row and a per-second log. ``evaluate`` replays a set of traces with one
compiled runner; ``make_sweeper``/``run_lines`` replay many lines in one program,
one line after another (sweeps). ``eval.run``, ``eval.sweeps``, ``eval.plots``,
``eval.profile_search``, ``eval.bench`` and the brax peer's validation call it.
Library functions take typed arguments and raise ``ValueError`` (bad input) or
``RuntimeError`` (an internal inconsistency); only each command's ``main`` parses
arguments and turns errors into exit codes.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eval import tables
from packline import env, episode
from packline import metrics as mt
from packline import trace_scenario as ts
from packline import traces as tr
from packline.config import EnvConfig, machine_config
from packline.machine import load_machine
from train.policy import check_machine

# The per-second log of a two-lane line; a line of n lanes logs inflow0 .. inflow{n-1}.
LOG_KEYS = ("command", "speed", "inflow0", "inflow1", "lost", "partial", "empty")


def log_keys(n_lanes: int) -> tuple[str, ...]:
    """The per-second log's keys of a line of ``n_lanes`` lanes (``LOG_KEYS`` for two)."""
    inflow = tuple(f"inflow{lane}" for lane in range(n_lanes))
    return ("command", "speed", *inflow, "lost", "partial", "empty")


# Per step too, for the run log (``eval.run --log``): the controller's raw action, the
# command executing in [k, k + 1), the executed speed at k, the detections per tick.
STEP_KEYS = ("action", "executing", "speed_at_k", "detections")


@dataclasses.dataclass(frozen=True)
class ReplayOptions:
    """How traces are replayed (``eval.run``'s options).

    Attributes:
        dt: simulation tick [s].
        seed: PRNG seed (jitter, warm-up).
        warmup_s: steady warm-up before t = 0 [s] (whole control steps).
        repeats: timed runs per trace after the compiling one (0: run once, no time).
        batch: every trace in one compiled call, one line after another (untimed:
            ``repeats`` must be 0). The same metrics and logs, bit for bit.
        gamma_s: control delay [s], or None for the controller's.
        delta_s: planned delay [s], or None for the controller's.
        obs_matching: False forces the plain observation; None keeps the controller's.
        progress: show a progress bar on stderr.
        machine: the machine file (a shipped name or a path) the traces replay on.
    """

    dt: float = 0.05
    seed: int = 0
    warmup_s: float = EnvConfig.warmup_s
    repeats: int = 0
    gamma_s: float | None = None
    delta_s: float | None = None
    obs_matching: bool | None = None
    progress: bool = False
    batch: bool = False
    machine: str = "reference"

    def __post_init__(self):
        if self.batch and self.repeats > 0:
            raise ValueError("a batch of traces is untimed: give repeats=0 with batch")


DEFAULT_OPTIONS = ReplayOptions()


@dataclasses.dataclass
class RunResult:
    """Metrics (Python numbers) and the per-second log (numpy arrays)."""

    metrics: dict
    log: dict


@dataclasses.dataclass
class Evaluation:
    """What :func:`evaluate` gives: a Table I row and a log per trace, and their summary."""

    rows: list[dict]
    summary: dict
    logs: list[dict]


def load_traces(
    paths: Sequence[str | Path] | None, suite: str = "validation", machine: str = "reference"
) -> list:
    """Traces from files, or a machine's packaged suite (the validation set by default).

    A row's lane must be one of the machine's lanes.

    Raises:
        packline.traces.TraceError: an unreadable or malformed file (a ValueError).
        ValueError: an unknown suite.
        packline.machine.MachineError: a bad machine file.
    """
    m = load_machine(machine)
    if paths:
        return [tr.load_trace(p, m.n_lanes) for p in paths]
    return tr.load_suite(suite, m.name, m.n_lanes)


def head(trace: tr.Trace, seconds: float) -> tr.Trace:
    """The detections of the first ``seconds`` of ``trace`` (same name and path).

    Raises:
        ValueError: a non-positive ``seconds``, or no detection before it.
    """
    if not seconds > 0:
        raise ValueError(f"the replayed span must be positive, got {seconds:g} s")
    keep = trace.times_s < seconds
    if not keep.any():
        raise ValueError(f"{trace.path}: no detection in the first {seconds:g} s")
    return tr.Trace(trace.name, trace.path, trace.times_s[keep], trace.lanes[keep])


def controller_overrides(spec, opts: ReplayOptions) -> dict:
    """The env options ``spec`` runs with, after the options' delays and matching.

    A planned delay of None (neither the options' nor the controller's) is the
    machine's own (``delta_s`` of its file).

    Raises:
        ValueError: a policy trained on a machine of another layout than the options'.
    """
    if spec.machine is not None:
        check_machine(spec.machine, opts.machine, spec.name)
    over = dict(spec.env_overrides)
    over["machine"] = opts.machine
    default_delta = over.get("delta_s", spec.delta_s)
    delta = opts.delta_s if opts.delta_s is not None else default_delta
    if delta is not None:
        over["delta_s"] = delta
    if opts.gamma_s is not None:
        over["gamma_s"] = opts.gamma_s
    if opts.obs_matching is False:
        over["obs_matching"] = False
    return over


def replay_setup(traces, overrides: dict, dt: float, warmup_s: float):
    """What replaying ``traces`` with one compiled runner needs.

    Returns:
        (cfg, overrides, capacity): the static config (the machine's of
        ``overrides["machine"]``, the reference without one; tick, warm-up, and the
        history of ``overrides``), the remaining machine overrides (the machine
        still among them), and the trace capacity that fits the busiest lane of
        any trace.
    """
    over = dict(overrides)
    m = load_machine(over.get("machine"))
    history = int(over.pop("history", m.history))
    cfg = machine_config(m, EnvConfig(dt=dt, history=history, warmup_s=warmup_s))
    lanes = range(cfg.n_lanes)
    longest = max(max(int((t.lanes == ln).sum()) for ln in lanes) for t in traces)
    return cfg, over, ts.trace_capacity(longest)


def trace_params(trace, cfg: EnvConfig, capacity: int, **overrides):
    """Env params replaying ``trace`` (a :class:`packline.traces.Trace`).

    Raises:
        packline.trace_scenario.TraceTickError: two products of a lane in one tick.
    """
    scen, cfg = ts.trace_scenario(trace.times_s, trace.lanes, cfg, trace.path, capacity)
    return env.make_params(cfg, scen, **overrides)


def final_summary(params, act, n_steps, key):
    """Reset, ``n_steps`` control steps (dynamic), the Table I counters' summary."""
    return mt.summary(episode.final_state(env, params, act, n_steps, key).counters)


def _log_row(s: episode.Step, params) -> dict:
    """One step's entries of the per-second log."""
    c = s.after.counters
    inflow = {
        f"inflow{lane}": s.after.buckets[-1, lane].astype(jnp.float32)
        for lane in range(params.cfg.n_lanes)
    }
    return dict(
        **inflow,
        action=s.action,
        executing=s.info["executing_speed"],
        speed_at_k=s.before.v,
        detections=s.info["detections"],
        command=env.speed_of_action(jnp.clip(s.action, -1, 1), params),
        speed=s.after.v,
        lost=mt.lost(c)[0].astype(jnp.float32),
        partial=c.boxes_out[2, 0].astype(jnp.float32),
        empty=c.boxes_out[1, 0].astype(jnp.float32),
    )


def logged_episode(params, act, n_steps, key, log_len: int):
    """Reset, then ``n_steps`` control steps (dynamic); the summary and the logs.

    Returns:
        (summary, logs): Table I counters, and per step float32 [log_len] for each
        of ``log_keys(n_lanes)`` and ``STEP_KEYS`` (``detections`` int32 [log_len,
        ticks, n_lanes]),
        plus ``warmup``: the warm-up's steps as ``env.reset_logged`` logs them.
    """
    state, warm = env.reset_logged(key, params)
    tps = params.cfg.ticks_per_step
    keys = log_keys(params.cfg.n_lanes) + STEP_KEYS[:-1]
    logs = {k: jnp.zeros((log_len,), jnp.float32) for k in keys}
    logs["detections"] = jnp.zeros((log_len, tps, params.cfg.n_lanes), jnp.int32)

    def fold(logs, s: episode.Step):
        row = _log_row(s, params)
        return {n: logs[n].at[s.k].set(row[n]) for n in logs}

    state, logs = episode.fold_steps(env.step, state, params, act, n_steps, fold, logs)
    logs["warmup"] = warm
    return mt.summary(state.counters), logs


def _episode_fn(act_factory, log_len: int, takes_inputs: bool):
    """``run(params, n_steps, key, inputs) -> (summary, logs)`` of one line, unjitted."""

    def run(params, n_steps, key, inputs=None):
        act = act_factory(params, inputs) if takes_inputs else act_factory(params)
        return logged_episode(params, act, n_steps, key, log_len)

    return run


def make_runner(act_factory, log_len: int, takes_inputs: bool = False):
    """A jitted ``run(params, n_steps, key[, inputs]) -> (summary, logs)`` for one controller.

    With ``takes_inputs`` the controller is ``act_factory(params, inputs)``: inputs
    (e.g. a profile's actions, float32 [log_len]) are an argument, so one compiled
    runner serves every trace.
    """
    return jax.jit(_episode_fn(act_factory, log_len, takes_inputs))


def make_batch_runner(act_factory, log_len: int, takes_inputs: bool = False):
    """:func:`make_runner` over a leading line axis of every argument: one program for a
    whole suite, its lines one at a time (``packline.episode.over_lines``), so each
    line runs :func:`make_runner`'s program and gives its bits, a policy's included."""
    return jax.jit(episode.over_lines(_episode_fn(act_factory, log_len, takes_inputs), True))


def run_trace(runner, params, trace, seed: int, repeats: int, inputs=None) -> RunResult:
    """Run one trace ``repeats`` times after a first run that compiles; metrics and the
    median time (``repeats`` 0: the first run alone, and no time: ``ms_per_sim_s`` None)."""
    n = ts.replay_steps(trace.times_s, params.cfg)
    key = jax.random.PRNGKey(seed)
    times = []
    extra = () if inputs is None else (inputs,)
    for _ in range(max(repeats, 0) + 1):
        t0 = time.perf_counter()
        summary, logs = runner(params, n, key, *extra)
        jax.block_until_ready(summary)
        times.append(time.perf_counter() - t0)
    ms = 1000.0 * statistics.median(times[1:]) / n if repeats > 0 else None
    return _result(summary, jax.device_get(logs), n, params, ms)


def _result(summary: dict, logs: dict, n: int, params, ms_per_sim_s) -> RunResult:
    """One line's metrics (Python numbers) and its log cut to its ``n`` steps."""
    metrics = {k: to_python(v) for k, v in summary.items()}
    metrics["ms_per_sim_s"] = ms_per_sim_s
    metrics["replayed_s"] = n * params.cfg.control_s
    warm = {k: np.asarray(v) for k, v in logs.pop("warmup").items()}
    log = {k: np.asarray(v)[:n] for k, v in logs.items()}
    log["warmup"] = warm
    return RunResult(metrics, log)


def run_batch(runner, params: list, traces: Sequence, seed: int, inputs=None) -> list[RunResult]:
    """Every trace in one call of a :func:`make_batch_runner` runner, untimed.

    Args:
        runner: the batch runner.
        params: one :class:`EnvParams` per trace (the same static config).
        traces: the traces, in the same order.
        seed: PRNG seed, the same key for every line (as :func:`run_trace`'s).
        inputs: per trace, the controller's inputs (``takes_inputs`` runners), or None.

    Returns:
        One :class:`RunResult` per trace (``ms_per_sim_s`` None).
    """
    ns = [ts.replay_steps(t.times_s, p.cfg) for t, p in zip(traces, params)]
    keys = jnp.stack([jax.random.PRNGKey(seed)] * len(traces))
    extra = () if inputs is None else (stack(list(inputs)),)
    summary, logs = jax.device_get(runner(stack(params), jnp.array(ns, jnp.int32), keys, *extra))
    out = []
    for i, (n, p) in enumerate(zip(ns, params)):
        one = jax.tree_util.tree_map(lambda v, i=i: v[i], (summary, logs))
        out.append(_result(*one, n, p, None))
    return out


def to_python(v):
    """A scalar array as int (integer or bool dtype) or float; NaN as None."""
    v = np.asarray(v)
    if v.dtype.kind in "iub":
        return int(v)
    f = float(v)
    return None if f != f else f


def make_sweeper(act_factory):
    """A jitted ``run(params, n_steps, keys)`` of :func:`final_summary` over a leading line
    axis of all three, one line at a time (``packline.episode.over_lines``: each line
    in the one-line program, the faster layout on a CPU, and a policy's bits alone)."""

    def one(params, n_steps, key):
        return final_summary(params, act_factory(params), n_steps, key)

    return jax.jit(episode.over_lines(one, True))


def stack(items: list):
    """Pytrees stacked leaf by leaf along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def run_lines(sweeper, lines: list[tuple], chunk: int, seed: int, progress: bool) -> list[dict]:
    """Run (params, n_steps) lines ``chunk`` at a time; per-line metrics (Python numbers).

    The last chunk is padded with copies of its last line, so every call has the
    same shapes and the sweep compiles once.
    """
    out = []
    key = jax.random.PRNGKey(seed)
    starts = range(0, len(lines), chunk)
    for s in tqdm(starts, desc="sweep", unit="chunk", disable=not progress, file=sys.stderr):
        part = lines[s : s + chunk]
        padded = part + [part[-1]] * (chunk - len(part))
        params = stack([p for p, _ in padded])
        n = jnp.array([n for _, n in padded], jnp.int32)
        summary = jax.device_get(sweeper(params, n, jnp.stack([key] * chunk)))
        for i in range(len(part)):
            out.append({k: to_python(v[i]) for k, v in summary.items()})
    return out


def check_replayed(name: str, detected: int, expected: int) -> None:
    """Raises RuntimeError unless the replay detected every product of the trace."""
    if detected != expected:
        raise RuntimeError(f"internal error: {name} replayed {detected} of {expected} products")


def trace_row(trace, params, controller: str, opts: ReplayOptions, **metrics) -> dict:
    """A Table I row of one replayed trace: its settings, ``metrics``, the constraint checks.

    Raises:
        RuntimeError: the replay did not detect every product of the trace.
    """
    row = dict(
        name=trace.name,
        controller=controller,
        gamma_s=float(params.gamma_s),
        delta_s=float(params.delta_s),
        dt_s=opts.dt,
        inflow_window_s=params.cfg.inflow_window_s,
        obs_matching=bool(params.obs_matching),
        seed=opts.seed,
        warmup_s=opts.warmup_s,
        duration_s=trace.duration_s,
        **metrics,
    )
    if opts.machine != "reference":  # the reference's rows stay as they were
        row["machine"] = load_machine(opts.machine).name
        if "/data/machines/" in Path(trace.path).as_posix():
            row["trace_kind"] = "generator"  # a shipped machine's set: the generator's kind
    row.update(tables.constraint_checks(row, float(params.a_max)))
    check_replayed(trace.name, row["products_detected"], len(trace))
    return row


def table_title(rows: list[dict]) -> str:
    """The table's first line: controller, delays, tick and observation matching."""
    r = rows[0]
    title = (
        f"{r['controller']}  gamma={r['gamma_s']:g} s  delta={r['delta_s']:g} s"
        f"  dt={r['dt_s']:g} s  obs_matching={r['obs_matching']}"
    )
    if "machine" in r:
        title += f"  machine={r['machine']}"
        if r.get("trace_kind") == "generator":
            title += " (traces of the generator's kind)"
    return title


InputsFn = Callable[[object, object], dict]  # (trace, params) -> {"inputs": ..., row extras}


def evaluate(spec, traces: Sequence, opts: ReplayOptions = DEFAULT_OPTIONS) -> Evaluation:
    """Replay every trace with one controller, one compiled runner for all.

    Args:
        spec: a :class:`eval.controller_specs.ControllerSpec`; one whose ``inputs`` is
            set (the searched bound) computes each trace's inputs first.
        traces: :class:`packline.traces.Trace` objects.
        opts: replay options.

    Returns:
        The Table I rows, their summary and the per-second logs.

    Raises:
        ValueError: a trace the tick cannot represent, or a profile shorter than a trace.
        RuntimeError: a replay that lost track of a product (an internal error).
    """
    if not traces:
        raise ValueError("no trace to replay")
    cfg, over, capacity = replay_setup(
        traces, controller_overrides(spec, opts), opts.dt, opts.warmup_s
    )
    log_len = max(ts.replay_steps(t.times_s, cfg) for t in traces)
    if spec.steps is not None and spec.steps < log_len:
        raise ValueError(
            f"{spec.name} holds {spec.steps} control steps from t = 0; the longest trace "
            f"needs {log_len}"
        )
    inputs_fn = spec.inputs(traces, log_len, opts) if spec.inputs is not None else None
    takes = inputs_fn is not None
    make = make_batch_runner if opts.batch else make_runner
    runner = make(spec.make, log_len, takes_inputs=takes)
    bar = tqdm(traces, desc=spec.name, disable=not opts.progress, file=sys.stderr)
    lines, results = [], []  # (params, row extras, inputs) and the result, per trace
    for trace in bar:
        bar.set_postfix_str(trace.name)
        params = trace_params(trace, cfg, capacity, **over)
        extra = inputs_fn(trace, params) if takes else {}
        lines.append((params, extra, extra.pop("inputs", None)))
        if not opts.batch:  # each trace alone (timed with repeats: one line's time)
            results.append(run_trace(runner, params, trace, opts.seed, opts.repeats, lines[-1][2]))
    if opts.batch:  # the whole suite in one compiled call
        inputs = [i for _, _, i in lines] if takes else None
        results = run_batch(runner, [p for p, _, _ in lines], traces, opts.seed, inputs)
    rows = [
        trace_row(trace, p, spec.name, opts, **res.metrics, **extra)
        for trace, (p, extra, _), res in zip(traces, lines, results)
    ]
    return Evaluation(rows, tables.summarise(rows), [res.log for res in results])
