#!/usr/bin/env bash
# Issue 39, item 8: each shipped machine's speed, one line and 1,024 lines, from one
# run alone on the machine (writes results/bench_machines.txt; the reference's full
# table is results/bench.txt). Per machine: one line replaying its first
# validation-kind trace with the baseline (ms per simulated s, as eval.run times it), and
# 1,024 randomised lines (the default steps), one at a time and vmapped (simulated s per wall s).
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/bench_machines.txt
{
  echo "# python results/bench_machines.sh, $(date -u +%Y-%m-%dT%H:%MZ), $(git rev-parse --short HEAD), $(nproc) cores"
  for m in reference tray wide tall; do
    python -m eval.bench --machine "$m" --line-time baseline --repeats 5
    python -m eval.bench --machine "$m" --lines 1024 --one-at-a-time --repeats 3 --no-progress
    python -m eval.bench --machine "$m" --lines 1024 --repeats 3 --no-progress
  done
} 2>&1 | grep -v -e "^WARNING" | tee "$out"
