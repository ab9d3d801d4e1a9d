"""Per-file and per-test tables of ``suite_profile_plugin``'s JSON lines.

python results/suite_profile.py /tmp/p.jsonl [--tests N] [--heavy N]
python results/suite_profile.py AFTER.jsonl --before BEFORE.jsonl
"""

import argparse
import collections
import json

KEYS = ("cpu", "wall", "trace_s", "lower_s", "compile_s", "compiles", "hits")


def load(path: str) -> list[dict]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def per_file(rows: list[dict]) -> dict[str, dict]:
    out: dict[str, dict] = collections.defaultdict(lambda: dict.fromkeys(KEYS, 0.0))
    for r in rows:
        for k in KEYS:
            out[r["file"]][k] += r[k]
    return dict(out)


def _line(name: str, v: dict, width: int) -> str:
    return (
        f"{name[:width]:<{width}} {v['cpu']:7.1f} {v['wall']:7.1f} {v['trace_s']:6.1f}"
        f" {v['lower_s']:6.1f} {v['compile_s']:7.1f} {int(v['compiles']):6d} {int(v['hits']):5d}"
    )


def compare(before: dict[str, dict], after: dict[str, dict]) -> None:
    """CPU and compile seconds per file, before and after, the heaviest (before) first."""
    print(f"{'file':<56} {'cpu before':>10} {'cpu after':>9} {'compile before':>14} {'after':>7}")
    names = sorted(set(before) | set(after), key=lambda n: -before.get(n, {}).get("cpu", 0.0))
    zero = dict.fromkeys(KEYS, 0.0)
    for n in names:
        b, a = before.get(n, zero), after.get(n, zero)
        print(
            f"{n[:56]:<56} {b['cpu']:10.1f} {a['cpu']:9.1f} {b['compile_s']:14.1f}"
            f" {a['compile_s']:7.1f}"
        )
    tb = {k: sum(v[k] for v in before.values()) for k in KEYS}
    ta = {k: sum(v[k] for v in after.values()) for k in KEYS}
    print(
        f"{'total':<56} {tb['cpu']:10.1f} {ta['cpu']:9.1f} {tb['compile_s']:14.1f}"
        f" {ta['compile_s']:7.1f}"
    )


def heavy(rows: list[dict], n: int) -> None:
    """The compiles of a second or more by the function compiled: seconds, count and the
    files that compile it most (rows without ``heavy``, from before it was recorded, add
    nothing)."""
    secs: dict[str, float] = collections.defaultdict(float)
    count: collections.Counter = collections.Counter()
    files: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for r in rows:
        for name, s in r.get("heavy", []):
            secs[name] += s
            count[name] += 1
            files[name][r["file"].rsplit("/", 1)[-1].removesuffix(".py")] += s
    print(f"compiles of >= 1 s: {sum(count.values())}, {sum(secs.values()):.1f} s")
    print(f"{'seconds':>8} {'count':>5}  {'function':<28} files (seconds)")
    for name in sorted(secs, key=lambda k: -secs[k])[:n]:
        top = ", ".join(f"{f} {v:.0f}" for f, v in files[name].most_common(6))
        print(f"{secs[name]:8.1f} {count[name]:5d}  {name[:28]:<28} {top}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("jsonl")
    ap.add_argument("--tests", type=int, default=40, help="the N heaviest tests (CPU s)")
    ap.add_argument("--before", help="another run's JSON lines: its CPU s per file beside")
    ap.add_argument("--heavy", type=int, help="the N functions whose compiles cost the most")
    args = ap.parse_args(argv)
    rows = load(args.jsonl)
    if args.heavy:
        heavy(rows, args.heavy)
        return
    if args.before:
        compare(per_file(load(args.before)), per_file(rows))
        return
    head = "cpu s  wall s trace  lower compile  #comp  hits"
    files = per_file(rows)
    print(f"{'file':<56} {head}")
    for name, v in sorted(files.items(), key=lambda kv: -kv[1]["cpu"]):
        print(_line(name, v, 56))
    total = {k: sum(v[k] for v in files.values()) for k in KEYS}
    print(_line("total", total, 56))
    print(f"\n{'test':<90} {head}")
    for r in sorted(rows, key=lambda r: -r["cpu"])[: args.tests]:
        print(_line(r["test"], r, 90))


if __name__ == "__main__":
    main()
