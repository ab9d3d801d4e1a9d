"""Where the SimPy model and the JAX line disagree on a machine: two readings, measured.

    python results/simpy_machines_diagnosis.py --machine wide [--controller baseline]
        [--logs runs/simpy_machines] [--attempts 24] [--out results/simpy_machines_wide.md]

Reads the run logs ``results/simpy_machines.py`` wrote (``LOGS/MACHINE/CONTROLLER``)
and replays each trace's speed profile open-loop four ways: the JAX line as logged
(``EnvConfig.plan_attempts`` = 3 planning attempts a tick) and with ``--attempts``
attempts a tick (enough that every unassigned product is retried each tick, as
machine.md says), and the SimPy model with cycles filling gaps between a robot's
bookings (its default) and without (``gaps=False``: a robot's next cycle only after
its last booked one, the JAX line's reading). Each pair is judged at the
cross-check's tolerance (packed within 1 %, box counts within 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from eval import replay
from eval.peers import simpy_line as sl
from packline import env
from packline import metrics as mt
from packline.machine import load_machine

KEYS = [k for k, _, _ in sl.ROWS]


def _actions(profile: Path) -> list[float]:
    rows = sl._csv_rows(profile, ("step", "action"))
    return [float(r["action"]) for r in rows if int(r["step"]) >= 0]


def jax_rows(machine: str, folder: Path, attempts: int, paths=None) -> dict[str, dict]:
    """The JAX line's counters per trace, its logged profile replayed open-loop with
    ``attempts`` planning attempts a tick (one compiled program for every trace); the
    traces are the machine's validation-kind set, or the files ``paths``."""
    metas = sorted(folder.glob("*.run.json"))
    opts = [json.loads(p.read_text()) for p in metas]
    suite = {t.name: t for t in replay.load_traces(paths, "validation", machine)}
    traces = [suite[o["name"]] for o in opts]
    o0 = opts[0]
    over = {"machine": machine, "delta_s": o0["delta_s"], "gamma_s": o0["gamma_s"]}
    cfg, over, cap = replay.replay_setup(traces, over, o0["dt_s"], o0["warmup_s"])
    cfg = dataclasses.replace(cfg, plan_attempts=attempts)
    acts = [_actions(p.with_name(p.name.replace(".run.json", ".profile.csv"))) for p in metas]
    longest = max(len(a) for a in acts)

    @jax.jit
    def run(params, actions, n, key):
        s, _ = env.reset_logged(key, params)
        s = jax.lax.fori_loop(0, n, lambda k, s: env.step(s, actions[k], params)[0], s)
        return mt.summary(s.counters)

    out = {}
    for o, trace, a in zip(opts, traces, acts):
        params = replay.trace_params(trace, cfg, cap, **over)
        padded = jnp.array(a + [0.0] * (longest - len(a)), jnp.float32)
        got = jax.device_get(run(params, padded, len(a), jax.random.PRNGKey(o["seed"])))
        out[o["name"]] = {k: int(got[k]) for k in KEYS}
    return out


def _verdict(jax_row: dict, simpy_row: dict) -> str:
    bad = sl.tolerance_failures(jax_row, dict(simpy_row, conservation_ok=True))
    return "pass" if not bad else "FAIL"


def table(logged: list[dict], more: dict, nogap: list[dict], attempts: int) -> list[str]:
    """Packed and partly filled per trace, four ways, and the four pairs' verdicts."""
    a = f"JAX {attempts}/tick"
    out = [
        f"| trace | packed: JAX 3/tick, {a}, SimPy, SimPy no gaps | partly filled (same order) "
        f"| JAX 3 vs SimPy | {a} vs SimPy | JAX 3 vs SimPy no gaps | {a} vs SimPy no gaps |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, ng in zip(logged, nogap):
        j3, jn, s, sn = row["jax"], more[row["name"]], row["simpy"], ng["simpy"]
        packed = ", ".join(str(r["products_packed"]) for r in (j3, jn, s, sn))
        partly = ", ".join(str(r["lost_partial_boxes"]) for r in (j3, jn, s, sn))
        verdicts = " | ".join(_verdict(j, x) for j, x in ((j3, s), (jn, s), (j3, sn), (jn, sn)))
        out.append(f"| {row['name']} | {packed} | {partly} | {verdicts} |")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--machine", required=True)
    p.add_argument("--controller", default="baseline")
    p.add_argument("--logs", default="runs/simpy_machines")
    p.add_argument("--attempts", type=int, default=24, help="JAX planning attempts a tick")
    p.add_argument("--trace", nargs="+", default=None, help="the logs' traces (default: the set)")
    p.add_argument("--out", default=None, help="Markdown out (default: print only)")
    args = p.parse_args(argv)
    name = load_machine(args.machine).name
    folder = Path(args.logs) / name / args.controller
    t0 = time.perf_counter()
    logged = sl.cross_check(folder, machine=name)
    nogap = sl.cross_check(folder, dict(gaps=False), machine=name)
    more = jax_rows(name, folder, args.attempts, args.trace)
    lines = [
        f"## {name}, {args.controller}: two readings, measured",
        "",
        f"`python results/simpy_machines_diagnosis.py --machine {name} --controller "
        f"{args.controller} --attempts {args.attempts}` ({time.perf_counter() - t0:.0f} s), "
        f"on the run logs of `results/simpy_machines.py` ({folder}).",
        "",
        *table(logged, more, nogap, args.attempts),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
