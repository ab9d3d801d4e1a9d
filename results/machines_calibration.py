"""machine.md's four calibration checks ("What the simulator must show") on each machine.

    python results/machines_calibration.py [--machine NAME ...]
        [--out results/machines_calibration.json]

Per machine, with its own numbers, from the program the calibration tests run
(``tests/packline/calibration.py``, which lists the lines): (1) steady inflow at 0.998 x
matched speed; (2) counterff on its validation-kind set; (3) the constant nominal speed
and (4) the baseline on the same set. Prints a line per machine and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from eval import replay  # noqa: E402
from tests.packline.calibration import RATES, SEEDS, calibration_runs  # noqa: E402


def checks(machine: str) -> dict:
    """The four checks on ``machine`` from the tests' one compiled program."""
    m, runs = calibration_runs(machine)
    py = {c: [{k: replay.to_python(v) for k, v in r.items()} for r in rs] for c, rs in runs.items()}
    out: dict = {"machine": machine, "steady": {}}
    ok_steady = True
    for i, rate in enumerate(RATES):
        chunk = py["steady"][i * len(SEEDS) : (i + 1) * len(SEEDS)]
        perf = [r["performance_pct"] for r in chunk]
        partial = sum(r["lost_partial_boxes"] + r["lost_empty_boxes"] for r in chunk)
        good = np.mean(perf) >= 99.8 and min(perf) >= 99.75 and partial == 0
        ok_steady &= bool(good)
        out["steady"][str(rate)] = dict(performance_pct=perf, unfilled=partial, ok=bool(good))
    out["check1_steady"] = ok_steady
    rows = {c: py[c] for c in ("counterff", "constant", "baseline")}
    cff = rows["counterff"]
    met = [r["performance_pct"] >= 99.8 and r["lost_partial_boxes"] == 0 for r in cff]
    out["check2_counterff"] = dict(met=int(sum(met)), ok=sum(met) >= 5)
    part = [r["lost_partial_boxes"] for r in rows["constant"]]
    out["check3_constant"] = dict(partial=part, ok=sum(p > 0 for p in part) >= 5)
    b = rows["baseline"]
    bp = [r["lost_partial_boxes"] for r in b]
    perf = [r["performance_pct"] for r in b]
    acc = [r["max_abs_accel"] for r in b]
    ok4 = max(bp) <= 3 and sum(x < 99.8 for x in perf) >= 5 and sum(a > m.a_max for a in acc) >= 5
    out["check4_baseline"] = dict(partial=bp, performance_pct=perf, max_abs_accel=acc, ok=ok4)
    out["tables"] = {
        c: dict(
            lost=int(sum(r["products_lost"] for r in rs)),
            partial=int(sum(r["lost_partial_boxes"] for r in rs)),
        )
        for c, rs in rows.items()
    }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--machine", nargs="+", default=["reference", "tray", "wide", "tall"])
    p.add_argument("--out", default="results/machines_calibration.json")
    args = p.parse_args(argv)
    results = []
    for m in args.machine:
        r = checks(m)
        results.append(r)
        flags = [r["check1_steady"], r["check2_counterff"]["ok"], r["check3_constant"]["ok"]]
        flags.append(r["check4_baseline"]["ok"])
        print(m, " ".join("ok" if f else "FAILS" for f in flags), json.dumps(r["tables"]))
        sys.stdout.flush()
    Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
