#!/usr/bin/env bash
# Issue 27, item 2: the searched bound on the stop set, its generations doubled until
# no trace's place in the compare table changes; then the compare table against the
# machine's controllers and the shipped policy, so the distance to the best profile
# found is read off per trace. The bound starts from the shipped policy's,
# counterff's and oracle:6:1's profiles (the default warm-up, seed 0). Usage:
#   bash results/stops_bound.sh [GENERATIONS ...]   (default: 8 16 32)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=results
GENS=(8 16 32)
[ $# -eq 0 ] || GENS=("$@")
files=()
for g in "${GENS[@]}"; do
    f=$OUT/stoppages_bound_g$g
    if [ ! -f "$f.json" ]; then
        start=$(date +%s)
        python -m eval.run --controller "bound:$g" --suite stoppages --no-progress \
            --json "$f.json" | tee "$f.txt"
        echo "bound:$g took $(( $(date +%s) - start )) s" | tee -a "$f.txt"
    fi
    files+=("$f.json")
done
python -m eval.compare "${files[@]}" | tee "$OUT/stoppages_bound_generations.txt"
python -m eval.compare "${files[-1]}" "$OUT/stoppages_rl.json" "$OUT/stoppages_counterff.json" \
    "$OUT/stoppages_baseline.json" | tee "$OUT/compare_stoppages.txt"
