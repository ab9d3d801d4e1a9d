#!/usr/bin/env bash
# tray's shipped policy against counterff and the baseline on 14 unseen traces of each
# kind (results/machines.md, "tray re-shipped"): seeds 3941, 3942 (validation kind) and
# 3951, 3952 (stop kind), written down on 2026-12-24 after mu_partial 60 was chosen and
# before any policy ran on them; never trained on. Five box phases, 70 runs each.
# Usage: bash results/tray_unseen.sh [EXTRA_CONTROLLER ...]   (about 3 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
out=runs/unseen_tray
for s in 3941 3942; do
  python -m packline.tracegen --generator "$s" --machine tray --kind validation --name "v$s" --out "$out/validation"
done
for s in 3951 3952; do
  python -m packline.tracegen --generator "$s" --machine tray --kind stoppages --name "s$s" --out "$out/stoppages"
done
for kind in validation stoppages; do
  python -m eval.sweeps --no-progress --machine tray --trace "$out/$kind"/*.csv \
    --controller rl:packline/data/policies/ppo_tray.msgpack "$@" counterff baseline \
    --set warmup_s=60,61,62,63,65 --json "results/machines/tray_unseen_$kind.json" \
    | tee "results/machines/tray_unseen_$kind.txt"
done
