#!/bin/bash
# Every completion-aware teacher of issue 30's table, switch_on's seeds first: the four
# research tasks × seeds 0–3, K = 4 candidates, fastest-half selection
# (scripts/goals/ranked_teacher.sh each; finished steps are skipped, so a rerun resumes).
set -euo pipefail
here=$(dirname "$0")
for unit in switch_on:0 switch_on:1 switch_on:2 switch_on:3 \
            drawer_close:0 door_left:0 button_on:0 \
            drawer_close:1 door_left:1 button_on:1 \
            drawer_close:2 door_left:2 button_on:2 \
            drawer_close:3 door_left:3 button_on:3; do
  "$here/ranked_teacher.sh" "${unit%:*}" "${unit#*:}" "${K:-4}" "${SELECT:-fastest-half}"
done
