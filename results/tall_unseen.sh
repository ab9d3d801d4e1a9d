#!/usr/bin/env bash
# tall's shipped policy against counterff and the baseline on 14 unseen traces of each
# kind (results/machines.md, "tall: what a profile can reach"): seeds 3961, 3962
# (validation kind) and 3971, 3972 (stop kind), written down on 2026-12-25 while the
# recipe was still being tried on tall's shipped sets, before any policy ran on them;
# never trained on. Five box phases, 70 runs each.
# Usage: bash results/tall_unseen.sh [EXTRA_CONTROLLER ...]
exec bash "$(dirname "$0")/machine_unseen.sh" tall 3961 3962 3971 3972 "$@"
