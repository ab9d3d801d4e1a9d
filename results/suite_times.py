"""Per-test-file CPU and wall seconds of a pytest run, from the ``cpuplug`` records.

    PYTHONPATH=results CPUPLUG_OUT=/tmp/times.jsonl python -m pytest -p suite_cpu_plugin
    python results/suite_times.py /tmp/times.jsonl [--before OTHER.jsonl]

Prints a table, the heaviest first. CPU is the worker process's user + system time and
its finished children's (the CLIs a test starts), so it holds under other load better
than wall time does.
"""

from __future__ import annotations

import argparse
import json
import sys


def read(path: str) -> dict[str, dict]:
    out: dict[str, dict] = {}
    with open(path) as fh:
        for line in fh:
            r = json.loads(line)
            f = r["file"].split("tests/", 1)[-1]
            acc = out.setdefault(f, {"cpu": 0.0, "wall": 0.0})
            acc["cpu"] += r["cpu"]
            acc["wall"] += r["wall"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("after", help="records of the run to list")
    p.add_argument("--before", help="records of an earlier run, listed beside")
    a = p.parse_args(argv)
    after = read(a.after)
    before = read(a.before) if a.before else {}
    head = f"{'file':<52} {'cpu s':>8} {'wall s':>8}"
    print(head + (f" {'cpu s before':>13}" if before else ""))
    for f, r in sorted(after.items(), key=lambda kv: -kv[1]["cpu"]):
        extra = f" {before[f]['cpu']:>13.1f}" if f in before else (" " * 14 if before else "")
        print(f"tests/{f:<46} {r['cpu']:>8.1f} {r['wall']:>8.1f}{extra}")
    total = sum(r["cpu"] for r in after.values())
    print(f"{'total':<52} {total:>8.1f} {sum(r['wall'] for r in after.values()):>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
