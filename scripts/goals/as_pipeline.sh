#!/bin/bash
# Presents scripts/goals/'s runs as a `disco pipeline` directory, so `disco multitask` and
# `disco continual` run on the completion-aware teachers: ${DISCO_RUNS:-runs}/goals-pipeline
# with configs/goals.toml as its configuration, the shipped base and dynamics model, the play
# data, and teacher/TASK/seedS, student/TASK/seedS linked to every ranked (K = 4, fastest-half)
# teacher and student of runs/goals that is there. Rerun it after more have finished.
#
#   scripts/goals/as_pipeline.sh
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
runs=${DISCO_RUNS:-$repo/runs}
goals=$runs/goals
dir=$runs/goals-pipeline
mkdir -p "$dir"
cp "$repo/configs/goals.toml" "$dir/pipeline.toml"
ln -sfn "$repo/models/paper/base" "$dir/base"
ln -sfn "$repo/models/paper/dynamics" "$dir/dynamics"
ln -sfn "$goals/play" "$dir/play"
ln -sfn "$goals/progress" "$dir/progress"
for t in "$goals"/teacher/*_k4_fastest-half; do
  name=$(basename "$t"); unit=${name%_k*}; task=${unit%_s*}; seed=${unit##*_s}
  [ -f "$t/meta/disco_teacher.json" ] || continue
  mkdir -p "$dir/teacher/$task" "$dir/student/$task"
  ln -sfn "$t" "$dir/teacher/$task/seed$seed"
  [ -d "$goals/student/$name" ] && ln -sfn "$goals/student/$name" "$dir/student/$task/seed$seed"
done
echo "$dir"
