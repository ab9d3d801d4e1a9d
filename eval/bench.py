"""Throughput benchmark: ours and the peers, side by side, from one run.

Usage:
    python -m eval.bench [--json OUT] [--quick] [--no-peers]    # the table of every figure
    python -m eval.bench --lines 1024 [--steps 30] [--repeats 3] [--devices N] [--one-at-a-time]
    python -m eval.bench --trainer [--repeats 5]
    python -m eval.bench --paired 9    # our updates and brax's, timed in turns

The table: simulated seconds per wall second of 1, 64, 1024 and 4096 vmapped lines
(every step one control second, 20 ticks at the default dt, observation computed;
lines split over the host's XLA devices, one per core by default), and of 1024 and
4096 lines run one at a time on each device (``packline.episode.over_lines``); the paper's
computation time (wall ms per simulated second of one line replaying a validation
trace) for the baseline and the shipped policy; the SimPy reference model's on the
same run (:mod:`eval.peers.simpy_line`); env steps per second of our PPO update, of brax's
``ppo.train`` on the brax adapter (:mod:`eval.peers.brax_ppo`) and of Stable-Baselines3
PPO on the Gymnasium adapter (:mod:`eval.peers.sb3_ppo`); and the ratios ours / theirs.
Compilation is timed apart; each figure is the median of the repeats.
``--lines`` or ``--trainer`` times one figure alone, as before.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "jax" not in sys.modules:
    # XLA reads the count when JAX starts, before argparse: `--devices N` or `--devices=N`.
    _a = sys.argv[1:]
    _n = next((a.split("=", 1)[1] for a in _a if a.startswith("--devices=")), None)
    _n = _a[_a.index("--devices") + 1] if "--devices" in _a[:-1] else _n
    from packline import xla_options as _xla_options

    _n = int(_n) if _n and _n.isdigit() and int(_n) > 0 else None  # else: main refuses it
    _xla_options.add_host_devices(_n or os.cpu_count() or 1)

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from eval import controller_specs as ec
from eval import replay
from eval.bench_distributed import two_process_env_steps_per_s
from eval.cli import add_machine_arg
from eval.profile_log import write_run_logs
from packline import env, episode
from packline import traces as tr
from packline.machine import load_machine
from train import ppo, rollout
from train.config import PPOConfig


def _roll(params, steps: int, mesh: Mesh | None = None):
    """Jitted ``roll(state [N], actions [N, steps]) -> (state, checksum [N])``: ``steps``
    control steps of every line (``packline.episode``'s loop), the observation and reward
    folded into a checksum so that neither is optimised away.

    With ``mesh``, each device runs its block of lines one line at a time
    (``episode.over_lines(one_at_a_time=True)`` under ``jax.shard_map``); without, the
    lines are vmapped (split over the devices by their input sharding).
    """

    def one(state, actions):
        def act(s, p):
            return actions[s.step % steps]

        def fold(total, s):
            return total + jnp.sum(s.obs) + s.reward

        return episode.fold_steps(env.step, state, params, act, steps, fold, jnp.float32(0))

    if mesh is None:
        return jax.jit(episode.over_lines(one))
    lines = P(mesh.axis_names[0])
    each = episode.over_lines(one, one_at_a_time=True)
    program = jax.shard_map(  # the devices' blocks branch apart (each line's own skips)
        each, mesh=mesh, in_specs=(lines, lines), out_specs=lines, check_vma=False
    )
    return jax.jit(program)


def _median_wall(step, carry, repeats: int) -> tuple[float, float]:
    """Median wall seconds of `carry = step(carry)` over `repeats` calls, and the first
    (compiling) call's seconds less that median."""
    t0 = time.perf_counter()
    carry = jax.block_until_ready(step(carry))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(step(carry))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return median, max(first - median, 0.0)


def bench_inputs(lines: int, steps: int, dt: float = 0.05, machine: str = "reference"):
    """What :func:`benchmark` runs: the params, the lines' reset keys (uint32 [lines, 2],
    split from ``PRNGKey(0)``) and their actions (float32 [lines, steps], uniform in
    [-0.2, 0.1] from ``PRNGKey(1)``), on the default device."""
    params = env.make_params(dt=dt, machine=machine)
    keys = jax.random.split(jax.random.PRNGKey(0), lines)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (lines, steps), minval=-0.2, maxval=0.1)
    return params, keys, actions


def benchmark(
    lines: int,
    steps: int,
    repeats: int,
    dt: float = 0.05,
    one_at_a_time: bool = False,
    machine: str = "reference",
) -> dict:
    """Median simulated seconds per wall second (and line-ticks per second).

    The lines (of ``machine``) are split over as many host devices as divide them
    (one for one line); each device steps its block vmapped, or with
    ``one_at_a_time`` line after line (see :func:`_roll`).
    """
    params, keys, actions = bench_inputs(lines, steps, dt, machine)
    devices = jax.devices()
    use = max(k for k in range(1, len(devices) + 1) if lines % k == 0)
    mesh = Mesh(devices[:use], ("lines",))
    keys = jax.device_put(keys, NamedSharding(mesh, P("lines")))
    state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    actions = jax.device_put(actions, NamedSharding(mesh, P("lines", None)))
    roll = _roll(params, steps, mesh if one_at_a_time else None)
    wall, compile_s = _median_wall(lambda s: roll(s, actions)[0], state, repeats)
    sim_s = lines * steps * params.cfg.control_s
    return dict(
        lines=lines,
        devices=use,
        one_at_a_time=one_at_a_time,
        dt=dt,
        wall_s=wall,
        compile_s=compile_s,
        sim_s_per_wall_s=sim_s / wall,
        line_ticks_per_s=sim_s / params.cfg.dt / wall,
    )


def _trainer_parts(config: PPOConfig, bare: bool = True):
    """The default trainer's state, a timed ``update(state) -> state`` (the one
    ``python -m train.ppo`` runs, ``ppo.compiled_update``), a timed ``env_roll(env_state)
    -> env_state`` of the same lines as the rollout steps them (``rollout.step_lines`` in
    ``config.env_one_at_a_time``'s layout, the trainer's inputs computed; see
    :func:`trainer_benchmark`) and a timed ``bare_roll(env_state) -> env_state``: the same
    lines and steps as :func:`benchmark` runs them one at a time (no trainer input; None
    without ``bare``). All compile the env's params in as constants."""
    params = env.make_params(**config.env_kwargs)
    shards = ppo.line_shards(config)
    state = ppo.shard_state(jax.jit(lambda: ppo.init_train_state(config, env, params))(), config)
    update = ppo.compiled_update(params, env=env, config=config, shards=shards)
    actions = jax.random.uniform(
        jax.random.PRNGKey(1), (config.rollout_len, config.num_envs), minval=-0.2, maxval=0.1
    )

    def steps(env_state, acts):
        def body(s, a):
            out = rollout.step_lines(s, a, env=env, env_params=params, config=config)
            return out[0], jnp.sum(out[1])

        s, checks = jax.lax.scan(body, env_state, acts)
        return s, checks[None]  # [1, rollout_len] per device: nothing optimised away

    spec = P(rollout.LINE_AXIS)
    roll = jax.jit(
        rollout.per_device_program(steps, shards, (spec, P(None, rollout.LINE_AXIS)), spec)
    )
    mesh = Mesh(jax.devices()[:shards], (rollout.LINE_AXIS,))
    each = _roll(params, config.rollout_len, mesh) if bare else None
    line_actions = actions.T  # [N, rollout_len], as benchmark's
    return (
        state,
        lambda s: jax.block_until_ready(update(s)[0]),
        lambda es: jax.block_until_ready(roll(es, actions)[0]),
        each and (lambda es: jax.block_until_ready(each(es, line_actions)[0])),
    )


def trainer_benchmark(repeats: int, config=None, parts=None, bare: bool = True) -> dict:
    """Median wall time of one PPO update (`train.ppo.update_step`), compilation excluded.

    ``env_s`` times the env alone on the same lines: ``rollout_len`` control steps of
    fixed actions, the trainer's inputs (observation and privileged critic features)
    computed, one program per device as the update's rollout runs it (vmapped, or one
    at a time with ``config.env_one_at_a_time``); no policy, no resets. ``bare_env_s``
    times the same lines and steps as :func:`benchmark` runs them one at a time (the
    observation alone), the figure the rollout's env is held to.

    Args:
        repeats: timed updates after the compiling one.
        config: `PPOConfig` (default: the trainer's defaults).
        parts: :func:`_trainer_parts` of ``config``, already built (the bench shares
            one compiled update between this stage and the paired one).
        bare: time the bare roll too (else ``bare_env_s`` is None).
    """
    config = config or PPOConfig()
    state, update, env_roll, bare_roll = parts or _trainer_parts(config, bare)
    wall, compile_s = _median_wall(update, state, repeats)
    env_s = _median_wall(env_roll, state.rollout.env_state, repeats)[0]
    bare_s = bare_roll and _median_wall(bare_roll, state.rollout.env_state, repeats)[0]
    return dict(
        devices=ppo.line_shards(config),
        update_s=wall,
        env_s=env_s,
        bare_env_s=bare_s,
        beyond_env_s=wall - env_s,
        compile_s=compile_s,
        env_steps_per_s=config.batch_size / wall,
        training_s=config.num_updates * wall,
        total_env_steps=config.num_updates * config.batch_size,
    )


def paired_trainer_benchmark(
    updates: int, config=None, progress: bool = False, parts=None, one_at_a_time: bool = False
) -> dict:
    """Our PPO update and brax's, interleaved in one process (issue 26, item 1).

    brax's ``ppo.train`` runs ``updates`` training steps of the same config on the same
    line, as as many epochs (one update each) where ``updates`` is at most 10 or has a
    divisor from 2 to 10 (else brax rounds its epochs up to several updates, and each
    epoch's time is divided by its updates). After each of its epochs, outside its
    timing, one of our updates, one env-alone roll (:func:`trainer_benchmark`'s
    ``env_s``) and one bare one-at-a-time roll (its ``bare_env_s``) are timed. So
    they are measured in turns, minute by minute, and a machine whose speed drifts
    slows them alike. brax's first (compiling) epoch and the turn after it are left
    out; ours compiles before brax starts.

    Args:
        updates: brax's training steps (at least 3).
        config: `PPOConfig` (default: the trainer's defaults).
        progress: brax's tqdm bar.
        parts: as for :func:`trainer_benchmark`.
        one_at_a_time: brax's lines one after another (``MapWrapper``, our rollout's
            layout of the env) in place of its ``VmapWrapper`` (as a user runs it).

    Returns:
        dict: ``ours_update_s``, ``brax_update_s``, ``env_s``, ``bare_env_s`` (lists, one
        per turn), their medians ``ours_s``, ``brax_s``, ``env_median_s``,
        ``bare_env_median_s``, the env steps per second of each
        (``ours_env_steps_per_s``, ``brax_env_steps_per_s``) and ``one_at_a_time``.
    """
    from eval.peers import brax_ppo as brax_peer

    if updates < 3:
        raise ValueError(f"paired trainer timing needs at least 3 updates, got {updates}")
    config = config or PPOConfig()
    state, update, env_roll, bare_roll = parts or _trainer_parts(config)
    env_state = state.rollout.env_state
    carry = {"train": update(state), "env": env_roll(env_state), "bare": bare_roll(env_state)}
    timed = (("ours_update_s", "train", update), ("env_s", "env", env_roll))
    timed += (("bare_env_s", "bare", bare_roll),)
    turns: dict = {name: [] for name, _, _ in timed}

    def after_epoch(_row):
        for name, key, fn in timed:
            t0 = time.perf_counter()
            carry[key] = fn(carry[key])
            turns[name].append(time.perf_counter() - t0)

    res = brax_peer.train_brax(
        updates * config.batch_size,
        config.seed,
        progress,
        after_epoch,
        one_at_a_time=one_at_a_time,
        **_overrides(config),
    )
    rows = res["epochs"]  # cumulative steps and training time at each epoch's end
    out = dict(
        brax_update_s=[  # an epoch's time per update (brax may round an epoch up to more)
            (b["walltime_s"] - a["walltime_s"])
            * config.batch_size
            / (b["env_steps"] - a["env_steps"])
            for a, b in zip(rows[:-1], rows[1:])
        ],
        **{name: turns[name][1:] for name in turns},
    )
    out.update(
        ours_s=statistics.median(out["ours_update_s"]),
        brax_s=statistics.median(out["brax_update_s"]),
        env_median_s=statistics.median(out["env_s"]),
        bare_env_median_s=statistics.median(out["bare_env_s"]),
        one_at_a_time=one_at_a_time,
    )
    out["ours_env_steps_per_s"] = config.batch_size / out["ours_s"]
    out["brax_env_steps_per_s"] = config.batch_size / out["brax_s"]
    return out


def _overrides(config: PPOConfig) -> dict:
    """``config``'s fields that differ from the defaults (brax's peer rebuilds its config)."""
    default, skip = PPOConfig(), ("seed", "total_env_steps")
    names = [f.name for f in dataclasses.fields(config) if f.name not in skip]
    return {n: getattr(config, n) for n in names if getattr(config, n) != getattr(default, n)}


def computation_time(
    controller: str, trace_path: str, repeats: int, log_dir=None, machine: str = "reference"
) -> dict:
    """The paper's computation time: wall ms per simulated second of one line (of
    ``machine``) replaying ``trace_path`` with ``controller`` (as ``eval.run`` times it),
    and the first run's compile seconds; with ``log_dir`` the run log is written there
    (for SimPy)."""
    opts = replay.ReplayOptions(repeats=repeats, machine=machine)
    t0 = time.perf_counter()
    trace = tr.load_trace(trace_path, load_machine(machine).n_lanes)
    ev = replay.evaluate(ec.parse(controller, machine), [trace], opts)
    total = time.perf_counter() - t0
    row = ev.rows[0]
    if log_dir is not None:
        write_run_logs(Path(log_dir), ev.rows, ev.logs, opts.dt, opts.warmup_s)
    run_s = row["ms_per_sim_s"] * row["replayed_s"] / 1000.0
    return dict(ms_per_sim_s=row["ms_per_sim_s"], compile_s=max(total - (repeats + 1) * run_s, 0))


LINE_COUNTS = ("1", "64", "1024", "4096")
# Line counts also timed one line at a time on each device (episode.over_lines).
ONE_AT_A_TIME_COUNTS = ("1024", "4096")
# brax's training steps in the paired timing (one epoch each; the first compiles).
PAIRED_UPDATES = 10
# The tick limit on 2 cores, recounted with the stage gates (results/tick_limit.md, "The limit
# recounted with the stage gates", 2026-12-24; results/tick_limit_count.py): 174-210 k.
TICK_LIMIT_SIM_S_PER_S = 204_000.0
# (name, what it is, ">=" or "<=", target); issues 25, 26 and 38's targets.
TARGETS = (
    ("sim_s_per_wall_s_1024", "simulated s per wall s at >= 1024 lines", ">=", 60_000.0),
    ("tick_limit_fraction_1024", "1024 lines one at a time / the tick limit", ">=", 0.9),
    ("ms_per_sim_s_baseline", "ms per simulated s, one line, baseline", "<=", 0.25),
    ("ms_per_sim_s_rl", "ms per simulated s, one line, rl", "<=", 0.25),
    ("simpy_over_ours_baseline", "SimPy's time / ours, one line, baseline", ">=", 2.0),
    ("simpy_over_ours_rl", "SimPy's time / ours, one line, rl", ">=", 2.0),
    ("train_ours_over_brax", "env steps per s, our PPO / brax's (VmapWrapper)", ">=", 1.5),
    ("train_ours_over_brax_each", "the same, brax on the one-at-a-time env", ">=", 1.05),
    ("rollout_env_over_bare_env", "rollout's env s / the one-at-a-time env's", "<=", 1.5),
    ("default_training_min", "default train.ppo, min (updates x update + compile)", "<=", 3.0),
    ("beyond_env_ours_over_brax", "update s beyond the env, ours / brax's", "<=", 1.0),
    ("deploy_numpy_action_us", "numpy policy runtime, median us per action", "<=", 50.0),
    ("deploy_round_trip_median_ms", "OPC UA lockstep round trip, median ms", "<=", 5.0),
    ("deploy_round_trip_p99_ms", "OPC UA lockstep round trip, p99 ms", "<=", 20.0),
)


def _peer(name: str, fn):
    """Run a peer's measurement; a missing optional package is named, not a crash."""
    try:
        return fn()
    except ImportError as err:
        extra = name if name in ("export", "deploy") else "peers"
        print(f"warning: {name} skipped: {err} (pip install -e '.[{extra}]')", file=sys.stderr)
        return None


def measure(quick: bool, peers: bool, repeats: int, progress: bool = True, config=None) -> dict:
    """Every figure of the table, in one run (see the module docstring); the trainer's
    figures are ``config``'s (default: ``PPOConfig()``)."""
    steps = 5 if quick else 30
    trace = str(tr.suite_trace_paths("validation")[0])
    stages = [f"lines {n}" for n in LINE_COUNTS]
    stages += [f"lines {n} one at a time" for n in ONE_AT_A_TIME_COUNTS]
    stages += ["computation time", "trainer", "deploy"]
    stages += [] if quick else ["two processes"]
    stages += ["simpy", "brax", "sb3"] if peers else []
    bar = tqdm(stages, desc="bench", file=sys.stderr, disable=not progress)
    out: dict = {"sim_seconds_per_wall_second": {}, "ms_per_sim_s": {}, "compile_s": {}}
    out["sim_seconds_per_wall_second_one_at_a_time"] = {}
    it = iter(bar)
    runs = [(n, False) for n in LINE_COUNTS] + [(n, True) for n in ONE_AT_A_TIME_COUNTS]
    for n, each in runs:
        next(it)
        r = benchmark(int(n) if not quick else min(int(n), 64), steps, repeats, one_at_a_time=each)
        key = "sim_seconds_per_wall_second" + ("_one_at_a_time" if each else "")
        out[key][n] = r["sim_s_per_wall_s"]
        out["compile_s"][f"lines {n}" + (" one at a time" if each else "")] = r["compile_s"]
    next(it)
    with tempfile.TemporaryDirectory() as tmp:
        for c in ("baseline", "rl"):
            r = computation_time(c, trace, repeats, tmp if c == "baseline" else None)
            out["ms_per_sim_s"][c] = r["ms_per_sim_s"]
            out["compile_s"][f"computation time {c}"] = r["compile_s"]
        next(it)
        parts = _trainer_parts(config or PPOConfig())  # one update for both trainer stages
        r = trainer_benchmark(1 if quick else repeats, parts=parts)
        out["train_env_steps_per_s"] = r["env_steps_per_s"]
        out["train_update_s"], out["train_env_s"] = r["update_s"], r["env_s"]
        out["train_bare_env_s"] = r["bare_env_s"]
        out["train_beyond_env_s"] = r["beyond_env_s"]
        out["compile_s"]["trainer"] = r["compile_s"]
        next(it)
        out["deploy"] = deploy_figures(200 if quick else 2000, 5 if quick else 60)
        if not quick:  # about 8 min on 2 cores, most of it compiling the update twice
            next(it)
            out["two_processes"] = two_process_env_steps_per_s(repeats)
        if peers:
            out.update(_peers(it, tmp, trace, quick, repeats, parts))
    bar.close()
    out["fraction_of_tick_limit"] = _best_batched(out) / TICK_LIMIT_SIM_S_PER_S
    out["ratios"] = ratios(out)
    out["targets"] = targets(out)
    out["quick"] = quick
    return out


def deploy_figures(n_calls: int, round_trip_steps: int) -> dict:
    """The deployed policy's action time per backend (``eval.deploy_bench``) and the OPC UA
    lockstep round trip over loopback (``packline.deploy.local.round_trip_ms``); each needs
    an optional extra (``export``, ``deploy``) and is named, not a crash, when it is missing."""

    def actions():
        from eval.deploy_bench import action_times_us  # onnxruntime: the export extra

        return action_times_us(n_calls=n_calls)

    def trip():
        from packline.deploy.local import round_trip_ms  # asyncua: the deploy extra

        return round_trip_ms(round_trip_steps)

    return {"action_us": _peer("export", actions), "round_trip_ms": _peer("deploy", trip)}


def _peers(it, tmp: str, trace: str, quick: bool, repeats: int, parts) -> dict:
    name = Path(trace).stem
    det, prof = f"{tmp}/{name}.detections.csv", f"{tmp}/{name}.profile.csv"
    out = {}
    next(it)
    from eval.peers import simpy_line

    out["simpy_ms_per_sim_s"] = _peer("simpy", lambda: simpy_line.ms_per_sim_s(det, prof, repeats))
    next(it)

    def brax_paired(each: bool):
        n = 3 if quick else PAIRED_UPDATES
        return paired_trainer_benchmark(n, parts=parts, one_at_a_time=each)

    paired = _peer("brax", lambda: brax_paired(False))  # as a user runs it: VmapWrapper
    out["trainer_paired"] = paired
    out["trainer_paired_one_at_a_time"] = paired and _peer("brax", lambda: brax_paired(True))
    out["brax_train_env_steps_per_s"] = paired and paired["brax_env_steps_per_s"]
    next(it)

    def sb3_sps():
        from eval.peers import sb3_ppo as sb3_peer

        return sb3_peer.env_steps_per_s(steps=1024 if quick else 4096)

    out["gymnasium_sb3_env_steps_per_s"] = _peer("sb3", sb3_sps)
    return out


def _div(a, b):
    return None if a is None or b is None or b == 0 else a / b


def ratios(r: dict) -> dict:
    """Ours / theirs (and SimPy's time / ours), from the figures of one run (None where a
    peer was not run)."""
    ms, simpy = r["ms_per_sim_s"], r.get("simpy_ms_per_sim_s")
    ours_sps = r.get("train_env_steps_per_s")
    brax_sps = r.get("brax_train_env_steps_per_s")
    paired = r.get("trainer_paired")
    if paired:  # ours and brax's timed in turns: the figures that judge item 1
        ours_update, brax_update = paired["ours_s"], paired["brax_s"]
        ours_beyond = ours_update - paired["env_median_s"]
        brax_beyond = brax_update - paired["env_median_s"]
        ours_sps = paired["ours_env_steps_per_s"]
    else:  # a run of each, at different minutes (an older bench JSON)
        brax_update = _div(ours_sps and r["train_update_s"] * ours_sps, brax_sps)  # same batch
        brax_beyond = None if brax_update is None else brax_update - r["train_env_s"]
        ours_beyond = r.get("train_beyond_env_s")
    each = r.get("trainer_paired_one_at_a_time")
    env_s, bare_s = r.get("train_env_s"), r.get("train_bare_env_s")
    if paired and "bare_env_median_s" in paired:
        env_s, bare_s = paired["env_median_s"], paired["bare_env_median_s"]
    return {
        "ms_per_sim_s_ours_over_simpy": _div(ms.get("baseline"), simpy),
        "ms_per_sim_s_ours_over_simpy_rl": _div(ms.get("rl"), simpy),
        "simpy_over_ours_baseline": _div(simpy, ms.get("baseline")),
        "simpy_over_ours_rl": _div(simpy, ms.get("rl")),
        "train_env_steps_per_s_ours_over_brax": _div(ours_sps, brax_sps),
        "train_env_steps_per_s_ours_over_sb3": _div(
            ours_sps, r.get("gymnasium_sb3_env_steps_per_s")
        ),
        "brax_update_s": brax_update,
        "brax_beyond_env_s": brax_beyond,
        "beyond_env_ours_over_brax": _div(ours_beyond, brax_beyond),
        "train_ours_over_brax_one_at_a_time": each and _div(each["brax_s"], each["ours_s"]),
        "rollout_env_over_bare_env": _div(env_s, bare_s),
    }


def _best_batched(r: dict) -> float:
    """The run's best simulated s per wall s at 1,024 lines or more, either layout (an
    older bench JSON has the vmapped figures alone)."""
    each = r.get("sim_seconds_per_wall_second_one_at_a_time") or {}
    figures = [*r["sim_seconds_per_wall_second"].items(), *each.items()]
    return max(v for k, v in figures if int(k) >= 1024)


def default_training_min(r: dict):
    """The default training's minutes as the run's figures predict them: its updates
    times the update (in turns with brax where run) plus the update's compilation."""
    paired = r.get("trainer_paired")
    update_s = paired["ours_s"] if paired else r.get("train_update_s")
    compile_s = (r.get("compile_s") or {}).get("trainer")
    if update_s is None or compile_s is None:
        return None
    return (PPOConfig().num_updates * update_s + compile_s) / 60.0


def _figure(r: dict, name: str):
    """The run's value of one target's figure (None where it was not measured)."""
    rt, dep = r["ratios"], r.get("deploy") or {}
    trip = dep.get("round_trip_ms") or {}
    each_1024 = (r.get("sim_seconds_per_wall_second_one_at_a_time") or {}).get("1024")
    values = {
        "sim_s_per_wall_s_1024": _best_batched(r),
        "tick_limit_fraction_1024": _div(each_1024, TICK_LIMIT_SIM_S_PER_S),
        "ms_per_sim_s_baseline": r["ms_per_sim_s"].get("baseline"),
        "ms_per_sim_s_rl": r["ms_per_sim_s"].get("rl"),
        "simpy_over_ours_baseline": rt["simpy_over_ours_baseline"],
        "simpy_over_ours_rl": rt["simpy_over_ours_rl"],
        "train_ours_over_brax": rt["train_env_steps_per_s_ours_over_brax"],
        "train_ours_over_brax_each": rt.get("train_ours_over_brax_one_at_a_time"),
        "rollout_env_over_bare_env": rt.get("rollout_env_over_bare_env"),
        "default_training_min": default_training_min(r),
        "beyond_env_ours_over_brax": rt["beyond_env_ours_over_brax"],
        "deploy_numpy_action_us": (dep.get("action_us") or {}).get("numpy", {}).get("median_us"),
        "deploy_round_trip_median_ms": trip.get("median"),
        "deploy_round_trip_p99_ms": trip.get("p99"),
    }
    return values[name]


def targets(r: dict) -> list[dict]:
    """Each target with the run's figure and whether it is met (None: not measured)."""
    out = []
    for name, what, op, target in TARGETS:
        v = _figure(r, name)
        met = None if v is None else (v >= target if op == ">=" else v <= target)
        out.append(dict(name=name, what=what, value=v, op=op, target=target, met=met))
    return out


def _fmt(v, spec: str = ",.0f") -> str:
    return "not run" if v is None else format(v, spec)


def format_table(r: dict) -> str:
    """The benchmark's table: figures, peers, ratios, targets."""
    sim = r["sim_seconds_per_wall_second"]
    ms = r["ms_per_sim_s"]
    rt = r["ratios"]
    lines = [f"{'figure':<52} {'value':>14}"]
    for n in LINE_COUNTS:
        lines.append(f"{'simulated s per wall s, ' + n + ' lines':<52} {_fmt(sim[n]):>14}")
    for n, v in (r.get("sim_seconds_per_wall_second_one_at_a_time") or {}).items():
        label = f"simulated s per wall s, {n} lines, one at a time"
        lines.append(f"{label:<52} {_fmt(v):>14}")
    for c in ("baseline", "rl"):
        lines.append(f"{'ms per simulated s, one line, ' + c:<52} {_fmt(ms[c], '.3f'):>14}")
    lines.append(f"{'ms per simulated s, SimPy model (baseline run)':<52} "
                 f"{_fmt(r.get('simpy_ms_per_sim_s'), '.3f'):>14}")  # fmt: skip
    for key, label in (
        ("train_env_steps_per_s", "env steps per s, our PPO update"),
        ("brax_train_env_steps_per_s", "env steps per s, brax ppo.train"),
        ("gymnasium_sb3_env_steps_per_s", "env steps per s, SB3 PPO on Gymnasium"),
    ):
        lines.append(f"{label:<52} {_fmt(r.get(key)):>14}")
    lines.append("ratios, ours / theirs:")
    for key, v in rt.items():
        lines.append(f"  {key:<50} {_fmt(v, '.3g'):>14}")
    lines.append(
        f"{'update s, our PPO: all / the env alone / beyond it':<52} "
        f"{_fmt(r.get('train_update_s'), '.3f')} / {_fmt(r.get('train_env_s'), '.3f')} / "
        f"{_fmt(r.get('train_beyond_env_s'), '.3f')}"
    )
    lines.append(
        f"{'env s alone: as the rollout runs it / one at a time':<52} "
        f"{_fmt(r.get('train_env_s'), '.3f')} / {_fmt(r.get('train_bare_env_s'), '.3f')}"
    )
    for key, brax in (("trainer_paired", "VmapWrapper"), ("trainer_paired_one_at_a_time", "map")):
        paired = r.get(key)
        if paired:
            lines.append(_paired_line(paired, brax))
    two = r.get("two_processes")
    if two:
        label = "env steps per s, our PPO: 2 processes / 1 process"
        a, b = two["two_processes"]["env_steps_per_s"], two["one_process"]["env_steps_per_s"]
        lines.append(f"{label:<52} {a:,.0f} / {b:,.0f}")
    lines.append(
        f"{'update s beyond the env, brax (same batch)':<52} "
        f"{_fmt(rt.get('brax_beyond_env_s'), '.3f'):>14}"
    )
    dep = r.get("deploy") or {}
    for backend, t in (dep.get("action_us") or {}).items():
        if isinstance(t, dict) and "median_us" in t:
            label = f"us per action, deployed policy, {backend} (median / p99)"
            lines.append(f"{label:<52} {t['median_us']:.1f} / {t['p99_us']:.1f}")
    trip = dep.get("round_trip_ms")
    if trip:
        label = "ms OPC UA lockstep round trip (median / p99)"
        lines.append(f"{label:<52} {trip['median']:.2f} / {trip['p99']:.2f}")
    lines.append(
        f"fraction of the recounted tick limit ({TICK_LIMIT_SIM_S_PER_S:,.0f} sim s/s): "
        f"{r['fraction_of_tick_limit']:.0%}"
    )
    lines.append("targets:")
    for t in r["targets"]:
        state = "not run" if t["met"] is None else ("met" if t["met"] else "NOT met")
        lines.append(
            f"  {t['what']:<50} {_fmt(t['value'], '.3g'):>10} {t['op']} {t['target']:g}  {state}"
        )
    lines.append(
        "compilation, apart: " + ", ".join(f"{k} {v:.1f} s" for k, v in r["compile_s"].items())
    )
    if r.get("quick"):
        lines.append("(--quick: at most 64 lines, short runs, tiny peer budgets: not the figures)")
    return "\n".join(lines)


def _paired_report(r: dict, layout: str) -> str:
    """``--paired``'s lines: the medians, the ratios and every turn."""
    n = len(r["ours_update_s"])
    lines = [
        f"PPO update of the defaults, in turns with brax's lines {layout} (median of {n}): "
        f"ours {r['ours_s']:.3f} s, brax's {r['brax_s']:.3f} s, the env alone "
        f"{r['env_median_s']:.3f} s (bare, one at a time: {r['bare_env_median_s']:.3f} s); "
        f"ours / brax's env steps per s {r['brax_s'] / r['ours_s']:.3f}; beyond the env "
        f"{r['ours_s'] - r['env_median_s']:.3f} s against {r['brax_s'] - r['env_median_s']:.3f} s"
    ]
    for a, b, e, x in zip(r["ours_update_s"], r["brax_update_s"], r["env_s"], r["bare_env_s"]):
        lines.append(f"  turn: ours {a:.3f}  brax {b:.3f}  env {e:.3f}  bare env {x:.3f}")
    return "\n".join(lines)


def _paired_line(paired: dict, brax: str) -> str:
    """One paired timing's medians: ours, brax's (its env layout), the env, the bare env."""
    label = f"update s in turns with brax ({brax}): ours / brax's / env"
    bare = paired.get("bare_env_median_s")
    return (
        f"{label:<52} {paired['ours_s']:.3f} / {paired['brax_s']:.3f} / "
        f"{paired['env_median_s']:.3f} (bare env {_fmt(bare, '.3f')}; medians of "
        f"{len(paired['ours_update_s'])})"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.split("\n")[0])
    p.add_argument("--lines", type=int, default=None, help="time this many lines alone")
    p.add_argument("--steps", type=int, default=30, help="control steps (s) per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--devices", type=int, default=None, help="XLA host devices (default: cores)")
    p.add_argument(
        "--one-at-a-time",
        action="store_true",
        help="with --lines: each device runs its lines one after another, not vmapped",
    )
    p.add_argument("--trainer", action="store_true", help="time PPO updates of the defaults")
    p.add_argument(
        "--paired",
        type=int,
        metavar="UPDATES",
        help="time our updates and brax's in turns, UPDATES of brax's (>= 3)",
    )
    p.add_argument("--json", metavar="OUT", help="write every figure of the table as JSON")
    p.add_argument("--quick", action="store_true", help="a fast smoke run (not the figures)")
    p.add_argument("--no-peers", action="store_true", help="leave SimPy, brax and SB3 out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--env-one-at-a-time",
        action="store_true",
        help="the trainer's rollout steps its lines one at a time (PPOConfig.env_one_at_a_time)",
    )
    add_machine_arg(p)
    p.add_argument(
        "--line-time",
        metavar="CONTROLLER",
        help="time one line of --machine replaying its first validation trace with CONTROLLER "
        "(ms per simulated s, as eval.run times it)",
    )
    args = p.parse_args(argv)
    if args.devices is not None and args.devices < 1:
        p.error(f"--devices must be >= 1, got {args.devices}")
    have = None if args.devices is None else len(jax.devices("cpu"))
    if have is not None and args.devices != have:  # JAX started before the count was read
        p.error(f"--devices {args.devices}: JAX already runs {have} CPU device(s) in this process")
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.one_at_a_time and args.lines is None:
        p.error("--one-at-a-time times one figure: give --lines too")
    config = PPOConfig(env_one_at_a_time=args.env_one_at_a_time)
    if args.trainer:
        r = trainer_benchmark(args.repeats, config)
        print(
            f"PPO update of the defaults on {r['devices']} device(s): {r['update_s']:.2f} s "
            f"(median of {args.repeats}), {r['env_steps_per_s']:,.0f} env steps/s; "
            f"{r['total_env_steps'] / 1e6:.1f} M steps would train in "
            f"{r['training_s'] / 60:.1f} min (compilation excluded: {r['compile_s']:.1f} s)"
        )
        return 0
    if args.paired is not None:
        if args.paired < 3:
            p.error(f"--paired must be >= 3, got {args.paired}")
        parts = _trainer_parts(config)
        for each, layout in ((False, "VmapWrapper"), (True, "one at a time")):
            r = paired_trainer_benchmark(args.paired, config, not args.no_progress, parts, each)
            print(_paired_report(r, layout))
        return 0
    if args.line_time is not None:
        trace = str(tr.suite_trace_paths("validation", load_machine(args.machine).name)[0])
        r = computation_time(args.line_time, trace, args.repeats, machine=args.machine)
        print(
            f"one line of {args.machine}, {args.line_time} on {Path(trace).name}: "
            f"{r['ms_per_sim_s']:.4f} ms per simulated s (median of {args.repeats}; "
            f"compilation {r['compile_s']:.1f} s apart)"
        )
        return 0
    if args.machine != "reference" and args.lines is None:
        p.error(
            "the full table is the reference line's; with --machine give --lines N or "
            "--line-time CONTROLLER"
        )
    if args.lines is not None:
        r = benchmark(
            args.lines, args.steps, args.repeats, args.dt, args.one_at_a_time, args.machine
        )
        layout = "one at a time" if args.one_at_a_time else "vmapped"
        print(
            f"{r['lines']} lines ({layout}) on {r['devices']} device(s), dt={r['dt']} s: "
            f"{r['sim_s_per_wall_s']:,.0f} simulated s per wall s "
            f"({r['line_ticks_per_s']:,.0f} line-ticks/s; median of {args.repeats} x "
            f"{args.steps} s: {r['wall_s']:.2f} s; compilation {r['compile_s']:.1f} s apart)"
        )
        return 0
    r = measure(args.quick, not args.no_peers, args.repeats, not args.no_progress, config)
    print(format_table(r))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
