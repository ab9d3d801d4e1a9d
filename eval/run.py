"""Replay recorded traces with a controller and print the paper's Table I.

Usage:
    python -m eval.run --controller {baseline | constant[:SPEED] | feedforward[:WINDOW] | counterff
                                     | rl[:PATH] | oracle[:LEAD[:FACTOR]] | profile:FILE
                                     | bound[:GENERATIONS[:POPULATION]]}
        [--trace FILE ... | --suite {validation,stoppages}] [--gamma S] [--delta S] [--dt S]
        [--seed N] [--warmup S] [--json OUT] [--plot DIR] [--log DIR] [--repeats N]
        [--no-obs-matching]

Without ``--trace`` the seven validation traces shipped with the package are run
(``--suite stoppages``: the seven stress traces with one-lane stoppages).
``--log DIR`` writes each trace's detections (warm-up included), speed profile and
metrics (:mod:`eval.runlog`); ``--controller profile:DIR/NAME.profile.csv`` replays
that profile open-loop and gives the same run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from eval import controllers as ec
from eval import tables
from eval.runs import make_runner, run_trace, trace_params
from packline import env
from packline import scenarios as sc
from packline import traces as tr
from packline.config import EnvConfig
from packline.scenarios import TraceTickError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.run", description=__doc__.split("\n")[1])
    p.add_argument(
        "--controller",
        default="baseline",
        help="baseline | constant[:SPEED_M_PER_S] | feedforward[:WINDOW_S] | counterff | "
        "rl[:PATH] | oracle[:LEAD_S[:FACTOR]] (a clairvoyant reference that reads the trace ahead; "
        "FACTOR scales its speed) | profile:FILE (replay a speed profile open-loop, as --log "
        "writes it) | bound[:GENERATIONS[:POPULATION]] (the best profile a search finds on each "
        "trace, the whole trace known, starting from rl, counterff and oracle:6:1) "
        "(default baseline)",
    )
    p.add_argument("--trace", nargs="+", metavar="FILE", help="CSV traces (default: validation)")
    add_suite_arg(p)
    p.add_argument("--gamma", type=float, default=None, help="control delay [s] (default 1)")
    p.add_argument(
        "--delta",
        type=float,
        default=None,
        help="planned delay [s] (default: 0 for baseline, 8 otherwise)",
    )
    p.add_argument("--dt", type=float, default=0.05, help="simulation tick [s] (default 0.05)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (jitter, warm-up)")
    p.add_argument(
        "--warmup",
        type=float,
        default=EnvConfig.warmup_s,
        help="steady warm-up before t = 0 [s], whole control steps; it sets where the boxes "
        f"stand when the trace starts (default {EnvConfig.warmup_s:g})",
    )
    p.add_argument("--no-obs-matching", action="store_true", help="plain observation")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per trace (median)")
    p.add_argument("--json", metavar="OUT", help="write {scenarios, summary} as JSON")
    p.add_argument("--plot", metavar="DIR", help="write a speed/inflow PNG per scenario")
    p.add_argument(
        "--log",
        metavar="DIR",
        help="write each trace's detections, speed profile and metrics (NAME.detections.csv, "
        "NAME.profile.csv, NAME.run.json; replay with --controller profile:FILE)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def load_traces(paths, suite: str = "validation"):
    """Traces from files (or a packaged set, the validation one by default); exit 2 on a
    bad file."""
    try:
        if paths:
            return [tr.load_trace(p) for p in paths]
        return tr.load_suite(suite)
    except tr.TraceError as err:
        raise SystemExit(f"error: {err}") from None


def add_suite_arg(p: argparse.ArgumentParser) -> None:
    """``--suite``: which packaged trace set runs when no ``--trace`` is given."""
    p.add_argument(
        "--suite",
        choices=sorted(tr.SUITES),
        default="validation",
        help="packaged traces to run without --trace: "
        + "; ".join(f"{k}: {v}" for k, v in tr.SUITES.items())
        + " (default validation)",
    )


def _overrides(args, spec: ec.ControllerSpec) -> dict:
    over = dict(spec.env_overrides)
    over["delta_s"] = args.delta if args.delta is not None else over.get("delta_s", spec.delta_s)
    if args.gamma is not None:
        over["gamma_s"] = args.gamma
    if args.no_obs_matching:
        over["obs_matching"] = False
    return over


def replay_setup(traces, overrides: dict, dt: float, warmup_s: float):
    """What replaying ``traces`` with one compiled runner needs.

    Returns:
        (cfg, overrides, capacity): the static config (tick, warm-up, and the
        history of ``overrides``), the remaining machine overrides, and the trace
        capacity that fits the busiest lane of any trace.
    """
    over = dict(overrides)
    history = int(over.pop("history", EnvConfig.history))
    cfg = EnvConfig(dt=dt, history=history, warmup_s=warmup_s)
    longest = max(max(int((t.lanes == ln).sum()) for ln in (0, 1)) for t in traces)
    return cfg, over, sc.trace_capacity(longest)


def trace_row(trace, params, controller: str, dt: float, seed: int, warmup_s: float, **metrics):
    """A Table I row of one replayed trace: its settings, ``metrics``, the constraint checks.

    Raises:
        RuntimeError: the replay did not detect every product of the trace.
    """
    row = dict(
        name=trace.name,
        controller=controller,
        gamma_s=float(params.gamma_s),
        delta_s=float(params.delta_s),
        dt_s=dt,
        inflow_window_s=params.cfg.inflow_window_s,
        obs_matching=bool(params.obs_matching),
        seed=seed,
        warmup_s=warmup_s,
        duration_s=trace.duration_s,
        **metrics,
    )
    row.update(tables.constraint_checks(row, float(params.a_max)))
    if row["products_detected"] != len(trace):
        raise RuntimeError(
            f"internal error: {trace.name} replayed {row['products_detected']} "
            f"of {len(trace)} products"
        )
    return row


def table_title(rows: list[dict]) -> str:
    """The table's first line: controller, delays, tick and observation matching."""
    r = rows[0]
    return (
        f"{r['controller']}  gamma={r['gamma_s']:g} s  delta={r['delta_s']:g} s"
        f"  dt={r['dt_s']:g} s  obs_matching={r['obs_matching']}"
    )


def evaluate(args) -> tuple[list[dict], dict, list]:
    """Run every trace; return rows, summary and the logs."""
    spec = ec.parse(args.controller)
    traces = load_traces(args.trace, args.suite)
    cfg, over, capacity = replay_setup(traces, _overrides(args, spec), args.dt, args.warmup)
    log_len = max(sc.replay_steps(t.times_s, cfg) for t in traces)
    if spec.steps is not None and spec.steps < log_len:
        raise ValueError(
            f"{spec.name} holds {spec.steps} control steps from t = 0; the longest trace "
            f"needs {log_len}"
        )
    runner = make_runner(spec.make, log_len, takes_inputs=spec.search is not None)
    bound = _Bound(spec, traces, log_len, args) if spec.search is not None else None
    rows, logs = [], []
    bar = tqdm(traces, desc=spec.name, disable=args.no_progress, file=sys.stderr)
    for trace in bar:
        bar.set_postfix_str(trace.name)
        try:
            params = trace_params(trace, cfg, capacity, **over)
        except (TraceTickError, ValueError) as err:
            raise SystemExit(f"error: {err}") from None
        extra = bound.search(trace, params, log_len) if bound else {}
        inputs = extra.pop("inputs", None)
        res = run_trace(runner, params, trace, args.seed, args.repeats, inputs)
        try:
            rows.append(
                trace_row(
                    trace,
                    params,
                    spec.name,
                    args.dt,
                    args.seed,
                    args.warmup,
                    **res.metrics,
                    **extra,
                )
            )
        except RuntimeError as err:
            raise SystemExit(str(err)) from None
        logs.append(res.log)
    return rows, tables.summarise(rows), logs


class _Bound:
    """The searched bound's per-trace search (:mod:`eval.bound`), seeds compiled once."""

    def __init__(self, spec: ec.ControllerSpec, traces, log_len: int, args):
        from eval.bound import Searcher

        search_cfg, seeds = spec.search
        self.seed = args.seed
        self.setups = [
            replay_setup(traces, _overrides(args, s), args.dt, args.warmup) for s in seeds
        ]
        self.searcher = Searcher(seeds, log_len, search_cfg, progress=not args.no_progress)

    def search(self, trace, params, log_len: int) -> dict:
        """The best profile's actions (padded to ``log_len``) and what the row reports."""
        seed_params = [trace_params(trace, c, cap, **o) for c, o, cap in self.setups]
        actions, _, history = self.searcher(trace, params, seed_params, self.seed)
        padded = np.full((log_len,), actions[-1], np.float32)
        padded[: actions.size] = actions
        return dict(
            inputs=padded,
            bound_start=history[0]["start"],
            bound_start_key=list(history[0]["key"]),
            bound_generations=len(history) - 1,
        )


def write_logs(folder: Path, rows: list[dict], logs: list, args) -> None:
    """The run log of every trace (:func:`eval.runlog.write_run_log`)."""
    from eval.runlog import write_run_log

    cfg = EnvConfig(dt=args.dt, warmup_s=args.warmup)
    params = env.make_params(cfg)
    for row, log in zip(rows, logs):
        write_run_log(folder, row, log, params, lambda v: env.action_of_speed(v, params))


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        rows, summary, logs = evaluate(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    title = table_title(rows)
    if args.warmup != EnvConfig.warmup_s:
        title += f"  warm-up={args.warmup:g} s"
    if rows[0]["inflow_window_s"] != EnvConfig.inflow_window_s:  # a policy trained so
        title += f"  inflow window={rows[0]['inflow_window_s']:g} s"
    print(tables.format_table(rows, summary, title))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"scenarios": rows, "summary": summary}, indent=2))
    if args.log:
        write_logs(Path(args.log), rows, logs, args)
    if args.plot:
        from eval.plots import speed_plot

        for row, log in zip(rows, logs):
            speed_plot(
                row["name"], {row["controller"]: log}, Path(args.plot) / f"{row['name']}.png"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
