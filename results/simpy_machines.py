"""The SimPy reference model against the JAX line on each machine (issue 39, item 3).

    python results/simpy_machines.py [--machine NAME ...] [--controller C ...]
        [--logs runs/simpy_machines] [--out results/simpy_machines.md]

Per machine and controller: ``python -m eval.run --machine M --controller C --log
DIR`` on the machine's validation-kind set (the reference's recorded-style
validation set; tray's, wide's and tall's of the generator's kind, under
``packline/data/machines/NAME/validation/``), then :func:`eval.peers.simpy_line.cross_check`
replays each run log open-loop on the SimPy model of the same machine file. The
tolerance is the reference's: packed products within 1 %, empty, partly filled and
full boxes out within 2 each. Writes a Markdown table and the rows as JSON (the
``.json`` beside ``--out``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import subprocess
import sys
import time
from pathlib import Path

from eval import run as er
from eval.peers import simpy_line as sl

MACHINES = ("reference", "tray", "wide", "tall")
CONTROLLERS = ("baseline", "counterff")
COUNTERS = (
    ("products_packed", "packed"),
    ("products_lost", "lost"),
    ("lost_empty_boxes", "empty"),
    ("lost_partial_boxes", "partly"),
    ("full_boxes_out", "full"),
    ("places_invalidated", "invalidated"),
)


def jax_logs(machine: str, controller: str, folder: Path) -> float:
    """Write the JAX line's run logs of ``machine``'s validation-kind set; wall seconds."""
    argv = ["--machine", machine, "--controller", controller, "--log", str(folder)]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = er.main([*argv, "--no-progress", "--repeats", "0"])
    if rc != 0:
        raise RuntimeError(f"eval.run {' '.join(argv)} exited {rc}")
    return time.perf_counter() - t0


def _cell(row: dict, key: str) -> str:
    j, s = row["jax"][key], row["simpy"][key]
    return f"{j} / {s}" if j == s else f"{j} / {s} ({s - j:+d})"


def trace_table(rows: list[dict]) -> list[str]:
    """One Markdown table: per trace, JAX / SimPy of each counter and the verdict."""
    head = "| trace | " + " | ".join(label for _, label in COUNTERS) + " | packed diff | verdict |"
    out = [head, "|" + "---|" * (len(COUNTERS) + 3)]
    for r in rows:
        packed = r["jax"]["products_packed"]
        pct = 100.0 * r["diff"]["products_packed"] / packed if packed else 0.0
        verdict = "pass" if r["passed"] else "FAIL (" + ", ".join(r["failures"]) + ")"
        cells = " | ".join(_cell(r, k) for k, _ in COUNTERS)
        out.append(f"| {r['name']} | {cells} | {pct:+.2f} % | {verdict} |")
    return out


def summary_line(machine: str, controller: str, rows: list[dict]) -> str:
    """One row of the summary table: traces within tolerance and the largest differences."""
    n_ok = sum(r["passed"] for r in rows)
    pct = max(
        abs(100.0 * r["diff"]["products_packed"] / max(r["jax"]["products_packed"], 1))
        for r in rows
    )
    boxes = max(abs(r["diff"][k]) for r in rows for k in ("lost_empty_boxes", "lost_partial_boxes"))
    full = max(abs(r["diff"]["full_boxes_out"]) for r in rows)
    jax = sum(r["jax"]["products_packed"] for r in rows)
    ours = sum(r["simpy"]["products_packed"] for r in rows)
    return (
        f"| {machine} | {controller} | {n_ok}/{len(rows)} | {jax} / {ours} | {pct:.2f} % "
        f"| {boxes} | {full} |"
    )


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True)
        return out.stdout.decode().strip() or "?"
    except OSError:
        return "?"


def report(results: dict, seconds: dict) -> str:
    """The Markdown document of every (machine, controller)'s rows."""
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# The SimPy reference model against the JAX line, per machine",
        "",
        f"Made by `python results/simpy_machines.py` on {when}, at commit {_commit()} "
        "(the working tree's SimPy model), on the 2-core CPU machine. Per machine and "
        "controller: `python -m eval.run --machine M --controller C --log DIR --repeats 0` "
        "on the machine's validation-kind set (the reference's: its recorded-style "
        "validation set; tray's, wide's and tall's: of the generator's kind, "
        "`packline/data/machines/NAME/validation/`), then `python -m eval.peers.simpy_line "
        "DIR` (the SimPy model of the same machine file, open-loop on the run logs). "
        "Tolerance: packed products within 1 %, empty, partly filled and full boxes out "
        "within 2 each. Cells are JAX / SimPy (SimPy - JAX).",
        "",
        "| machine | controller | traces within tolerance | packed, JAX / SimPy (all "
        "traces) | largest packed diff | largest empty or partly diff | largest full diff |",
        "|---|---|---|---|---|---|---|",
    ]
    for (machine, ctrl), rows in results.items():
        lines.append(summary_line(machine, ctrl, rows))
    for (machine, ctrl), rows in results.items():
        lines += ["", f"## {machine}, {ctrl}", ""]
        lines.append(f"JAX logs in {seconds[machine, ctrl]:.0f} s (compile included).")
        lines += ["", *trace_table(rows)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--machine", nargs="+", default=list(MACHINES))
    p.add_argument("--controller", nargs="+", default=list(CONTROLLERS))
    p.add_argument("--logs", default="runs/simpy_machines", help="run logs' folder")
    p.add_argument("--out", default="results/simpy_machines.md")
    args = p.parse_args(argv)
    results, seconds = {}, {}
    for machine in args.machine:
        for ctrl in args.controller:
            folder = Path(args.logs) / machine / ctrl
            seconds[machine, ctrl] = jax_logs(machine, ctrl, folder)
            results[machine, ctrl] = sl.cross_check(folder, machine=machine)
            n_ok = sum(r["passed"] for r in results[machine, ctrl])
            print(f"{machine} {ctrl}: {n_ok}/{len(results[machine, ctrl])} within tolerance")
    out = Path(args.out)
    out.write_text(report(results, seconds))
    rows = [dict(r, controller=c) for (_, c), rs in results.items() for r in rs]
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2))
    print(out.read_text())
    return 0 if all(r["passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
