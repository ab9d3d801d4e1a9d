#!/usr/bin/env bash
# Issue 27, item 5 (results/stops_study.md): four policies trained with stops and
# start-ups in their scenario mix, judged over five box phases on the validation set,
# the stop set and an unseen set of the validation kind (seven generator scenarios of
# the validation set's lengths, seed 20261217, fixed before any training and never
# selected on), against the shipped policy and counterff. About 60 min of training and
# 10 of sweeps on 2 cores (each sweep one batched call since 2026-12-18). Usage: bash results/stops_study.sh
set -euo pipefail
cd "$(dirname "$0")/.."
UNSEEN=runs/unseen_validation_kind
OUT=results
MIX=(--stop-max-s 20 --both-stop-prob 0.25 --surge-lo 1.2 --surge-hi 1.5 --startup-prob 0.1)
python -m packline.tracegen --generator 20261217 --out "$UNSEEN"
train() {  # run folder, then train.ppo arguments
    local run=$1; shift
    [ -f "$run/policy.msgpack" ] || python -m train.ppo --out "$run" --no-progress "$@"
}
# The runs of 2026-12-17/18 were made with the default of then (mu_partial 5, zeta 5, the
# newest frame's prior), pinned here; a later flag wins.
OLD=(--mu-partial 5 --zeta 5 --prior-frames 1)
train runs/stops_a "${OLD[@]}" --stop-prob 0.15 "${MIX[@]}"
train runs/stops_b "${OLD[@]}" --stop-prob 0.25 "${MIX[@]}" --mu-partial 20
sweep() {  # name, then eval.sweeps arguments
    local name=$1; shift
    python -m eval.sweeps --no-progress --set warmup_s=60,61,62,63,65 "$@" \
        --json "$OUT/stops_study_$name.json" | tee "$OUT/stops_study_$name.txt"
}
A=rl:runs/stops_a/policy.msgpack
B=rl:runs/stops_b/policy.msgpack
SHIPPED=rl:packline/data/policies/ppo_default.msgpack
sweep validation --controller "$A"
sweep stoppages --controller "$A" "$SHIPPED" counterff --suite stoppages
sweep unseen --controller "$A" "$SHIPPED" counterff --trace "$UNSEEN"/*.csv
sweep b_validation --controller "$B"
sweep b_stoppages --controller "$B" --suite stoppages
sweep b_unseen --controller "$B" --trace "$UNSEEN"/*.csv
# 2026-12-18: between A and B, B with a dearer speed change, and that with the hinge on
# the acceleration limit (results/stops_study.md).
train runs/stops_c "${OLD[@]}" --stop-prob 0.25 "${MIX[@]}" --mu-partial 10
train runs/stops_d "${OLD[@]}" --stop-prob 0.25 "${MIX[@]}" --mu-partial 20 --zeta 10
train runs/stops_f "${OLD[@]}" --stop-prob 0.25 "${MIX[@]}" --mu-partial 20 --zeta 10 --mu-accel 200
for run in c d f; do
    P=rl:runs/stops_$run/policy.msgpack
    sweep ${run}_validation --controller "$P"
    sweep ${run}_stoppages --controller "$P" --suite stoppages
    sweep ${run}_unseen --controller "$P" --trace "$UNSEEN"/*.csv
done
# 2026-12-22: the prior averaged over the newest frames (--prior-frames), and the recipe
# that became the default (G; results/stops_study.md, last section). D2 is D again with
# today's trainer, the baseline of the comparison.
MIX25=(--stop-prob 0.25 "${MIX[@]}")
train runs/stops_d2 "${MIX25[@]}" --mu-partial 20 --zeta 10 --prior-frames 1
train runs/stops_e5 "${MIX25[@]}" --mu-partial 20 --zeta 10 --prior-frames 5
train runs/stops_e10 "${MIX25[@]}" --mu-partial 20 --zeta 10 --prior-frames 10
train runs/stops_g "${MIX25[@]}" --mu-partial 15 --zeta 10 --prior-frames 5
train runs/stops_h "${MIX25[@]}" --mu-partial 20 --zeta 12 --prior-frames 5
for run in d2 e5 e10 g h; do
    P=rl:runs/stops_$run/policy.msgpack
    sweep ${run}_validation --controller "$P"
    sweep ${run}_stoppages --controller "$P" --suite stoppages
    sweep ${run}_unseen --controller "$P" --trace "$UNSEEN"/*.csv
done
