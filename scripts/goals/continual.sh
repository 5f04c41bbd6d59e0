#!/bin/bash
# Issue 30, item 4: continual consolidation of the research's four tasks on the
# completion-aware teachers of seed S, goal-conditioned (`--goal-condition`: told the goal,
# never a task ID), sequential and with balanced replay, unguided; the final checkpoint of
# every ordering on every task (100 resets). ORDERINGS=balanced (default: the 4 of a Williams
# design) or all (the 24). `disco continual` skips what is done.
#
#   scripts/goals/continual.sh SEED
set -euo pipefail
seed=$1
repo=$(cd "$(dirname "$0")/../.." && pwd)
B=${DISCO_BIN:-$repo/target/release/disco}
dir=$("$(dirname "$0")/as_pipeline.sh")
which=()
[ "${ORDERINGS:-balanced}" = all ] || which=(--balanced)
$B continual --pipeline "$dir" --seed "$seed" --tasks button_on,switch_on,drawer_close,door_left \
  --method sequential,replay --goal-condition "${which[@]}" --unguided-only --episodes 100
