#!/bin/bash
# Round 2 (as round2.sh) on switch_on seed 1, then drawer_close seed 0.
set -ex
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
B=./disco-v31
for ts in switch_on:1 drawer_close:0; do
  task=${ts%:*}; s=${ts#*:}
  $B collect --policy paper/student/$task/seed$s --guide paper/dynamics --examples paper/play --task $task \
    --episodes 200 --seed $s --horizon 400 --parallel-envs 50 --early-stop none --select strict \
    --after-success 8 --target-rms 0.12 --repeats 1 --other-negatives \
    --out ablate/teacher_round2/$task/seed$s
  $B distill --data ablate/teacher_round2/$task/seed$s --out ablate/student_round2/${task}_s$s \
    --init paper/base --steps 2000 --batch-size 64 --lr 1e-4 --checkpoint-every 500
  $B eval --policy ablate/student_round2/${task}_s$s --task $task --early-stop none --seed $((1000 + s)) \
    --episodes 100 --horizon 400 --parallel-envs 50 --out ablate/eval/round2_${task}_s$s
done
