"""The front: lost products against mean |a_B| for each controller over box phases.

Usage:
    python -m eval.front [--controller SPEC ...] [--trace FILE ... | --suite NAME]
        [--warmups 60,61,62,63,65] [--json OUT] [--plot PNG] [--seed N] [--no-progress]

Each controller (a spec as ``eval.run`` takes it; a policy file is ``rl:FILE``) runs
every trace at every warm-up (the box phase, five by default) through
:func:`eval.sweeps.sweep`, one compiled program per controller. One point per
controller: its lost products in total and its mean |a_B| over the runs, with its
unfilled boxes (empty + partly filled) and the runs meeting every constraint. Each
family's (``spec.kind``: ``rl``, ``counterff:lp``, ...) non-dominated points are its
front. With no ``--controller`` it runs the shipped presets (``counterff:lp``,
``counterff:fb``, ``mpc``), ``counterff``, the baseline and the shipped policy.

``--json`` writes ``{"rows": [{"controller", "family", "runs", "products_lost",
"unfilled_boxes", "mean_abs_accel", "all_met", "per_run": [...]}], ...}``:
``all_met`` the runs meeting every constraint, ``per_run`` each run's values (its
trace, warm-up, lost products, unfilled boxes, mean |a_B|, whether it met every
constraint), in the same order (warm-up, then trace) for every controller; and
``dominance``: :func:`dominates` of each other controller against the first policy.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from eval import controller_specs as ec
from eval import replay, sweeps
from eval.cli import add_machine_arg, add_suite_arg

DEFAULT_CONTROLLERS = ("counterff:lp", "counterff:fb", "mpc", "counterff", "baseline", "rl")
DEFAULT_WARMUPS = (60.0, 61.0, 62.0, 63.0, 65.0)
ACCEL_SLACK = 1.05  # the dominance rule: a mean |a_B| at most 5 % above the other's
BOOTSTRAP = 10_000


def front_row(spec: ec.ControllerSpec, rows: list[dict]) -> dict:
    """One controller's point and its runs (``rows``: :func:`eval.sweeps.sweep`'s)."""
    per_run = [
        dict(
            name=r["name"],
            warmup_s=r["warmup_s"],
            products_lost=r["products_lost"],
            unfilled_boxes=r["lost_partial_boxes"] + r["lost_empty_boxes"],
            mean_abs_accel=r["mean_abs_accel"],
            constraints_met=bool(r["constraints_met"]),
        )
        for r in rows
    ]
    return dict(
        controller=spec.name,
        family=spec.kind,
        runs=len(per_run),
        products_lost=sum(r["products_lost"] for r in per_run),
        unfilled_boxes=sum(r["unfilled_boxes"] for r in per_run),
        mean_abs_accel=float(np.mean([r["mean_abs_accel"] for r in per_run])),
        all_met=sum(r["constraints_met"] for r in per_run),
        per_run=per_run,
    )


def run_front(specs, traces, warmups, opts: replay.ReplayOptions) -> list[dict]:
    """:func:`front_row` of each controller over ``warmups`` x ``traces``."""
    points = [{"warmup_s": float(w)} for w in warmups]
    return [front_row(s, sweeps.sweep(s, traces, points, opts)) for s in specs]


def dominates(a: dict, b: dict, seed: int = 0) -> dict:
    """Whether row ``a`` dominates row ``b`` by the rule of ``docs/results.md``.

    ``a`` dominates ``b`` when it has no more unfilled boxes, a mean |a_B| at most
    5 % above ``b``'s, and fewer lost products by more than the 95 % interval of a
    paired bootstrap over the runs: the 2.5 % quantile of the total of ``b``'s
    lost products minus ``a``'s, runs resampled in pairs, is above 0.

    Raises:
        ValueError: the two rows are not of the same runs.
    """
    key = lambda r: [(x["name"], x["warmup_s"]) for x in r["per_run"]]  # noqa: E731
    if key(a) != key(b):
        raise ValueError(f"{a['controller']} and {b['controller']} are not of the same runs")
    diff = np.array(
        [y["products_lost"] - x["products_lost"] for x, y in zip(a["per_run"], b["per_run"])]
    )
    rng = np.random.default_rng(seed)
    totals = diff[rng.integers(0, diff.size, (BOOTSTRAP, diff.size))].sum(axis=1)
    lo, hi = (float(q) for q in np.quantile(totals, [0.025, 0.975]))
    boxes = a["unfilled_boxes"] <= b["unfilled_boxes"]
    accel = a["mean_abs_accel"] <= ACCEL_SLACK * b["mean_abs_accel"]
    return dict(
        controller=a["controller"],
        against=b["controller"],
        lost_saved=int(diff.sum()),
        lost_saved_95=[lo, hi],
        no_more_unfilled=bool(boxes),
        accel_within_5pct=bool(accel),
        dominates=bool(boxes and accel and lo > 0),
    )


def non_dominated(rows: list[dict]) -> list[dict]:
    """The rows no other row beats on both lost products and mean |a_B| (x-sorted)."""
    out = []
    for r in rows:
        beaten = any(
            o["products_lost"] <= r["products_lost"]
            and o["mean_abs_accel"] <= r["mean_abs_accel"]
            and (o["products_lost"], o["mean_abs_accel"])
            != (r["products_lost"], r["mean_abs_accel"])
            for o in rows
        )
        if not beaten:
            out.append(r)
    return sorted(out, key=lambda r: r["mean_abs_accel"])


def format_front(rows: list[dict], title: str) -> str:
    """The table: one line per controller."""
    head = ["controller", "family", "runs", "lost", "unfilled", "mean|a|e-3", "all met"]
    lines = [
        [
            r["controller"],
            r["family"],
            str(r["runs"]),
            str(r["products_lost"]),
            str(r["unfilled_boxes"]),
            f"{1000 * r['mean_abs_accel']:.2f}",
            f"{r['all_met']}/{r['runs']}",
        ]
        for r in rows
    ]
    widths = [max(len(x) for x in col) for col in zip(head, *lines)]
    fmt = "  ".join([f"{{:<{widths[0]}}}"] + [f"{{:>{w}}}" for w in widths[1:]])
    return "\n".join([title, fmt.format(*head), *[fmt.format(*ln) for ln in lines]])


def plot_front(rows: list[dict], title: str, path: Path) -> Path:
    """Lost products against mean |a_B|, each family's front, the table beside (PNG).

    Each point carries its row's number in the table (names overlap where points crowd).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, tab) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [3, 2]})
    families = list(dict.fromkeys(r["family"] for r in rows))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    number = {id(r): i + 1 for i, r in enumerate(rows)}  # each point's row of the table
    for i, fam in enumerate(families):
        mine = [r for r in rows if r["family"] == fam]
        c = colours[i % len(colours)]
        front = non_dominated(mine)
        ax.plot(
            [1000 * r["mean_abs_accel"] for r in front],
            [r["products_lost"] for r in front],
            "-",
            color=c,
            alpha=0.5,
            label=fam,
        )
        for r in mine:
            x, y = 1000 * r["mean_abs_accel"], r["products_lost"]
            bad = r["unfilled_boxes"] > 0
            ax.scatter(x, y, color=c, marker="s" if bad else "o", s=50, zorder=3)
            if r["all_met"] < r["runs"]:
                ax.scatter(x, y, facecolors="none", edgecolors="red", s=160, zorder=4)
            ax.annotate(
                str(number[id(r)]), (x, y), fontsize=7, xytext=(5, 4), textcoords="offset points"
            )
    ax.legend(fontsize=7, loc="upper left", title="family (line: its front)", title_fontsize=7)
    ax.set_xlabel("mean |a_B| over the runs, 1e-3 m/s^2")
    ax.set_ylabel(f"lost products, total over {rows[0]['runs']} runs")
    ax.set_title(title, fontsize=8)
    ax.text(
        0.99,
        0.01,
        "number: the table's row\nsquare: unfilled boxes > 0\n"
        "red ring: a constraint failed in a run",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=7,
    )
    tab.axis("off")
    cells = [
        [
            number[id(r)],
            r["controller"],
            r["products_lost"],
            r["unfilled_boxes"],
            f"{1000 * r['mean_abs_accel']:.2f}",
            f"{r['all_met']}/{r['runs']}",
        ]
        for r in rows
    ]
    labels = ["#", "controller", "lost", "unfilled", "mean|a|e-3", "all met"]
    t = tab.table(cellText=cells, colLabels=labels, loc="center")
    t.auto_set_font_size(False)
    t.set_fontsize(7)
    t.auto_set_column_width(list(range(len(labels))))  # a policy's path fits its cell
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def report(rows: list[dict], title: str) -> tuple[str, list[dict]]:
    """The table and a line per controller against the first policy (:func:`dominates`).

    Returns:
        (text, dominance): the text, and :func:`dominates` of each other row against
        the first row of the ``rl`` family (none without one).
    """
    policies = [r for r in rows if r["family"] == "rl"]
    doms = [dominates(r, policies[0]) for r in rows if policies and r is not policies[0]]
    return "\n".join([format_front(rows, title)] + [format_dominance(d) for d in doms]), doms


def format_dominance(d: dict) -> str:
    """One line of :func:`dominates`' verdict: the saving, its interval, each condition."""
    lo, hi = d["lost_saved_95"]
    return (
        f"{d['controller']} against {d['against']}: {d['lost_saved']} fewer lost "
        f"(95 % [{lo:g}, {hi:g}]), no more unfilled: {d['no_more_unfilled']}, mean|a| "
        f"within 5 %: {d['accel_within_5pct']}: {'DOMINATES' if d['dominates'] else 'no'}"
    )


def write_json(path: Path, rows: list[dict], doms: list[dict], title: str) -> None:
    """``{"title", "rows", "dominance"}`` (the module docstring's schema)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"title": title, "rows": rows, "dominance": doms}, indent=2))


def parse_warmups(text: str) -> list[float]:
    """``60,61,...`` as warm-ups [s]; ValueError for a bad list."""
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--warmups {text!r} is not a list of seconds") from None
    if not out or not all(np.isfinite(out)) or len(set(out)) != len(out):
        raise ValueError(f"--warmups {text!r}: give distinct finite warm-ups")
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.front", description=__doc__.split("\n")[0])
    p.add_argument(
        "--controller",
        nargs="+",
        default=list(DEFAULT_CONTROLLERS),
        metavar="SPEC",
        help=f"controllers and policies (rl:FILE), default {' '.join(DEFAULT_CONTROLLERS)}",
    )
    p.add_argument("--trace", nargs="+", metavar="FILE", help="CSV traces (default: --suite)")
    add_suite_arg(p)
    add_machine_arg(p)
    p.add_argument(
        "--warmups",
        default=",".join(f"{w:g}" for w in DEFAULT_WARMUPS),
        help="the box phases' warm-ups [s], comma-separated (default 60,61,62,63,65)",
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (as eval.sweeps)")
    p.add_argument("--json", metavar="OUT", help="write the rows as JSON")
    p.add_argument("--plot", metavar="PNG", help="draw the front and the table")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        warmups = parse_warmups(args.warmups)
        for w in warmups:
            sweeps.parse_set(f"warmup_s={w:g}")  # whole control steps, positive
        specs = sweeps._specs(args.controller, args.machine)
        traces = replay.load_traces(args.trace, args.suite, args.machine)
        opts = replay.ReplayOptions(
            seed=args.seed, progress=not args.no_progress, machine=args.machine
        )
        rows = run_front(specs, traces, warmups, opts)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    source = "traces given" if args.trace else f"suite {args.suite}"
    title = f"{len(traces)} traces ({source}) x warm-ups {args.warmups} s, seed {args.seed}"
    text, doms = report(rows, title)
    print(text)
    if args.json:
        write_json(Path(args.json), rows, doms, title)
    if args.plot:
        plot_front(rows, title, Path(args.plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
