#!/usr/bin/env bash
# The trace sets of the shipped machines besides the reference (issue 39, item 4):
# a validation-kind and a stop-kind set of seven traces each, made by the training
# generator with seeds fixed on 2026-12-23 before any policy of these machines was
# trained (the policies train on PRNGKey(0)'s streams, never on these seeds). Never
# train on them. They are of the generator's kind (the reference's validation set is
# recorded-style), and their tables say so.
set -euo pipefail
cd "$(dirname "$0")/.."
declare -A VALIDATION_SEED=([tray]=3901 [wide]=3902 [tall]=3903)
declare -A STOP_SEED=([tray]=3911 [wide]=3912 [tall]=3913)
for m in tray wide tall; do
  out=packline/data/machines/$m
  python -m packline.tracegen --generator "${VALIDATION_SEED[$m]}" --machine "$m" \
    --kind validation --name scenario --out "$out/validation"
  python -m packline.tracegen --generator "${STOP_SEED[$m]}" --machine "$m" \
    --kind stoppages --name stoppage --out "$out/stoppages"
done
