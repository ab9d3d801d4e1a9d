#!/usr/bin/env bash
# tall's shipped policy against counterff and the baseline on 14 unseen traces of each
# kind (results/machines.md, "tall: what a profile can reach"): seeds 3961, 3962
# (validation kind) and 3971, 3972 (stop kind), written down on 2026-12-25 while the
# recipe was still being tried on tall's shipped sets, before any policy ran on them;
# never trained on. Five box phases, 70 runs each. Two candidates were judged on it, so
# the one shipped was judged again on a second set made after that choice: seeds 3963,
# 3964 and 3973, 3974 (SECOND=1; results/machines/tall_unseen_2_*).
# Usage: [SECOND=1] bash results/tall_unseen.sh [EXTRA_CONTROLLER ...]
here=$(dirname "$0")
if [ -n "${SECOND:-}" ]; then
  TAG=_2 exec bash "$here/machine_unseen.sh" tall 3963 3964 3973 3974 "$@"
fi
exec bash "$here/machine_unseen.sh" tall 3961 3962 3971 3972 "$@"
