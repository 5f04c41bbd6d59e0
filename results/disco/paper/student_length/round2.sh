#!/bin/bash
# Round 2 of consolidation on switch_on (seed 0): the round-1 student (the pipeline's, 2,000
# updates) steered by DynaGuide with the pipeline's teacher settings becomes the teacher; a
# student from the base on its strict successes, 2,000 updates; evaluated unguided, seed 1000, 100.
set -ex
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
B=./disco-v30
task=switch_on
$B collect --policy paper/student/$task/seed0 --guide paper/dynamics --examples paper/play --task $task \
  --episodes 200 --seed 0 --horizon 400 --parallel-envs 50 --early-stop none --select strict \
  --after-success 8 --target-rms 0.12 --repeats 1 --other-negatives \
  --out ablate/teacher_round2/$task/seed0
$B distill --data ablate/teacher_round2/$task/seed0 --out ablate/student_round2/${task}_s0 \
  --init paper/base --steps 2000 --batch-size 64 --lr 1e-4 --checkpoint-every 500
$B eval --policy ablate/student_round2/${task}_s0 --task $task --early-stop none --seed 1000 \
  --episodes 100 --horizon 400 --parallel-envs 50 --out ablate/eval/round2_${task}_s0
