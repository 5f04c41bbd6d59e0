#!/usr/bin/env bash
# The base policy's evaluation for results/base_policy.md: 8 articulated tasks x
# {first-motion, none} x 3 seeds x 50 rollouts, then the report. Resumable: finished cells
# are skipped. Usage: scripts/eval_base_policy.sh RUN OUT [DISCO]
set -euo pipefail
run=${1:?policy run directory}
out=${2:?output directory}
disco=${3:-target/release/disco}
tasks=button_on,button_off,switch_on,switch_off,drawer_open,drawer_close,door_left,door_right
"$disco" eval --policy "$run" --task "$tasks" --early-stop first-motion,none --seed 0,1,2 \
  --episodes 50 --label base --out "$out/cells"
"$disco" report "$out/cells" --out "$out/report" --title "Base policy (cpu preset) on play data"
