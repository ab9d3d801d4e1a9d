"""Tune the engineered controllers' presets (issue 40, item 2): a grid per controller.

Usage:
    python results/tune_engineered.py [--kinds lp fb mpc] [--out results/tune_engineered]
        [--mpc-seconds S]

Tuned on the shipped validation set (``--suite validation``, box phase: the default
60-s warm-up) and on a generator tuning set of the validation kind with its own seed
(``TUNING_SEED``, fixed on 2026-12-23 before any run, used nowhere else; the policy
trains on the generator, so tuning on it is fair). Never on the stop set or an
unseen set. The seeds of the unseen sets that ``eval.front`` is judged on
(``UNSEEN_SEEDS``) were written here before any run, and are never tuned on.

Every grid point of a controller runs in one compiled program (its parameters
are traced inputs). The rule: among the points whose mean |a_B| over the tuning
runs is at most the shipped policy's on the validation set (1.38e-3 m/s^2 over
five box phases, ``results/phases_rl.txt``: the dominance rule allows 5 % above
it), the fewest ``lost products + 5 x unfilled boxes`` (the reward's weights,
mu_box = mu_partial = 5); ties go to the smaller mean |a_B|. The MPC may be tuned
on a subset (``--mpc-seconds S``: the first S seconds of each validation trace; its
decisions cost ``candidates x horizon`` simulated steps). On the first 120 s every
grid point lost nothing and let out no box (``results/tune_engineered_mpc_head120.txt``),
so that subset ranks the points by |a_B| alone; the default, 0, tunes it on both whole
sets as the others.

Writes OUT_<kind>.json (every point's totals) and OUT_<kind>.txt (the table and the
choice) for each controller.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from eval import replay, sweeps
from packline import engineered as eg
from packline import episode
from packline import mpc as pm
from packline import trace_scenario as ts

TUNING_SEED = 2026122301  # the generator tuning set (validation kind)
UNSEEN_SEEDS = {"validation": 2026122302, "stoppages": 2026122303}  # judged; never tuned on
POLICY_MEAN_ABS_ACCEL = 1.38e-3  # results/phases_rl.txt, all 35 runs
GRIDS = {
    "lp": {"tau": [1.0, 2.0, 3.0, 5.0], "rate": [0.0, 0.1], "window": [4.0, 6.0, 8.0, 10.0]},
    "fb": {
        "kp": [0.005, 0.01, 0.02, 0.05, 0.1],
        "ref": [52.0, 54.0, 56.0, 58.0, 60.0],
        "tau": [1.0, 3.0, 10.0],
    },
    "mpc": {"spread": [0.005, 0.01, 0.02], "seg": [5.0, 10.0]},
}
METRICS = ("products_lost", "lost_partial_boxes", "lost_empty_boxes", "mean_abs_accel")
METRICS = (*METRICS, "max_abs_accel")
MPC_FIXED = {"candidates": 32, "horizon": 46.0}


def controller(kind: str, theta):
    """The controller of ``kind`` with traced parameters ``theta`` (float32 [n])."""
    if kind == "lp":
        return eg.low_pass(theta[0], theta[1], theta[2])
    if kind == "fb":
        return eg.feedback(theta[0], theta[1], theta[2], 0.0, 10.0)
    cfg = pm.MPCConfig(candidates=MPC_FIXED["candidates"], horizon_s=MPC_FIXED["horizon"])
    return pm.mpc(cfg, spread=theta[0], seg_s=theta[1])


def run_grid(kind: str, traces, opts, grid: dict) -> list[dict]:
    """Every point of ``grid`` (``kind``'s parameter values) on every trace in one program;
    per-point totals."""
    names = list(grid)
    points = sweeps.grid(list(grid.items()))
    over = {"machine": "reference"}
    cfg, over, capacity = replay.replay_setup(traces, over, opts.dt, opts.warmup_s)
    lines = []
    for point in points:
        for trace in traces:
            params = replay.trace_params(trace, cfg, capacity, **over)
            lines.append((params, ts.replay_steps(trace.times_s, cfg), point))

    def one(params, n, key, theta):
        return replay.final_summary(params, controller(kind, theta), n, key)

    run = jax.jit(episode.over_lines(one, True))
    theta = jnp.array([[p[k] for k in names] for _, _, p in lines], jnp.float32)
    out = run(
        replay.stack([p for p, _, _ in lines]),
        jnp.array([n for _, n, _ in lines], jnp.int32),
        jnp.stack([jax.random.PRNGKey(opts.seed)] * len(lines)),
        theta,
    )
    out = jax.device_get(out)
    rows = []
    for point in points:
        idx = [j for j, (_, _, p) in enumerate(lines) if p is point]
        vals = {k: [replay.to_python(out[k][j]) for j in idx] for k in METRICS}
        rows.append(
            dict(
                point,
                products_lost=sum(vals["products_lost"]),
                unfilled_boxes=sum(vals["lost_partial_boxes"]) + sum(vals["lost_empty_boxes"]),
                mean_abs_accel=sum(vals["mean_abs_accel"]) / len(idx),
                max_abs_accel=max(vals["max_abs_accel"]),
                runs=len(idx),
            )
        )
    return rows


def choose(rows: list[dict]) -> dict:
    """The rule of the module docstring."""
    ok = [r for r in rows if r["mean_abs_accel"] <= POLICY_MEAN_ABS_ACCEL] or rows
    return min(
        ok, key=lambda r: (r["products_lost"] + 5 * r["unfilled_boxes"], r["mean_abs_accel"])
    )


def tuning_traces(tmp: Path):
    """The generator tuning set (seven traces of the validation set's lengths)."""
    cmd = [sys.executable, "-m", "packline.tracegen", "--generator", str(TUNING_SEED)]
    subprocess.run([*cmd, "--out", str(tmp), "--name", "tuning"], check=True)
    return replay.load_traces(sorted(tmp.glob("tuning_*.csv")))


def merge(a: list[dict], b: list[dict]) -> list[dict]:
    """Per point, the two sets' totals added (the mean |a_B| weighted by runs)."""
    out = []
    for x, y in zip(a, b):
        n = x["runs"] + y["runs"]
        acc = (x["mean_abs_accel"] * x["runs"] + y["mean_abs_accel"] * y["runs"]) / n
        out.append(
            dict(
                x,
                products_lost=x["products_lost"] + y["products_lost"],
                unfilled_boxes=x["unfilled_boxes"] + y["unfilled_boxes"],
                mean_abs_accel=acc,
                max_abs_accel=max(x["max_abs_accel"], y["max_abs_accel"]),
                runs=n,
            )
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kinds", nargs="+", default=["lp", "fb", "mpc"], choices=list(GRIDS))
    p.add_argument("--out", default="results/tune_engineered", help="OUT_<kind>.{json,txt}")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=V,V",
        help="replace one parameter's values in the grid of each kind run (a grid's edge)",
    )
    p.add_argument(
        "--mpc-seconds",
        type=float,
        default=0.0,
        help="tune the MPC on the first S s of each validation trace (0: both whole sets)",
    )
    args = p.parse_args(argv)
    grids = {kind: dict(GRIDS[kind]) for kind in args.kinds}
    for item in args.set:
        name, _, values = item.partition("=")
        for kind in args.kinds:
            if name not in grids[kind]:
                p.error(
                    f"--set {item}: {kind} has no parameter {name!r} ({', '.join(grids[kind])})"
                )
            try:
                grids[kind][name] = [float(v) for v in values.split(",")]
            except ValueError:
                p.error(f"--set {item}: the values must be numbers, comma-separated")
    opts = replay.ReplayOptions()
    validation = replay.load_traces(None, "validation")
    with tempfile.TemporaryDirectory() as tmp:
        tuning = tuning_traces(Path(tmp))
        for kind in args.kinds:
            grid = grids[kind]
            if kind == "mpc" and args.mpc_seconds > 0:  # the head of each validation trace
                heads = [replay.head(t, args.mpc_seconds) for t in validation]
                rows = run_grid(kind, heads, opts, grid)
                sets = f"validation, first {args.mpc_seconds:g} s of each trace"
            else:
                rows = merge(
                    run_grid(kind, validation, opts, grid), run_grid(kind, tuning, opts, grid)
                )
                sets = f"validation + generator tuning set (seed {TUNING_SEED})"
            best = choose(rows)
            text = format_rows(kind, sets, rows, best)
            print(text, flush=True)
            out = Path(f"{args.out}_{kind}")
            doc = {kind: {"sets": sets, "points": rows, "chosen": best}}
            out.with_suffix(".json").write_text(json.dumps(doc, indent=2))
            out.with_suffix(".txt").write_text(text + "\n")
    return 0


def format_rows(kind: str, sets: str, rows: list[dict], best: dict) -> str:
    """One line per grid point and the choice."""
    names = list(GRIDS[kind])
    head = [*names, "lost", "unfilled", "mean|a|e-3", "max|a|", "runs"]
    lines = [
        [
            *[f"{r[k]:g}" for k in names],
            str(r["products_lost"]),
            str(r["unfilled_boxes"]),
            f"{1000 * r['mean_abs_accel']:.2f}",
            f"{r['max_abs_accel']:.3f}",
            str(r["runs"]),
        ]
        for r in rows
    ]
    w = [max(len(x) for x in col) for col in zip(head, *lines)]
    fmt = "  ".join(f"{{:>{n}}}" for n in w)
    chosen = ", ".join(f"{k}={best[k]:g}" for k in names)
    return "\n".join(
        [
            f"{kind}: {sets}",
            fmt.format(*head),
            *[fmt.format(*ln) for ln in lines],
            f"chosen: {chosen}",
        ]
    )


if __name__ == "__main__":
    sys.exit(main())
