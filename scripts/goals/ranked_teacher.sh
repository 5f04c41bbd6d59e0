#!/bin/bash
# Completion-aware teachers (issue 30, item 1): per task and seed, the paper base steered by
# DynaGuide with the pipeline's teacher settings (200 full episodes, RMS 0.12, M = 1, the
# other behaviours' goals as negatives), each decision the best of K chunks by the progress
# model; the faster half of the strict successes kept; a student from the base (2,000
# updates of 64 at 1e-4, the student's seed = the teacher's), evaluated unguided on 100
# resets at seed 1000 + S. Every step skips what is done, so a rerun resumes.
#
#   scripts/goals/ranked_teacher.sh TASK SEED K [SELECT]
#
# Reads the shipped models/paper/{base,dynamics}; writes under ${DISCO_RUNS:-runs}/goals.
set -euo pipefail
task=$1 seed=$2 k=$3 select=${4:-fastest-half}
repo=$(cd "$(dirname "$0")/../.." && pwd)
B=${DISCO_BIN:-$repo/target/release/disco}
runs=${DISCO_RUNS:-$repo/runs}/goals
mkdir -p "$runs"
cd "$runs"
models=$repo/models/paper
# The paper play data (the shipped base and dynamics model were trained on it).
[ -f play/meta/info.json ] || $B play --out play --episodes 400 --heldout 0.2 --goal-examples 20 --seed 0
[ -n "$(ls progress/checkpoints/*.json 2>/dev/null)" ] || $B train progress --data play --out progress
name=${task}_s${seed}_k${k}_${select}
$B collect --policy "$models/base" --guide "$models/dynamics" --examples play --task "$task" \
  --episodes 200 --seed "$seed" --horizon 400 --parallel-envs 50 --early-stop none \
  --select "$select" --after-success 8 --target-rms 0.12 --repeats 1 --other-negatives \
  --progress-model progress --candidates "$k" --out "teacher/$name"
[ -f "student/$name/checkpoints/step-00002000.json" ] ||
  $B distill --data "teacher/$name" --out "student/$name" --init "$models/base" \
    --steps 2000 --batch-size 64 --lr 1e-4 --checkpoint-every 500 --seed "$seed"
$B eval --policy "student/$name" --task "$task" --early-stop none --seed $((1000 + seed)) \
  --episodes 100 --horizon 400 --parallel-envs 50 --out "eval/$name"
