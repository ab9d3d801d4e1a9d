"""Issue 40, item 4: every engineered preset against every policy of the weights' front.

``python results/make_fronts.py --controller rl rl:FILE ... counterff:fb ... --tag weights``
writes ``results/front_<set>_weights.json``, whose dominance lines are against the first
policy (the shipped one) alone. This prints, for each set and each policy of those
files, whether each engineered preset dominates it by ``eval.front.dominates`` (the rule
of docs/results.md), and writes the text to ``results/front_weights_dominance.txt``.

Usage: ``python results/weights_front.py [--tag weights]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval import front

ROOT = Path(__file__).resolve().parent.parent
SETS = ("validation", "stoppages", "unseen_validation", "unseen_stoppages")
ENGINEERED = ("counterff:lp", "counterff:fb", "counterff", "mpc")


def against_each_policy(rows: list[dict]) -> list[str]:
    """A line per (policy, engineered preset): :func:`eval.front.format_dominance`."""
    lines = []
    for p in [r for r in rows if r["family"] == "rl"]:
        for a in [r for r in rows if r["family"] in ENGINEERED]:
            lines.append("  " + front.format_dominance(front.dominates(a, p)))
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tag", default="weights")
    args = p.parse_args(argv)
    out = []
    for name in SETS:
        path = ROOT / "results" / f"front_{name}_{args.tag}.json"
        if not path.is_file():
            print(f"error: {path} not found: run results/make_fronts.py --tag {args.tag}")
            return 2
        data = json.loads(path.read_text())
        out.append(data["title"])
        out += against_each_policy(data["rows"])
    text = "\n".join(out)
    print(text)
    (ROOT / "results" / f"front_{args.tag}_dominance.txt").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
