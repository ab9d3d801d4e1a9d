# Shared by results/make_tables.sh and results/reship_default.sh (sourced, not run):
# each writes results/NAME.{txt,json} into "$OUT".
run() {  # name, then eval.run arguments
    local name=$1; shift
    python -m eval.run --no-progress "$@" --json "$OUT/$name.json" | tee "$OUT/$name.txt"
}
phases() {  # name, then eval.sweeps arguments (five box phases)
    local name=$1; shift
    python -m eval.sweeps --no-progress "$@" --set warmup_s=60,61,62,63,65 --json "$OUT/$name.json" \
        | tee "$OUT/$name.txt"
}
