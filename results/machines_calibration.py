"""machine.md's four calibration checks ("What the simulator must show") on each machine.

    python results/machines_calibration.py [--machine NAME ...] [--out results/machines_calibration.json]

Per machine, with its own numbers: (1) steady inflow (3 % jitter) at 120, 127.5 and
135 per lane with a constant 0.998 x matched speed, 600 s, seeds 0-2; (2) counterff
at the machine's delays on its validation-kind set; (3) the constant nominal speed and
(4) the baseline (no planned delay) on the same set. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from eval import controller_specs as ec
from eval import replay
from packline import env
from packline import scenarios as sc
from packline.config import machine_config, matched_speed
from packline.machine import load_machine

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.packline.helpers import run, summary  # noqa: E402


def steady(machine: str, rate: float, seeds=(0, 1, 2)) -> list[dict]:
    cfg = machine_config(machine)
    p = env.make_params(cfg, sc.steady_scenario(rate, 0.03, cfg), machine=machine)
    v = 0.998 * float(matched_speed(cfg.n_lanes * rate / 60.0, p))
    return [summary(run(p, jax.random.PRNGKey(s), "constant", 600, v)) for s in seeds]


def suite(machine: str, controller: str) -> list[dict]:
    traces = replay.load_traces(None, "validation", machine)
    opts = replay.ReplayOptions(batch=True, machine=machine)
    return replay.evaluate(ec.parse(controller, machine), traces, opts).rows


def checks(machine: str) -> dict:
    out: dict = {"machine": machine, "steady": {}}
    ok_steady = True
    for rate in (120.0, 127.5, 135.0):
        runs = steady(machine, rate)
        perf = [r["performance_pct"] for r in runs]
        partial = sum(r["lost_partial_boxes"] + r["lost_empty_boxes"] for r in runs)
        good = np.mean(perf) >= 99.8 and min(perf) >= 99.75 and partial == 0
        ok_steady &= bool(good)
        out["steady"][str(rate)] = dict(performance_pct=perf, unfilled=partial, ok=bool(good))
    out["check1_steady"] = ok_steady
    rows = {c: suite(machine, c) for c in ("counterff", "constant", "baseline")}
    cff = rows["counterff"]
    met = [r["performance_pct"] >= 99.8 and r["lost_partial_boxes"] == 0 for r in cff]
    out["check2_counterff"] = dict(met=int(sum(met)), ok=sum(met) >= 5)
    part = [r["lost_partial_boxes"] for r in rows["constant"]]
    out["check3_constant"] = dict(partial=part, ok=sum(p > 0 for p in part) >= 5)
    b = rows["baseline"]
    bp = [r["lost_partial_boxes"] for r in b]
    perf = [r["performance_pct"] for r in b]
    acc = [r["max_abs_accel"] for r in b]
    a_max = load_machine(machine).a_max
    ok4 = max(bp) <= 3 and sum(x < 99.8 for x in perf) >= 5 and sum(a > a_max for a in acc) >= 5
    out["check4_baseline"] = dict(partial=bp, performance_pct=perf, max_abs_accel=acc, ok=ok4)
    out["tables"] = {
        c: dict(
            lost=int(sum(r["products_lost"] for r in rs)),
            partial=int(sum(r["lost_partial_boxes"] for r in rs)),
            all_met=int(sum(r["constraints_met"] for r in rs)),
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
