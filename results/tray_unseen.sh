#!/usr/bin/env bash
# tray's shipped policy against counterff and the baseline on 14 unseen traces of each
# kind (results/machines.md, "tray re-shipped"): seeds 3941, 3942 (validation kind) and
# 3951, 3952 (stop kind), written down on 2026-12-24 after mu_partial 60 was chosen and
# before any policy ran on them; never trained on. Five box phases, 70 runs each.
# Usage: bash results/tray_unseen.sh [EXTRA_CONTROLLER ...]   (about 3 min on 2 cores)
exec bash "$(dirname "$0")/machine_unseen.sh" tray 3941 3942 3951 3952 "$@"
