"""The shipped fronts of issue 40 (item 3): ``results/front_<set>.{txt,json,png}``.

Usage:
    python results/make_fronts.py [--controller SPEC ...] [--sets NAME ...]
        [--warmups 60,61,62,63,65] [--tag TAG]

What ``python -m eval.front --controller ... --suite S --json --plot`` gives for each
set, with every set's traces in one sweep per controller (one compiled program per
controller for all four sets: a line's result does not depend on the others, nor
on the padding of the trace capacity). The sets: the shipped validation and stop
sets, and unseen generator sets of each kind, made here by ``packline.tracegen``
with the seeds ``results/tune_engineered.py`` fixed before any run (never tuned
on). ``--tag`` names the files ``front_<set>_<tag>.*`` (a subset: the MPC). Each
controller's rows are kept in ``runs/front_cache/`` (by spec and warm-ups), so
controllers can be run in turns and the files written once all have run; the key
names the sets too.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

from eval import controller_specs as ec
from eval import front, replay, sweeps

ROOT = Path(__file__).resolve().parent.parent
UNSEEN_SEEDS = {"validation": 2026122302, "stoppages": 2026122303}  # tune_engineered's
SETS = ("validation", "stoppages", "unseen_validation", "unseen_stoppages")
CONTROLLERS = ("counterff:lp", "counterff:fb", "counterff", "baseline", "rl")


def load_set(name: str) -> list:
    """The traces of one set (an unseen set is made on first use under runs/)."""
    if not name.startswith("unseen_"):
        return replay.load_traces(None, name)
    kind = name.removeprefix("unseen_")
    folder = ROOT / "runs" / f"front_{name}"
    if not sorted(folder.glob("unseen_*.csv")):
        cmd = [sys.executable, "-m", "packline.tracegen", "--generator", str(UNSEEN_SEEDS[kind])]
        cmd += ["--kind", kind, "--out", str(folder), "--name", "unseen"]
        subprocess.run(cmd, check=True)
    return replay.load_traces(sorted(folder.glob("unseen_*.csv")))


def cache_key(controller: str, spec_name: str, warmups: str, sets) -> str:
    """The cache file's name: a policy's key holds its file's digest, so a re-shipped
    ``rl`` (or a retrained ``rl:FILE``) is run again, never read from the earlier file's."""
    key = f"{spec_name.replace('/', '_')}_{warmups}_{'+'.join(sets)}"
    if controller == "rl" or controller.startswith("rl:"):
        path = ec.shipped_policy_path() if controller == "rl" else Path(controller[3:])
        key += "_" + hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return key


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--controller", nargs="+", default=list(CONTROLLERS))
    p.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    p.add_argument("--warmups", default="60,61,62,63,65")
    p.add_argument("--tag", default="")
    args = p.parse_args(argv)
    warmups = front.parse_warmups(args.warmups)
    sets = {name: load_set(name) for name in args.sets}
    traces = [t for ts in sets.values() for t in ts]
    opts = replay.ReplayOptions(progress=False)
    points = [{"warmup_s": w} for w in warmups]
    per_set = {name: [] for name in sets}
    for c in args.controller:
        spec = ec.parse(c)
        key = cache_key(c, spec.name, args.warmups, args.sets)
        cache = ROOT / "runs" / "front_cache" / f"{key}.json"
        if cache.is_file():  # this controller's rows of an earlier run of this script
            done = json.loads(cache.read_text())
        else:
            rows = sweeps.sweep(spec, traces, points, opts)  # point-major, then trace
            done, i, n = {}, 0, len(traces)
            for name, ts in sets.items():
                mine = [rows[j * n + i + k] for j in range(len(points)) for k in range(len(ts))]
                done[name] = front.front_row(spec, mine)
                i += len(ts)
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(done))
        for name in sets:
            per_set[name].append(done[name])
        print(f"{spec.name}: done", flush=True)
    for name, rows in per_set.items():
        stem = f"front_{name}" + (f"_{args.tag}" if args.tag else "")
        title = f"{name}: {len(sets[name])} traces x warm-ups {args.warmups} s, seed 0"
        text, doms = front.report(rows, title)
        print(text)
        out = ROOT / "results" / stem
        out.with_suffix(".txt").write_text(text + "\n")
        front.write_json(out.with_suffix(".json"), rows, doms, title)
        front.plot_front(rows, title, out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
