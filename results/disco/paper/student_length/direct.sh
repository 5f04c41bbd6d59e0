#!/bin/bash
# Direct selection (strict successes whose first event is the task's) vs the pipeline's strict
# selection, same teacher rollouts (seed 0), same student schedule (2,000 updates of 64, lr 1e-4,
# from the base), evaluated unguided at the pipeline's seed 1000, 100 rollouts.
set -ex
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
B=./disco-v30
for task in switch_on; do
  $B collect --policy paper/base --guide paper/dynamics --examples paper/play --task $task \
    --episodes 200 --seed 0 --horizon 400 --parallel-envs 50 --early-stop none --select direct \
    --after-success 8 --target-rms 0.12 --repeats 1 --other-negatives \
    --out ablate/teacher_direct/$task/seed0
  $B distill --data ablate/teacher_direct/$task/seed0 --out ablate/student_direct/${task}_s0 \
    --init paper/base --steps 2000 --batch-size 64 --lr 1e-4 --checkpoint-every 500
  $B eval --policy ablate/student_direct/${task}_s0 --task $task --early-stop none --seed 1000 \
    --episodes 100 --horizon 400 --parallel-envs 50 --out ablate/eval/direct_${task}_s0
done
