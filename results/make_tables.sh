#!/usr/bin/env bash
# Re-make every judged table of the README: each controller on the seven validation
# traces (default warm-up, then five box phases) and on the stoppage stress set.
# Usage: bash results/make_tables.sh [RL_POLICY [VISION_POLICY]]   (about 10 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
RL=${1:-packline/data/policies/ppo_default.msgpack}
VISION=${2:-packline/data/policies/ppo_vision.msgpack}
OUT=results
run() {  # name, then eval.run arguments
    local name=$1; shift
    python -m eval.run --no-progress "$@" --json "$OUT/$name.json" | tee "$OUT/$name.txt"
}
phases() {  # name, then eval.sweeps arguments
    local name=$1; shift
    python -m eval.sweeps --no-progress "$@" --set warmup_s=60,61,62,63,65 --json "$OUT/$name.json" \
        | tee "$OUT/$name.txt"
}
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
