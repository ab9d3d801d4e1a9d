"""Replay recorded traces with a controller and print the paper's Table I.

Usage:
    python -m eval.run --controller {baseline | constant[:SPEED] | feedforward[:WINDOW] | counterff
                                     | rl[:PATH] | oracle[:LEAD[:FACTOR]] | profile:FILE
                                     | bound[:GENERATIONS[:POPULATION]]}
        [--trace FILE ... | --suite {validation,stoppages}] [--gamma S] [--delta S] [--dt S]
        [--seed N] [--warmup S] [--json OUT] [--plot DIR] [--log DIR] [--repeats N | --batch]
        [--no-obs-matching]

Without ``--trace`` the seven validation traces shipped with the package are run
(``--suite stoppages``: the seven stress traces with one-lane stoppages).
``--log DIR`` writes each trace's detections (warm-up included), speed profile and
metrics (:mod:`eval.profile_log`); ``--controller profile:DIR/NAME.profile.csv`` replays
that profile open-loop and gives the same run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval import controller_specs as ec
from eval import replay, tables
from eval.cli import add_machine_arg, add_suite_arg
from eval.plots import speed_plot
from eval.profile_log import write_run_logs
from packline.config import EnvConfig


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
    add_machine_arg(p)
    p.add_argument(
        "--gamma", type=float, default=None, help="control delay [s] (default: the machine's, 1)"
    )
    p.add_argument(
        "--delta",
        type=float,
        default=None,
        help="planned delay [s] (default: 0 for baseline, the machine's otherwise: 8 on the "
        "reference)",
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
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed runs per trace after the compiling one, their median in the ms/s column "
        "(one line's computation time; default 3, 0: run once, untimed)",
    )
    p.add_argument(
        "--batch",
        action="store_true",
        help="replay every trace in one compiled call, one line after another (untimed, "
        "the same metrics bit for bit)",
    )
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


def options(args: argparse.Namespace) -> replay.ReplayOptions:
    """The replay options of parsed ``eval.run`` arguments."""
    return replay.ReplayOptions(
        dt=args.dt,
        seed=args.seed,
        warmup_s=args.warmup,
        repeats=args.repeats,
        gamma_s=args.gamma,
        delta_s=args.delta,
        obs_matching=False if args.no_obs_matching else None,
        progress=not args.no_progress,
        batch=args.batch,
        machine=args.machine,
    )


def _title(rows: list[dict], warmup_s: float) -> str:
    title = replay.table_title(rows)
    if warmup_s != EnvConfig.warmup_s:
        title += f"  warm-up={warmup_s:g} s"
    if rows[0]["inflow_window_s"] != EnvConfig.inflow_window_s:  # a policy trained so
        title += f"  inflow window={rows[0]['inflow_window_s']:g} s"
    return title


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.repeats is not None and args.repeats < 0:
        print(f"error: --repeats must be >= 0, got {args.repeats}", file=sys.stderr)
        return 2
    if args.batch and args.repeats:
        print("error: --batch replays untimed: not both --batch and --repeats", file=sys.stderr)
        return 2
    args.repeats = (0 if args.batch else 3) if args.repeats is None else args.repeats
    try:
        spec = ec.parse(args.controller, args.machine)
        traces = replay.load_traces(args.trace, args.suite, args.machine)
        ev = replay.evaluate(spec, traces, options(args))
    except ValueError as err:  # bad spec, unreadable trace, a tick too coarse
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(tables.format_table(ev.rows, ev.summary, _title(ev.rows, args.warmup)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        doc = {"scenarios": ev.rows, "summary": ev.summary}
        Path(args.json).write_text(json.dumps(doc, indent=2))
    if args.log:
        write_run_logs(Path(args.log), ev.rows, ev.logs, args.dt, args.warmup, args.machine)
    if args.plot:
        for row, log in zip(ev.rows, ev.logs):
            speed_plot(
                row["name"], {row["controller"]: log}, Path(args.plot) / f"{row['name']}.png"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
