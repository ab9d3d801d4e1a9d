#!/usr/bin/env bash
# Every table that cites the shipped reference policy, re-made after a re-ship of
# packline/data/policies/ppo_default.msgpack (issue 40's final retrain, 2026-12-25):
# make_tables.sh's policy rows, the seeds' rows of docs/results.md, issue 40's fronts
# (all presets and the MPC's one-phase front), the commissioning run and the golden
# file. The searched bound is not searched again (make_tables.sh: about 80 min on 2
# cores): its files are what the search found, and the compare tables set the new
# policy against them. About 25 min on 2 cores, most of it the MPC's front when its
# rows are not in runs/front_cache. Usage: bash results/reship_default.sh
set -euo pipefail
cd "$(dirname "$0")/.."
RL=packline/data/policies/ppo_default.msgpack
OUT=results
source results/table_helpers.sh  # run NAME ARGS..., phases NAME ARGS...
run validation_rl --controller "rl:$RL" --plot "$OUT/plots"
phases phases_rl --controller "rl:$RL"
phases phases_rl_warmup_seed1 --controller "rl:$RL" --seed 1
phases phases_rl_warmup_seed2 --controller "rl:$RL" --seed 2
run stoppages_rl --controller "rl:$RL" --suite stoppages
# Issue 27's unseen set (results/stops_study.sh's seed), the shipped file beside the
# recipe's seed 1 (runs/w10_s1, when it is there) and counterff.
python -m packline.tracegen --generator 20261217 --out runs/unseen_validation_kind
SEED1=(); [ -f runs/w10_s1/policy.msgpack ] && SEED1=(rl:runs/w10_s1/policy.msgpack)
phases phases_rl_unseen27 --controller "rl:$RL" "${SEED1[@]}" counterff \
    --trace runs/unseen_validation_kind/*.csv
python -m eval.compare "$OUT/validation_bound.json" "$OUT/validation_rl.json" \
    "$OUT/validation_counterff.json" "$OUT/validation_oracle.json" "$OUT/validation_baseline.json" \
    --json "$OUT/compare_validation.json" | tee "$OUT/compare_validation.txt"
python -m eval.compare "$OUT/stoppages_bound_g32.json" "$OUT/stoppages_rl.json" \
    "$OUT/stoppages_counterff.json" "$OUT/stoppages_baseline.json" | tee "$OUT/compare_stoppages.txt"
# The paper's figure wants the bound's profile of scenario_7 (make_tables.sh keeps every
# trace's in runs/bound_log; searched again here for that trace alone when missing).
[ -f runs/bound_log/scenario_7.profile.csv ] || python -m eval.run --no-progress \
    --controller bound --trace packline/data/validation/scenario_7.csv --log runs/bound_log \
    > /dev/null
python -m eval.plots scenario_7 --no-progress --out "$OUT/plots/figure_scenario_7.png" \
    --controller "rl:$RL" baseline counterff profile:runs/bound_log/scenario_7.profile.csv
python -m eval.sweeps --no-progress --controller "rl:$RL" counterff baseline \
    --json "$OUT/sweep_three.json" | tee "$OUT/sweep_three.txt"
bash results/tables_md.sh
# Issue 40: the fronts (each policy's cached rows are keyed by its file's digest).
python results/make_fronts.py
python results/make_fronts.py --controller mpc counterff:fb counterff rl --warmups 60 --tag w60
python -m eval.commission --policy "$RL" --suite validation --against "$OUT/validation_rl.json" \
    | tee "$OUT/commission_validation.txt"
python tests/data/make_golden.py --metrics  # the policy's replays; the env state's bits stay
