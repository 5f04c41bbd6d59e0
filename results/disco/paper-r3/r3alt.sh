#!/bin/bash
# Session 10: what a third round could use instead of DynaGuide on the round-2 student, which
# guidance makes worse (r3probe.sh). switch_on seed 0, students as the pipeline's (2,000 updates
# from the base, training seed 0), evaluated at seed 1000 (the pipeline's resets), 100 rollouts.
#  (a) self-imitation: the round-2 student's own unguided strict successes (seed 0 resets);
#  (b) round 1 + round 2 teacher data merged.
set -ex
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
B=./disco-v33
D="--init paper/base --steps 2000 --batch-size 64 --lr 1e-4 --checkpoint-every 500 --seed 0"
E="--task switch_on --early-stop none --seed 1000 --episodes 100 --horizon 400 --parallel-envs 50"
$B collect --policy paper-r2/student-r2/switch_on/seed0 --task switch_on --episodes 200 --seed 0 --horizon 400 \
  --parallel-envs 50 --early-stop none --select strict --after-success 8 --out ablate/teacher_self/switch_on/seed0
$B distill --data ablate/teacher_self/switch_on/seed0 --out ablate/student_self/switch_on_s0 $D
$B eval --policy ablate/student_self/switch_on_s0 $E --out ablate/eval/self_switch_on_s0
$B distill --data paper/teacher/switch_on/seed0,paper-r2/teacher-r2/switch_on/seed0 --out ablate/student_r12/switch_on_s0 $D
$B eval --policy ablate/student_r12/switch_on_s0 $E --out ablate/eval/r12_switch_on_s0
