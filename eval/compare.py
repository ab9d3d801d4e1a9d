"""Order controllers on each trace lexicographically, from their ``eval.run --json`` files.

Usage:
    python -m eval.compare RUN.json [RUN.json ...] [--json OUT]

The order of the searched bound (``eval.profile_search``): lost empty and partly filled
boxes, then lost products, then mean |a_B| (lower first); a run over a_B,max is
listed but marked. One line per trace: each controller's (boxes, lost, mean |a_B|)
and its place, so "how far is the policy from the best found" is read off.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval import tables
from packline.machine import load_machine


def rank_key(row: dict) -> tuple:
    """Boxes (empty + partly filled), then lost products, then mean |a_B|."""
    return (
        row["lost_empty_boxes"] + row["lost_partial_boxes"],
        row["products_lost"],
        row["mean_abs_accel"],
    )


def load(paths: list[str], machine: str | None = None) -> dict[str, dict[str, dict]]:
    """controller -> trace name -> row, from ``eval.run --json`` files (exit 2 if bad).

    Every run must be of one machine (``machine``'s name when given; a row without a
    machine is the reference's): runs of two machines are not ranked together.
    """
    out: dict[str, dict[str, dict]] = {}
    seen: dict[str, str] = {}
    for p in paths:
        try:
            rows = json.loads(Path(p).read_text())["scenarios"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"error: {p}: not an eval.run --json file ({err})") from None
        of = rows[0].get("machine", "reference")
        seen.setdefault(of, p)
        if machine is not None and of != machine:
            raise SystemExit(f"error: {p}: a run of machine {of!r}, not {machine!r}")
        if len(seen) > 1:
            a, b = list(seen.items())[:2]
            raise SystemExit(f"error: {b[1]} is a run of machine {b[0]!r}, {a[1]} of {a[0]!r}")
        name = rows[0]["controller"]
        if name in out:
            raise SystemExit(f"error: {p}: controller {name} given twice")
        out[name] = {r["name"]: r for r in rows}
    return out


def compare(runs: dict[str, dict[str, dict]]) -> list[dict]:
    """Per trace (those every run has): each controller's key and place (1 = best)."""
    names = [t for t in next(iter(runs.values())) if all(t in r for r in runs.values())]
    lines = []
    for t in names:
        keys = {c: rank_key(r[t]) for c, r in runs.items()}
        order = sorted(keys, key=keys.get)
        place = {c: 1 + sum(keys[o] < keys[c] for o in order) for c in keys}
        ok = {c: r[t]["accel_ok"] for c, r in runs.items()}
        lines.append(dict(name=t, keys=keys, place=place, accel_ok=ok))
    return lines


def format_compare(lines: list[dict]) -> str:
    """A line per trace: boxes/lost/mean|a|e-3 [place] per controller."""
    ctrls = list(lines[0]["keys"])
    head = ["trace", *ctrls]
    body = []
    for ln in lines:
        cells = [ln["name"]]
        for c in ctrls:
            b, lost, a = ln["keys"][c]
            mark = "" if ln["accel_ok"][c] else " a>amax"
            cells.append(f"{b}/{lost}/{1000 * a:.2f} [{ln['place'][c]}]{mark}")
        body.append(cells)
    body.append(["first on", *[str(sum(ln["place"][c] == 1 for ln in lines)) for c in ctrls]])
    title = "boxes/lost/mean|a|e-3 [place on the trace, 1 = best]"
    return "\n".join([title, *tables.aligned(head, body)])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.compare", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN.json", help="eval.run --json files")
    p.add_argument("--json", metavar="OUT", help="write the per-trace order as JSON")
    p.add_argument(
        "--machine",
        default=None,
        metavar="NAME",
        help="refuse runs of any other machine (default: all runs of one machine, whichever)",
    )
    args = p.parse_args(argv)
    try:
        name = None if args.machine is None else load_machine(args.machine).name
    except ValueError as err:  # a bad machine file
        print(f"error: {err}", file=sys.stderr)
        return 2
    lines = compare(load(args.runs, name))
    if not lines:
        print("error: the runs share no trace", file=sys.stderr)
        return 2
    print(format_compare(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(lines, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
