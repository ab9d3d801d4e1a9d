#!/usr/bin/env bash
# Ablations of the default training, one command each (the default otherwise), then each
# policy on the validation set (default warm-up and five box phases), as make_tables.sh.
# Usage: bash results/ablations.sh [NAME ...]   NAME in delta0 no_obs_matching history1 vision
#   no_privileged_critic
#   (about 12 min of training per ablation on 2 cores; the vision one is shipped as
#   packline/data/policies/ppo_vision.msgpack and retrained only when named)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=results
# The first four were made with the default of 2026-12-16 (no stops in training, the
# newest frame's prior, mu_partial 5, zeta 5), pinned here; no_privileged_critic (issue 27
# item 7) with today's default (results/stops_study.md, recipe G).
OLD="--stop-prob 0 --stop-max-s 8 --both-stop-prob 0 --surge-lo 0 --surge-hi 0 \
--startup-prob 0 --mu-partial 5 --zeta 5 --prior-frames 1"
declare -A FLAGS=(
    [delta0]="$OLD --delta 0"
    [no_obs_matching]="$OLD --no-obs-matching"
    [history1]="$OLD --history 1"
    [vision]="$OLD --inflow-source vision"
    [no_privileged_critic]="--no-privileged-critic"
)
NAMES=("$@")
[ ${#NAMES[@]} -gt 0 ] || NAMES=(delta0 no_obs_matching history1 no_privileged_critic)
for name in "${NAMES[@]}"; do
    [ -n "${FLAGS[$name]+x}" ] || { echo "unknown ablation $name: one of ${!FLAGS[*]}" >&2; exit 2; }
    # shellcheck disable=SC2086
    python -m train.ppo --out "runs/ablation_$name" ${FLAGS[$name]}
    policy="runs/ablation_$name/policy.msgpack"
    python -m eval.run --no-progress --controller "rl:$policy" \
        --json "$OUT/ablation_$name.json" | tee "$OUT/ablation_$name.txt"
    python -m eval.sweeps --no-progress --controller "rl:$policy" --set warmup_s=60,61,62,63,65 \
        --json "$OUT/ablation_phases_$name.json" | tee "$OUT/ablation_phases_$name.txt"
    if [ "$name" = no_privileged_critic ]; then  # issue 27 item 7: the stop and unseen sets too
        python -m packline.tracegen --generator 20261217 --out runs/unseen_validation_kind
        python -m eval.sweeps --no-progress --controller "rl:$policy" --set warmup_s=60,61,62,63,65 \
            --suite stoppages --json "$OUT/ablation_${name}_stoppages.json" \
            | tee "$OUT/ablation_${name}_stoppages.txt"
        python -m eval.sweeps --no-progress --controller "rl:$policy" --set warmup_s=60,61,62,63,65 \
            --trace runs/unseen_validation_kind/*.csv --json "$OUT/ablation_${name}_unseen.json" \
            | tee "$OUT/ablation_${name}_unseen.txt"
    fi
done
