#!/bin/bash
# Copies item 3's runs (scripts/goals/multitask.sh) into results/goals/multitask:
#
# - teachers/TASK_seedS.json: the summary of each ranked teacher of the hard three that the
#   multitask students were trained on (these teachers were collected again for item 3; where
#   results/goals/ranked/ holds the same unit from an earlier build, the two can differ in the
#   last digits of floating-point summation, so item 3 keeps its own);
# - cells/seedS/NAME/: every cell of `disco multitask` (NAME: a single-task student, or the
#   merged students `T1+T2+T3` and `T1+T2+T3+goal-demo`), labelled as `disco multitask`
#   labels them, so `disco report` aggregates the seeds (scripts/goals/report.sh).
#
# Paths are written relative to the checkout and the binary as `disco`, as collect.sh does.
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
runs=${DISCO_RUNS:-$repo/runs}
mt=$runs/goals-pipeline/multitask-hard3
out=$repo/results/goals/multitask
. "$(dirname "$0")/relative.sh"
mkdir -p "$out/teachers"
for seed_dir in "$mt"/seed*; do
  [ -d "$seed_dir/eval" ] || continue
  seed=${seed_dir##*/seed}
  for t in switch_on drawer_close door_left; do
    summary=$runs/goals/teacher/${t}_s${seed}_k4_fastest-half/meta/disco_teacher.json
    [ -f "$summary" ] && relative < "$summary" > "$out/teachers/${t}_seed${seed}.json"
  done
  for run in "$seed_dir"/eval/*/; do
    name=$(basename "$run")
    mkdir -p "$out/cells/seed$seed/$name"
    for cell in "$run"*.json; do
      relative < "$cell" > "$out/cells/seed$seed/$name/$(basename "$cell")"
    done
  done
done
find "$out" -name '*.json' | wc -l
