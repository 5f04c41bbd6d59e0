#!/bin/bash
# Issue 30, item 3: the research's multitask table on the completion-aware teachers of seed S —
# the hard three (switch_on, drawer_close, door_left) merged and every pair with the third
# held out, each unconditioned and goal-conditioned (`--task-condition goal-demo`: the
# goal-example embedding of the task it is shown; no shuffled-condition controls, which item 3
# does not ask for), every student on every task (100 resets at seed 1000 + S, full
# episodes). `disco multitask` skips what is done; SEED may list seeds (0,1,2,3), and the
# report covers those listed. WHOLE_SET_ONLY=1: the hard three merged only, not the pairs.
#
#   scripts/goals/multitask.sh SEED
set -euo pipefail
seed=$1
repo=$(cd "$(dirname "$0")/../.." && pwd)
B=${DISCO_BIN:-$repo/target/release/disco}
dir=$("$(dirname "$0")/as_pipeline.sh")
which=()
[ -z "${WHOLE_SET_ONLY:-}" ] || which=(--whole-set-only)
$B multitask --pipeline "$dir" --seed "$seed" --tasks switch_on,drawer_close,door_left \
  --task-condition goal-demo --no-shuffled-controls --episodes 100 "${which[@]}" --out "$dir/multitask-hard3"
