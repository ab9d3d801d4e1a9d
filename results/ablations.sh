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
declare -A FLAGS=(
    [delta0]="--delta 0"
    [no_obs_matching]="--no-obs-matching"
    [history1]="--history 1"
    [vision]="--inflow-source vision"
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
