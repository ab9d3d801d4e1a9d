"""Sweep machine parameters: every grid point on every trace, in one compiled run.

Usage:
    python -m eval.sweeps --controller CONTROLLER [CONTROLLER ...] [--set NAME=V1,V2,... ...]
        [--trace FILE ... | --suite S] [--dt S] [--seed N] [--warmup S] [--chunk LINES]
        [--by-folder] [--json OUT] [--plot PNG] [--no-progress]

Several controllers run on the same traces and grid in one command, and print one
table with a column block per controller (each compiles once). Without ``--set``
the table has a line per trace (the machine as it is) and a total.

Each ``--set`` names a scalar machine parameter (``delta_s``, ``gamma_s``,
``cycle_s``, ``a_max``, ...: a field of :class:`packline.config.EnvParams`) or the
warm-up ``warmup_s`` (where the boxes stand when the trace starts, the box phase);
the grid is the product of their values. Every (grid point, trace) pair is one
line: the lines are stacked and run as one batch (or ``--chunk`` at a time) by
one jitted replay (the lines one after another, each in the one-line program),
so the whole sweep compiles once, the warm-up
included (an array parameter, ``EnvParams.warmup_steps``). A line's metrics equal those of
``python -m eval.run`` with the same options and seed. Without ``--trace`` the
seven validation traces shipped with the package are run. ``--by-folder`` sums
each folder of ``--trace`` files apart (a hand-built study keeps one case per
folder, see :mod:`packline.tracegen`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from eval import controller_specs as ec
from eval import replay, tables
from eval.cli import add_machine_arg, add_suite_arg
from packline import env
from packline import trace_scenario as ts
from packline.config import SCENARIO_RANGES, EnvConfig

# EnvConfig fields a sweep may vary, in seconds: each line runs it as an array parameter
# (warmup_s as EnvParams.warmup_steps), so every value shares one compiled program.
STATIC_SWEEPABLE = ("warmup_s",)


def parse_set(text: str) -> tuple[str, list[float]]:
    """``NAME=V1,V2,...`` as (name, values); ValueError naming what is wrong."""
    name, eq, values = text.partition("=")
    name = name.strip()
    if not eq or not name or not values.strip():
        raise ValueError(f"--set {text!r}: expected NAME=V1,V2,...")
    if name in {f.name for f in dataclasses.fields(EnvConfig)} - set(STATIC_SWEEPABLE):
        raise ValueError(
            f"--set {name}: a static setting (it fixes shapes or the tick), not an array "
            f"parameter; of the static settings only {', '.join(STATIC_SWEEPABLE)} can be "
            "swept (run eval.run once per value instead)"
        )
    if name in SCENARIO_RANGES:
        raise ValueError(f"--set {name}: a randomisation range, without effect on a trace")
    scalars = sweepable()
    if name not in scalars and name not in STATIC_SWEEPABLE:
        shape = getattr(_reference(), name, None)
        if shape is not None:
            raise ValueError(f"--set {name}: an array of shape {jnp.shape(shape)}, not a scalar")
        raise ValueError(
            f"--set {name}: unknown machine parameter; one of {', '.join(scalars)}, "
            f"or {', '.join(STATIC_SWEEPABLE)}"
        )
    try:
        out = [float(v) for v in values.split(",")]
    except ValueError:
        raise ValueError(f"--set {name}: {values!r} is not a list of numbers") from None
    if not all(np.isfinite(out)):
        raise ValueError(f"--set {name}: every value must be finite, got {values!r}")
    if name in STATIC_SWEEPABLE:
        for v in out:  # EnvConfig's own check: positive, whole control steps
            try:
                dataclasses.replace(EnvConfig(), **{name: v})
            except ValueError as err:
                raise ValueError(f"--set {name}: {err}") from None
        return name, out
    kind = jnp.asarray(getattr(_reference(), name)).dtype.kind
    if kind == "b" and not set(out) <= {0.0, 1.0}:
        raise ValueError(f"--set {name}: a flag, 0 or 1, got {values!r}")
    if kind in "iu" and any(v != round(v) for v in out):
        raise ValueError(f"--set {name}: a whole number, got {values!r}")
    return name, out


@functools.cache
def _reference():
    """The reference machine's parameters (what a sweep's names and types are read from)."""
    return env.make_params()


@functools.cache
def sweepable() -> tuple[str, ...]:
    """The scalar array fields of :class:`EnvParams`: what ``--set`` may name."""
    p = _reference()
    skip = ("cfg", "scenario", "warmup_steps")  # the warm-up is swept as warmup_s
    fields = [f.name for f in dataclasses.fields(p) if f.name not in skip]
    return tuple(n for n in fields if jnp.ndim(getattr(p, n)) == 0)


def grid(sets: list[tuple[str, list[float]]]) -> list[dict]:
    """The product of the swept values: one dict of overrides per grid point."""
    names = [n for n, _ in sets]
    if len(set(names)) != len(names):
        raise ValueError(f"--set names a parameter twice: {names}")
    return [dict(zip(names, combo)) for combo in itertools.product(*[v for _, v in sets])]


def _split(point: dict) -> tuple[dict, dict]:
    """A grid point's static settings (EnvConfig fields) and its machine overrides."""
    static = {k: v for k, v in point.items() if k in STATIC_SWEEPABLE}
    return static, {k: v for k, v in point.items() if k not in static}


def _folder(trace) -> str:
    """The name of the folder a trace was read from ("" for one made in memory)."""
    return Path(trace.path).parent.name if trace.path else ""


def sweep(
    spec: ec.ControllerSpec,
    traces,
    points: list[dict],
    opts: replay.ReplayOptions,
    chunk: int = 0,
) -> list[dict]:
    """Rows of (grid point, trace) metrics with the constraint checks.

    Every line (grid point x trace, each warm-up included) runs in one compiled
    program, one line after another.

    Args:
        spec: the controller.
        traces: :class:`packline.traces.Trace` objects.
        points: grid points (:func:`grid`), each a dict of overrides.
        opts: replay options (tick, seed, the warm-up where a point does not set it,
            progress); the delays are the controller's unless a point sets them.
        chunk: lines per compiled call (0: all in one call).

    Raises:
        ValueError: a profile shorter than a line.
        RuntimeError: a replay that lost track of a product (an internal error).
    """
    over = replay.controller_overrides(spec, opts)
    cfg, base, capacity = replay.replay_setup(traces, over, opts.dt, opts.warmup_s)
    cfg = dataclasses.replace(cfg, warmup_array=True)  # every phase in one program
    lines, meta = [], []
    for point in points:
        static, machine = _split(point)
        warmup = static.get("warmup_s", opts.warmup_s)
        steps = dataclasses.replace(cfg, warmup_s=warmup).warmup_steps  # the config's rule
        machine = {**base, **machine, "warmup_steps": steps}
        for trace in traces:
            params = replay.trace_params(trace, cfg, capacity, **machine)
            lines.append((params, ts.replay_steps(trace.times_s, params.cfg)))
            meta.append((point, trace, float(params.a_max)))
    longest = max(n for _, n in lines)
    if spec.steps is not None and spec.steps < longest:
        raise ValueError(f"{spec.name} holds {spec.steps} control steps; a line needs {longest}")
    sweeper = replay.make_sweeper(spec.make)
    size = len(lines) if chunk <= 0 else min(chunk, len(lines))
    metrics = replay.run_lines(sweeper, lines, size, opts.seed, opts.progress)
    rows = []
    for (point, trace, a_max), m in zip(meta, metrics):
        replay.check_replayed(trace.name, m["products_detected"], len(trace))
        row = dict(point, controller=spec.name, name=trace.name, folder=_folder(trace), **m)
        row.update(tables.constraint_checks(row, a_max))
        rows.append(row)
    return rows


def point_summaries(rows: list[dict], points: list[dict]) -> list[dict]:
    """Per grid point: its overrides and the totals over its traces."""
    out = []
    for point in points:
        mine = [r for r in rows if all(r[k] == v for k, v in point.items())]
        s = tables.summarise(mine)
        out.append(
            dict(
                point,
                products_lost=s["products_lost_total"],
                lost_partial_boxes=sum(r["lost_partial_boxes"] for r in mine),
                traces_with_partial=len(mine) - s["no_partial_boxes_count"],
                lost_empty_boxes=sum(r["lost_empty_boxes"] for r in mine),
                performance_ok=s["performance_ok_count"],
                mean_abs_accel=s["mean_abs_accel"]["mean"],
                accel_ok=s["accel_ok_count"],
                constraints_met=sum(r["constraints_met"] for r in mine),
                traces=len(mine),
            )
        )
    return out


def box_phases(sets: list[tuple[str, list[float]]]) -> bool:
    """Whether a grid is one machine over box phases: several warm-ups, else one value each."""
    warmups = [v for n, v in sets if n == "warmup_s"]
    others_fixed = all(len(v) == 1 for n, v in sets if n != "warmup_s")
    return bool(warmups) and len(warmups[0]) > 1 and others_fixed


def by_folder(rows: list[dict], names: list[str], points: list[dict], phases: bool):
    """Column names and summary points for one line per (folder, grid point).

    For a box-phase sweep (``phases``) a folder's warm-ups are added up into one
    line per folder.
    """
    folders = list(dict.fromkeys(r["folder"] for r in rows))
    if phases:
        return ["folder"], [{"folder": f} for f in folders]
    return ["folder", *names], [{"folder": f, **p} for f in folders for p in points]


SUMMARY_COLUMNS = (
    ("products_lost", "lost"),
    ("lost_partial_boxes", "partial"),
    ("traces_with_partial", "on traces"),
    ("lost_empty_boxes", "empty"),
    ("performance_ok", ">=99.8%"),
    ("mean_abs_accel", "mean|a|e-3"),
    ("accel_ok", "max|a|ok"),
    ("constraints_met", "all met"),
)


def _cells(s: dict) -> list[str]:
    n = s["traces"]
    cells = []
    for key, _ in SUMMARY_COLUMNS:
        v = s[key]
        if key == "mean_abs_accel":
            cells.append(f"{1000.0 * v:.2f}")
        elif key in ("performance_ok", "accel_ok", "constraints_met", "traces_with_partial"):
            cells.append(f"{v}/{n}")
        else:
            cells.append(str(v))
    return cells


def format_sweep(
    summaries: list[dict], names: list[str], title: str, total: dict | None = None
) -> str:
    """One line per grid point: swept values, totals, and counts of traces.

    ``total`` (a summary of all rows, for a box-phase sweep: one machine over
    several warm-ups) adds a last line.
    """
    head = [*names, *[label for _, label in SUMMARY_COLUMNS]]
    key = lambda v: v if isinstance(v, str) else f"{v:g}"  # noqa: E731
    lines = [[*[key(s[k]) for k in names], *_cells(s)] for s in summaries]
    if total is not None:
        lines.append(["all", *[""] * (len(names) - 1), *_cells(total)])
    return "\n".join([title, *tables.aligned(head, lines)])


def format_blocks(
    blocks: dict[str, list[dict]], names: list[str], title: str, totals: dict | None = None
) -> str:
    """One line per grid point (or trace) and a column block per controller.

    Args:
        blocks: controller name -> its summaries (:func:`point_summaries`), all of
            the same points in the same order.
        names: the columns that name a point (swept parameters, folder or trace).
        title: first line.
        totals: controller name -> a summary of all its rows, for a last line.

    Returns:
        The title, a line naming each block over its columns, the header and the
        lines; blocks are set apart by ``|``.
    """
    labels = [label for _, label in SUMMARY_COLUMNS]
    head = list(names)
    for _ in blocks:
        head += ["|", *labels]
    key = lambda v: v if isinstance(v, str) else f"{v:g}"  # noqa: E731
    first = next(iter(blocks.values()))
    lines = []
    for i, s in enumerate(first):
        lines.append([key(s[k]) for k in names])
        for summaries in blocks.values():
            lines[-1] += ["|", *_cells(summaries[i])]
    if totals is not None:
        lines.append(["all", *[""] * (len(names) - 1)])
        for name in blocks:
            lines[-1] += ["|", *_cells(totals[name])]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    over, col = "", len(names)
    for name in blocks:  # each name starts right after its block's "|"
        start = sum(widths[:col]) + 2 * col + 3
        over = over.ljust(start) + name
        col += 1 + len(labels)
    return "\n".join([title, over, *tables.aligned(head, lines)])


def sweep_plot(blocks: dict[str, list[dict]], name: str, title: str, path: Path) -> Path:
    """Lost products and partly filled boxes of each controller against one swept
    parameter (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for ctrl, summaries in blocks.items():
        x = [s[name] for s in summaries]  # folder names (--by-folder) plot as categories
        pre = f"{ctrl}: " if len(blocks) > 1 else ""
        ax.plot(x, [s["products_lost"] for s in summaries], "o-", label=f"{pre}lost products")
        ax.plot(
            x,
            [s["lost_partial_boxes"] for s in summaries],
            "s--",
            label=f"{pre}partly filled boxes",
        )
    ax.set_xlabel(name)
    ax.set_ylabel(f"total over {next(iter(blocks.values()))[0]['traces']} traces")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.sweeps", description=__doc__.split("\n")[0])
    p.add_argument(
        "--controller",
        nargs="+",
        default=["baseline"],
        metavar="CONTROLLER",
        help="one or more, as eval.run takes them, e.g. rl baseline counterff; each is run on "
        "the same traces and grid and gets a column block (default baseline)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=V1,V2,...",
        help="a machine parameter and its values (repeat for a grid), e.g. delta_s=0,2,4,8; "
        "without it, one line per trace of the machine as it is",
    )
    p.add_argument("--trace", nargs="+", metavar="FILE", help="CSV traces (default: validation)")
    add_suite_arg(p)
    add_machine_arg(p)
    p.add_argument("--dt", type=float, default=0.05, help="simulation tick [s] (default 0.05)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (jitter, warm-up)")
    p.add_argument(
        "--warmup",
        type=float,
        default=None,
        help=f"warm-up [s], as eval.run (default {EnvConfig.warmup_s:g}; to sweep it, "
        "--set warmup_s=...)",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="lines per compiled call (default 0: every line in one batch; a smaller "
        "figure bounds the memory of a large grid)",
    )
    p.add_argument(
        "--by-folder",
        action="store_true",
        help="one line per folder of the traces (and grid point; a box-phase sweep adds "
        "each folder's phases up)",
    )
    p.add_argument("--json", metavar="OUT", help="write {rows, points} as JSON")
    p.add_argument("--plot", metavar="PNG", help="lost products and boxes against the first --set")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _grid_of(
    set_args: list[str], warmup: float | None, by_folder: bool, plot: bool, chunk: int
) -> tuple[list, list[dict], float]:
    """The checked ``--set`` values, their grid (one empty point without ``--set``) and
    the warm-up of the points that do not sweep it."""
    if chunk < 0:
        raise ValueError(f"--chunk must be >= 0 (0: every line in one batch), got {chunk}")
    sets = [parse_set(s) for s in set_args]
    swept_warmup = any(n == "warmup_s" for n, _ in sets)
    if swept_warmup and warmup is not None:
        raise ValueError("give the warm-up by --warmup or by --set warmup_s, not both")
    if by_folder and plot and not box_phases(sets):
        raise ValueError(
            "--plot with --by-folder draws a box-phase sweep only (--set warmup_s=...)"
        )
    if plot and not sets:
        raise ValueError("--plot draws against the first --set: give one")
    return sets, grid(sets), EnvConfig.warmup_s if warmup is None else warmup


def _specs(names: list[str], machine: str = "reference") -> list[ec.ControllerSpec]:
    specs = [ec.parse(c, machine) for c in names]
    labels = [s.name for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--controller names a controller twice: {labels}")
    return specs


def _view(rows: list[dict], sets: list, points: list[dict], folders: bool):
    """The columns and points of the table's lines, and whether a total line is due."""
    names = [n for n, _ in sets]
    if not sets:  # the machine as it is: a line per trace (or folder) and the total
        key = "folder" if folders else "name"
        return [key], [{key: v} for v in dict.fromkeys(r[key] for r in rows)], True
    phases = box_phases(sets)
    if folders:
        names, points = by_folder(rows, names, points, phases)
    return names, points, phases


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        sets, points, warmup = _grid_of(
            args.set or [], args.warmup, args.by_folder, bool(args.plot), args.chunk
        )
        specs = _specs(args.controller, args.machine)
        traces = replay.load_traces(args.trace, args.suite, args.machine)
        opts = replay.ReplayOptions(
            dt=args.dt,
            seed=args.seed,
            warmup_s=warmup,
            progress=not args.no_progress,
            machine=args.machine,
        )
        rows = {s.name: sweep(s, traces, points, opts, args.chunk) for s in specs}
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    every = [r for rs in rows.values() for r in rs]
    names, view, with_total = _view(every, sets, points, args.by_folder)
    # A box-phase sweep or a sweep without --set adds its lines up (the empty point
    # matches every row).
    blocks = {n: point_summaries(rs, view) for n, rs in rows.items()}
    totals = {n: point_summaries(rs, [{}])[0] for n, rs in rows.items()} if with_total else None
    warm = "swept" if any(n == "warmup_s" for n, _ in sets) else f"{warmup:g} s"
    title = f"{' | '.join(rows)}  dt={args.dt:g} s  seed={args.seed}  warm-up={warm}"
    title += f"  ({len(next(iter(rows.values())))} lines each)" if len(rows) > 1 else ""
    title += f"  ({len(every)} lines)" if len(rows) == 1 else ""
    if len(rows) == 1:
        name = next(iter(rows))
        print(format_sweep(blocks[name], names, title, totals and totals[name]))
    else:
        print(format_blocks(blocks, names, title, totals))
    if args.json:
        write_json(Path(args.json), every, blocks, totals)
    if args.plot:
        sweep_plot(blocks, names[0], title, Path(args.plot))
    return 0


def write_json(path: Path, rows: list[dict], blocks: dict, totals: dict | None) -> None:
    """``{controllers, rows, points[, total, totals]}``; each point names its controller.

    ``total`` (one controller's) is kept for a single controller, as before.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    points = [dict(s, controller=n) for n, ss in blocks.items() for s in ss]
    doc = {"controllers": list(blocks), "rows": rows, "points": points}
    if totals is not None:
        doc["totals"] = [dict(t, controller=n) for n, t in totals.items()]
        if len(totals) == 1:
            doc["total"] = next(iter(totals.values()))
    path.write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    sys.exit(main())
