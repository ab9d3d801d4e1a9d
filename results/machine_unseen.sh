#!/usr/bin/env bash
# A machine's shipped policy against counterff and the baseline on 14 unseen traces of
# each kind: two generator seeds of the validation kind and two of the stop kind, seeds
# written down before any policy ran on them and never trained on. Five box phases, 70
# runs per controller. Writes results/machines/NAME_unseen_{validation,stoppages}.*.
# Usage: bash results/machine_unseen.sh NAME V1 V2 S1 S2 [EXTRA_CONTROLLER ...]
# TAG=_2 bash ... writes NAME_unseen_2_* instead (a second unseen set).
# (tray: results/tray_unseen.sh; tall: results/tall_unseen.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1 v1=$2 v2=$3 s1=$4 s2=$5
shift 5
tag=${TAG:-}
out=runs/unseen_$name$tag
for s in "$v1" "$v2"; do
  python -m packline.tracegen --generator "$s" --machine "$name" --kind validation --name "v$s" --out "$out/validation"
done
for s in "$s1" "$s2"; do
  python -m packline.tracegen --generator "$s" --machine "$name" --kind stoppages --name "s$s" --out "$out/stoppages"
done
for kind in validation stoppages; do
  python -m eval.sweeps --no-progress --machine "$name" --trace "$out/$kind"/*.csv \
    --controller "rl:packline/data/policies/ppo_$name.msgpack" "$@" counterff baseline \
    --set warmup_s=60,61,62,63,65 --json "results/machines/${name}_unseen${tag}_$kind.json" \
    | tee "results/machines/${name}_unseen${tag}_$kind.txt"
done
