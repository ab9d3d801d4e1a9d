#!/usr/bin/env bash
# Re-make every judged table of the README: each controller on the seven validation
# traces (default warm-up, then five box phases) and on the stoppage stress set.
# Usage: bash results/make_tables.sh [RL_POLICY [VISION_POLICY]]   (about 45 min on 2 cores, the bound most of it)
set -euo pipefail
cd "$(dirname "$0")/.."
RL=${1:-packline/data/policies/ppo_default.msgpack}
VISION=${2:-packline/data/policies/ppo_vision.msgpack}
OUT=results
source results/table_helpers.sh  # run NAME ARGS..., phases NAME ARGS...
run validation_constant --controller constant
run validation_baseline --controller baseline
run validation_baseline_delta8 --controller baseline --delta 8
run validation_feedforward --controller feedforward
run validation_counterff --controller counterff
run validation_oracle --controller oracle:6:1
run validation_rl --controller "rl:$RL" --plot "$OUT/plots"
run validation_rl_vision --controller "rl:$VISION"
phases phases_baseline --controller baseline
phases phases_counterff --controller counterff
phases phases_rl --controller "rl:$RL"
phases phases_rl_vision --controller "rl:$VISION"
run stoppages_baseline --controller baseline --suite stoppages
run stoppages_counterff --controller counterff --suite stoppages
run stoppages_rl --controller "rl:$RL" --suite stoppages
# The searched bound on each validation trace (about 3-5 min a trace on 2 cores), its
# profiles in runs/bound_log (each replays exactly: --controller profile:FILE), and every
# controller of the README ordered on each trace against it.
run validation_bound --controller bound --log runs/bound_log
python -m eval.compare "$OUT/validation_bound.json" "$OUT/validation_rl.json" \
    "$OUT/validation_counterff.json" "$OUT/validation_oracle.json" "$OUT/validation_baseline.json" \
    --json "$OUT/compare_validation.json" | tee "$OUT/compare_validation.txt"
# The bound on the stop set, its generations doubled until no trace moves (about 36 min
# on 2 cores), and the compare table on it (results/compare_stoppages.txt).
bash results/stops_bound.sh 8 16 32
# The paper's figure on one trace, with the bound's profile replayed.
python -m eval.plots scenario_7 --no-progress --out "$OUT/plots/figure_scenario_7.png" \
    --controller "rl:$RL" baseline counterff profile:runs/bound_log/scenario_7.profile.csv
# Several controllers in one sweep table (a line per trace).
python -m eval.sweeps --no-progress --controller "rl:$RL" counterff baseline \
    --json "$OUT/sweep_three.json" | tee "$OUT/sweep_three.txt"
# The SimPy reference model on the run logs of three controllers.
for c in baseline counterff rl; do
    python -m eval.run --no-progress --controller "$c" --log "runs/simpy_logs/$c" > /dev/null
    python -m eval.peers.simpy_line "runs/simpy_logs/$c" || true   # exit 1: a trace out of tolerance
done | tee "$OUT/simpy_crosscheck_tables.txt"
# The tables of the README and docs, one file (every table above, as written).
bash results/tables_md.sh
