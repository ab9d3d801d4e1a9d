"""Issue 38, item 4: recount the tick limit of one line-tick with the stage gates.

A tick's gated stages (``packline.gates.when_any``: places, picks, re-plans, the
pool's insert, the inflow's gap draws, the plan and its attempts) run only on ticks
with work. This script recounts what a line-tick that does only what must happen
costs on this machine, on the lines :func:`eval.bench.benchmark` builds (reference
machine, ``dt`` 0.05, keys split from ``PRNGKey(0)``, actions uniform in [-0.2, 0.1]
from ``PRNGKey(1)``), and times where the rest of the time goes:

1. ``fractions``: how often each gate is open, per line-tick (a ``jax.debug.callback``
   per gate call, one line at a time, so every gate sees one line's ``active``);
2. ``costs``: XLA's ``cost_analysis()`` (flops, bytes accessed) of each stage's
   ``fn`` alone, of one tick with only that stage run (no ``cond``) less the tick with
   every gated stage idle, of that idle remainder and of a control step's work outside
   its ticks;
3. ``rates``: an int32 element-wise chain and a 2.5 MiB rewrite in cache (CPU time);
4. the recounted limit: ops = remainder + sum of fraction x marginal ops, time =
   max(ops / op rate, bytes / byte rate), on 2 cores at 20 ticks per simulated s;
5. ``measured``: CPU seconds per line-tick of ``eval.bench._roll`` at 1,024 lines one
   at a time on 2 devices, and variants of one line's program timed in turns (a
   stage's ``fn`` replaced by its ``idle``, every gate open with and without its
   ``cond``, the ticks replaced by nothing).

The library is not changed: the gates are patched in this process only (the call
sites import ``when_any`` by name, so each module's attribute is replaced).

Usage: ``python results/tick_limit_count.py [--json OUT] [--rounds 7]``; the rates and
the limit again from an earlier run's counts: ``--parts rates --counts OUT``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import statistics
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator

from packline import xla_options as xo

DEVICES = 2  # the reference machine's cores: one XLA host device each, as eval.bench
TICKS_PER_S = 20  # ticks per simulated second at dt 0.05 (checked against the params)
STAGE_FNS = {
    "_places": "places",
    "_picks": "picks",
    "_replan": "replan",
    "_insert": "insert",
    "_gap_ticks": "gaps",
    "_plan": "plan",
}
STAGES = ("places", "picks", "replan", "insert", "gaps", "plan", "attempt1", "attempt_later")


def _gated_modules() -> list:
    """The modules whose stages call ``when_any`` (imported by name there)."""
    from packline import products, robots, scenarios, scheduler

    return [products, robots, scenarios, scheduler]


class Gates:
    """What each gated stage does in this process, and what is recorded of it.

    ``mode[stage]`` is ``"real"`` (the library's gate), ``"idle"`` (its ``idle``
    always: not a valid line, a bound of the stage's share), ``"on"`` (its ``fn``
    always, no ``cond``) or ``"cond_on"`` (a ``cond`` whose predicate is true but
    opaque to XLA, so the ``cond`` stays). ``count`` adds a callback per gate call
    that counts the calls and the open ones; ``record`` keeps each call's
    ``(fn, operands)`` as traced, for :func:`stage_costs`.
    """

    def __init__(self, mode: dict[str, str] | None = None, count: bool = False) -> None:
        """Sets the modes (default ``"real"``) and empty counters."""
        self.mode = {s: "real" for s in STAGES} | (mode or {})
        self.count = count
        self.calls: Counter[str] = Counter()
        self.open: Counter[str] = Counter()
        self.recorded: dict[str, tuple[Callable, tuple]] = {}
        self._attempt = 0

    def _stage(self, fn: Callable) -> str:
        """The stage's name of a gate's ``fn`` (plan attempts numbered per tick)."""
        name = fn.__name__
        if name == "attempt":
            self._attempt += 1
            return "attempt1" if self._attempt == 1 else "attempt_later"
        if name == "_plan":
            self._attempt = 0
        return STAGE_FNS[name]

    def _callback(self, stage: str, active) -> None:
        """Counts one gate call of ``stage`` (host side)."""
        self.calls[stage] += 1
        self.open[stage] += int(bool(active))

    def when_any(self, active, fn, idle, *operands, max_batch=None):
        """``packline.gates.when_any`` as this object's modes say."""
        import jax
        import jax.numpy as jnp

        from packline import gates

        stage = self._stage(fn)
        self.recorded.setdefault(stage, (fn, operands))
        if self.count:
            jax.debug.callback(functools.partial(self._callback, stage), active, ordered=False)
        mode = self.mode[stage]
        if mode == "idle":
            return idle(*operands)
        if mode == "on":
            return fn(*operands)
        if mode == "cond_on":
            active = jax.lax.optimization_barrier(jnp.bool_(True))
        return gates.when_any(active, fn, idle, *operands, max_batch=max_batch)

    @contextlib.contextmanager
    def patched(self) -> Iterator[Gates]:
        """Replaces ``when_any`` in the stages' modules while the context lasts."""
        mods = _gated_modules()
        saved = [m.when_any for m in mods]
        for m in mods:
            m.when_any = self.when_any
        try:
            yield self
        finally:
            for m, w in zip(mods, saved):
                m.when_any = w


def bench_lines(lines: int, steps: int, take: int | None = None):
    """The params, reset states and actions of ``eval.bench.benchmark``'s ``lines``
    lines (the first ``take`` of them, on the default device, when given)."""
    import jax

    from eval import bench
    from packline import env

    params, keys, actions = bench.bench_inputs(lines, steps)
    if take is not None:
        keys, actions = keys[:take], actions[:take]
    state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    return params, state, actions


def _mesh(n: int):
    """A mesh of the first ``n`` host devices, axis ``lines``."""
    import jax
    from jax.sharding import Mesh

    return Mesh(jax.devices()[:n], ("lines",))


def fractions(lines: int, steps: int) -> dict:
    """How often each gate is open: per stage the calls, the open calls and the open
    calls per line-tick, over ``lines`` of the bench's lines x ``steps`` control
    steps after the reset, one line at a time on one device."""
    import jax

    from eval import bench

    params, state, actions = bench_lines(1024, steps, take=lines)
    g = Gates(count=True)
    with g.patched():
        roll = bench._roll(params, steps, _mesh(1))
        jax.block_until_ready(roll(state, actions))
        jax.effects_barrier()
    line_ticks = lines * steps * params.cfg.ticks_per_step
    return dict(
        lines=lines,
        steps=steps,
        line_ticks=line_ticks,
        calls=dict(g.calls),
        open=dict(g.open),
        per_line_tick={s: g.open[s] / line_ticks for s in STAGES},
    )


def _cost(fn: Callable, operands: tuple) -> dict:
    """XLA's flops and bytes accessed of ``fn(*operands)`` compiled alone: traced
    operands (and ``ShapeDtypeStruct``) become arguments of their shapes, concrete
    ones stay constants, as params do in the bench's program."""
    import jax

    leaves, tree = jax.tree.flatten(operands)
    traced = [isinstance(x, jax.core.Tracer | jax.ShapeDtypeStruct) for x in leaves]
    args = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x, t in zip(leaves, traced) if t]

    def alone(*dyn):
        it = iter(dyn)
        full = [next(it) if t else x for x, t in zip(leaves, traced)]
        return fn(*jax.tree.unflatten(tree, full))

    ca = jax.jit(alone).lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return dict(
        flops=float(ca.get("flops", 0.0)),
        transcendentals=float(ca.get("transcendentals", 0.0)),
        bytes=float(ca.get("bytes accessed", 0.0)),
    )


def _traced_step(params, state, actions, mode: dict[str, str] | None = None, tick=None):
    """Traces one line's ``env.step`` under ``mode``; returns the gates (their
    recorded calls) and the tick's traced ``(fn, args)``. ``tick`` replaces
    ``env._tick`` while tracing, when given."""
    import jax

    from packline import env

    g = Gates(mode)
    seen: dict[str, tuple] = {}
    original = env._tick

    def recording(carry, i, table, step_tick, p, tk):
        seen.setdefault("tick", (carry, i, table, step_tick, p, tk))
        return (tick or original)(carry, i, table, step_tick, p, tk)

    one = jax.tree.map(lambda x: x[0], state)
    env._tick = recording
    try:
        with g.patched():
            jax.jit(lambda s, a: env.step(s, a, params)[0]).lower(one, actions[0, 0])
    finally:
        env._tick = original
    return g, seen["tick"]


def _tick_cost(params, state, actions, mode: dict[str, str]) -> dict:
    """XLA's count of one tick of one line with the gates in ``mode``."""
    from packline import env

    _, (carry, i, table, step_tick, p, tk) = _traced_step(params, state, actions)
    with Gates(mode).patched():
        return _cost(
            lambda c, ii, tb, st: env._tick(c, ii, tb, st, p, tk), (carry, i, table, step_tick)
        )


def stage_costs(params, state, actions) -> dict:
    """XLA's flops and bytes: each stage's ``fn`` alone (``alone``); one tick with the
    gates in several settings (``ticks``); and a control step with no tick work
    (``step_outside``: ``env._tick`` passes its carry through)."""
    import jax
    import jax.numpy as jnp

    from packline import env

    g, _ = _traced_step(params, state, actions, {s: "on" for s in STAGES})
    alone = {s: _cost(*g.recorded[s]) for s in STAGES}
    idle = {s: "idle" for s in STAGES}
    on = {s: "on" for s in STAGES}
    settings = {
        "all_idle": idle,
        "all_on": on,
        "real": {},
        **{f"only_{s}": idle | {s: "on"} for s in STAGES if s not in ("plan",)},
        "plan_no_attempt": idle | {"plan": "on"},
        "plan_attempt1": idle | {"plan": "on", "attempt1": "on"},
        "plan_all_attempts": idle | {"plan": "on", "attempt1": "on", "attempt_later": "on"},
    }
    settings.pop("only_attempt1")
    settings.pop("only_attempt_later")
    ticks = {k: _tick_cost(params, state, actions, m) for k, m in settings.items()}

    def nothing(carry, i, table, step_tick, p, tk):
        return carry, jnp.zeros((p.cfg.n_lanes,), jnp.int32)

    one = _shapes(jax.tree.map(lambda x: x[0], state))
    original = env._tick
    env._tick = nothing
    try:
        outside = _cost(lambda s, a: env.step(s, a, params)[0], (one, _shapes(actions[0, 0])))
    finally:
        env._tick = original
    return dict(alone=alone, ticks=ticks, step_outside=outside)


def _shapes(tree):
    """``tree`` with each array replaced by its ``ShapeDtypeStruct`` (an argument to
    :func:`_cost`, not a constant)."""
    import jax

    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def marginal(costs: dict, plan_attempts: int) -> dict:
    """Each stage's flops and bytes when it runs, inside a tick: the tick with only it
    run (no ``cond``) less the tick with every stage idle; the plan's own part without
    attempts, the first attempt's and each later attempt's."""
    t = costs["ticks"]

    def less(a: str, b: str, n: int = 1) -> dict:
        return {k: (t[a][k] - t[b][k]) / n for k in ("flops", "bytes")}

    out = {s: less(f"only_{s}", "all_idle") for s in ("places", "picks", "replan", "insert")}
    out["gaps"] = less("only_gaps", "all_idle")
    out["plan"] = less("plan_no_attempt", "all_idle")
    out["attempt1"] = less("plan_attempt1", "plan_no_attempt")
    out["attempt_later"] = less("plan_all_attempts", "plan_attempt1", plan_attempts - 1)
    return out


def _cpu_s(fn: Callable[[], object]) -> float:
    """CPU seconds (all threads of this process) of one ``fn()``."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def rates(rounds: int) -> dict:
    """The machine's rates on one XLA device, CPU time, medians of ``rounds`` in turns:
    XLA flops per s of an int32 chain in cache ([512, 96], 25,000 chained shift, xor
    and add ops per element in 50 loop passes); bytes per s of a 2.5 MiB int32 array
    rewritten in cache (50 passes, read and write: L3 here, as the old count's 512
    lines of state), and of a 48 KiB one (5,000 passes in one hoisted loop: L2, the
    size of one line's working set when lines run one at a time)."""
    import jax
    import jax.numpy as jnp

    inner, passes = 200, 50

    def chain_body(_, x):
        for _ in range(inner // 2):
            x = (x ^ (x >> 3)) + 7  # 3 ops; counted by XLA below
            x = x ^ (x << 1)
        return x

    chain = jax.jit(lambda x: jax.lax.fori_loop(0, passes, chain_body, x))
    body_cost = _cost(lambda x: chain_body(0, x), (jax.ShapeDtypeStruct((512, 96), jnp.int32),))
    x = jnp.arange(512 * 96, dtype=jnp.int32).reshape(512, 96)
    chain(x).block_until_ready()
    flops = body_cost["flops"] * passes

    n = 2_621_440 // 4
    rewrite = jax.jit(lambda y: jax.lax.fori_loop(0, passes, lambda _, z: z + 1, y))
    y = jnp.arange(n, dtype=jnp.int32)
    rewrite(y).block_until_ready()
    moved = 2 * 4 * n * passes
    small_n, small_passes = 12_288, 5_000  # 48 KiB: one line's working set is this size
    small = jax.jit(lambda y: jax.lax.fori_loop(0, small_passes, lambda _, z: z + 1, y))
    ys = jnp.arange(small_n, dtype=jnp.int32)
    small(ys).block_until_ready()
    small_moved = 2 * 4 * small_n * small_passes
    ct, rt, st = [], [], []
    for _ in range(rounds):
        ct.append(_cpu_s(lambda: chain(x).block_until_ready()))
        rt.append(_cpu_s(lambda: rewrite(y).block_until_ready()))
        st.append(_cpu_s(lambda: small(ys).block_until_ready()))
    return dict(
        chain_flops=flops,
        chain_ops_per_element=body_cost["flops"] * passes / (512 * 96),
        chain_cpu_s=statistics.median(ct),
        ops_per_s=flops / statistics.median(ct),
        ops_per_s_best=flops / min(ct),
        rewrite_bytes=moved,
        rewrite_cpu_s=statistics.median(rt),
        bytes_per_s=moved / statistics.median(rt),
        bytes_per_s_best=moved / min(rt),
        small_rewrite_bytes=small_moved,
        small_rewrite_cpu_s=statistics.median(st),
        small_bytes_per_s=small_moved / statistics.median(st),
        small_bytes_per_s_best=small_moved / min(st),
    )


def recount(frac: dict, costs: dict, rate: dict, plan_attempts: int) -> dict:
    """The recounted limit: per line-tick flops and bytes (the idle remainder plus each
    stage's share, plus the step's work outside its ticks over 20 ticks), its time
    at the measured rates, and simulated s per wall s on :data:`DEVICES` cores.

    The time is the larger of the ops' and the bytes' (they overlap on an
    out-of-order core), the bytes at the 48 KiB rewrite's rate: one line at a time
    keeps one line's state in L2. ``limit_l3_...`` takes the 2.5 MiB rate instead.
    """
    m = marginal(costs, plan_attempts)
    rest = costs["ticks"]["all_idle"]
    out = costs["step_outside"]
    per = {}
    for k in ("flops", "bytes"):
        shares = {s: frac["per_line_tick"][s] * m[s][k] for s in STAGES}
        per[k] = dict(
            remainder=rest[k],
            stages=shares,
            step_outside=out[k] / TICKS_PER_S,
            total=rest[k] + sum(shares.values()) + out[k] / TICKS_PER_S,
        )
    t_ops = per["flops"]["total"] / rate["ops_per_s"]
    t_l3 = per["bytes"]["total"] / rate["bytes_per_s"]
    t_l2 = per["bytes"]["total"] / rate["small_bytes_per_s"]
    return dict(
        marginal=m,
        per_line_tick=per,
        s_ops=t_ops,
        s_bytes_l3=t_l3,
        s_bytes_l2=t_l2,
        s_per_line_tick=max(t_ops, t_l2),
        limit_sim_s_per_s=DEVICES / (max(t_ops, t_l2) * TICKS_PER_S),
        limit_l3_sim_s_per_s=DEVICES / (max(t_ops, t_l3) * TICKS_PER_S),
    )


def measured_1024(steps: int, rounds: int) -> dict:
    """CPU and wall seconds per call of ``eval.bench._roll`` on the bench's 1,024 lines,
    one at a time on :data:`DEVICES` devices (medians of ``rounds``), per line-tick."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from eval import bench

    mesh = _mesh(DEVICES)
    params, state, actions = bench_lines(1024, steps)
    state = jax.device_put(state, NamedSharding(mesh, P("lines")))
    actions = jax.device_put(actions, NamedSharding(mesh, P("lines", None)))
    roll = bench._roll(params, steps, mesh)
    jax.block_until_ready(roll(state, actions))
    cpu, wall = [], []
    for _ in range(rounds):
        t0, w0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(roll(state, actions))
        cpu.append(time.process_time() - t0)
        wall.append(time.perf_counter() - w0)
    lt = 1024 * steps * params.cfg.ticks_per_step
    return dict(
        steps=steps,
        cpu_s=statistics.median(cpu),
        wall_s=statistics.median(wall),
        cpu_s_per_line_tick=statistics.median(cpu) / lt,
        sim_s_per_wall_s=1024 * steps * params.cfg.control_s / statistics.median(wall),
    )


def variants(lines: int, steps: int, rounds: int) -> dict:
    """CPU seconds per line-tick of one-line programs (``lines`` of the bench's lines one
    at a time on one device), each variant compiled once and timed in turns, medians
    of ``rounds``: the real gates; one gate held open (its ``cond`` kept, its
    predicate true: the same line, since ``idle`` returns what ``fn`` does when
    inactive, so the difference is the stage's cost on the ticks it skips); the plan
    idle and every stage idle (not valid lines); every gate open with and without its
    ``cond``; the ticks replaced by nothing. ``unhoisted`` lists the loops each
    program leaves to the thunk runtime (``packline.xla_options.unhoisted_loops``)."""
    import jax
    import jax.numpy as jnp

    from eval import bench
    from packline import env

    params, state, actions = bench_lines(1024, steps, take=lines)
    idle = {s: "idle" for s in STAGES}
    modes: dict[str, dict | None] = {
        "real": {},
        **{f"on_{s}": {s: "cond_on"} for s in ("places", "picks", "replan", "insert", "gaps")},
        "on_plan": {"plan": "cond_on"},
        "on_plan_attempt1": {"plan": "cond_on", "attempt1": "cond_on"},
        "on_attempt_later": {"attempt_later": "cond_on"},
        "idle_plan": {"plan": "idle"},
        "all_idle": idle,
        "all_on_cond": {s: "cond_on" for s in STAGES},
        "all_on_no_cond": {s: "on" for s in STAGES},
        "no_ticks": None,
    }

    def nothing(carry, i, table, step_tick, p, tk):
        return carry, jnp.zeros((p.cfg.n_lanes,), jnp.int32)

    programs = {}
    compile_s = {}
    unhoisted = {}
    for name, mode in modes.items():
        original = env._tick
        if mode is None:
            env._tick = nothing
        try:
            with Gates(mode or {}).patched():
                roll = bench._roll(params, steps, _mesh(1))
                t0 = time.perf_counter()
                compiled = roll.lower(state, actions).compile()
                compile_s[name] = time.perf_counter() - t0
        finally:
            env._tick = original
        programs[name] = compiled
        unhoisted[name] = xo.unhoisted_loops(compiled.as_text())
        jax.block_until_ready(compiled(state, actions))
    times: dict[str, list[float]] = {k: [] for k in programs}
    for _ in range(rounds):
        for name, compiled in programs.items():
            t0 = time.process_time()
            jax.block_until_ready(compiled(state, actions))
            times[name].append(time.process_time() - t0)
    lt = lines * steps * params.cfg.ticks_per_step
    return dict(
        lines=lines,
        steps=steps,
        rounds=rounds,
        compile_s=compile_s,
        unhoisted=unhoisted,
        us_per_line_tick={k: 1e6 * statistics.median(v) / lt for k, v in times.items()},
        us_per_line_tick_all={k: [1e6 * t / lt for t in v] for k, v in times.items()},
    )


def attribute(frac: dict, var: dict) -> dict:
    """Where one line-tick's time goes, µs of CPU per line-tick, from the variants and
    the gates' counts over the same lines and steps.

    A stage's cost when it runs is the time its gate held open adds, over the calls
    it skipped; its share is that cost times its runs per line-tick. The first
    attempt is held open with the plan's gate (on the ticks where no product is
    eligible). The remainder is every stage idle (the ticks' fixed work, the step's
    work outside its ticks and the loops); ``no_ticks`` is the last two alone; what
    is left of the real program is the gates' ``cond`` and what the counts miss.
    """
    us = var["us_per_line_tick"]
    lt = frac["line_ticks"]
    calls, opened = frac["calls"], frac["open"]
    runs = {s: opened.get(s, 0) for s in STAGES}
    runs["attempt1"] = opened.get("plan", 0)
    skipped = {s: calls.get(s, 0) - opened.get(s, 0) for s in STAGES}
    skipped["attempt1"] = lt - opened.get("plan", 0)
    held = dict(
        places="on_places",
        picks="on_picks",
        replan="on_replan",
        insert="on_insert",
        gaps="on_gaps",
        attempt1="on_plan_attempt1",
        attempt_later="on_attempt_later",
    )
    per_run = {s: (us[v] - us["real"]) * lt / max(skipped[s], 1) for s, v in held.items()}
    share = {s: per_run[s] * runs[s] / lt for s in held}
    rest = us["real"] - us["all_idle"] - sum(share.values())
    return dict(
        us_per_run=per_run,
        runs_per_line_tick={s: runs[s] / lt for s in held},
        us_share=share,
        us_remainder=us["all_idle"],
        us_no_ticks=us["no_ticks"],
        us_left=rest,
        us_real=us["real"],
    )


def _load() -> str:
    """The load average, as ``/proc/loadavg`` has it (1, 5, 15 min)."""
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def main(argv: list[str] | None = None) -> int:
    """Runs every count and prints the tables; ``--json`` writes every figure."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", help="write every figure here")
    p.add_argument("--count-lines", type=int, default=64)
    p.add_argument("--count-steps", type=int, default=30)
    p.add_argument("--var-lines", type=int, default=64)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--counts", help="take the fractions and costs from this earlier --json")
    p.add_argument(
        "--parts", nargs="+", default=["fractions", "costs", "rates", "measured", "variants"]
    )
    args = p.parse_args(argv)
    xo.add_host_devices(DEVICES)
    import jax

    params, state, actions = bench_lines(1024, args.steps, take=2)
    assert params.cfg.ticks_per_step == TICKS_PER_S * params.cfg.control_s
    attempts = params.cfg.plan_attempts
    out: dict = dict(devices=len(jax.devices()), plan_attempts=attempts, load={})
    print(f"devices {len(jax.devices())}, plan attempts {attempts}, load {_load()}", flush=True)
    if args.counts:
        with open(args.counts) as f:
            earlier = json.load(f)
        out |= {k: earlier[k] for k in ("fractions", "costs")}
        args.parts = sorted(set(args.parts) | {"fractions", "costs"})
    if "fractions" in args.parts and "fractions" not in out:
        out["load"]["fractions"] = _load()
        out["fractions"] = fractions(args.count_lines, args.count_steps)
        print("fractions", json.dumps(out["fractions"], indent=1), flush=True)
    if "costs" in args.parts and "costs" not in out:
        out["costs"] = stage_costs(params, state, actions)
        print("costs", json.dumps(out["costs"], indent=1), flush=True)
    if "rates" in args.parts:
        out["load"]["rates"] = _load()
        out["rates"] = rates(args.rounds)
        print("rates", json.dumps(out["rates"], indent=1), f"load {_load()}", flush=True)
    if {"fractions", "costs", "rates"} <= set(args.parts):
        out["recount"] = recount(out["fractions"], out["costs"], out["rates"], attempts)
        print("recount", json.dumps(out["recount"], indent=1), flush=True)
    if "measured" in args.parts:
        out["load"]["measured"] = _load()
        out["measured"] = measured_1024(args.steps, args.rounds)
        print("measured", json.dumps(out["measured"], indent=1), f"load {_load()}", flush=True)
    if "variants" in args.parts:
        out["load"]["variants"] = _load()
        out["variants"] = variants(args.var_lines, args.steps, args.rounds)
        print("variants", json.dumps(out["variants"], indent=1), f"load {_load()}", flush=True)
    if {"fractions", "variants"} <= set(args.parts):
        out["attribution"] = attribute(out["fractions"], out["variants"])
        print("attribution", json.dumps(out["attribution"], indent=1), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
