#!/usr/bin/env bash
# The same teacher rollouts (switch_on seed 0; session 12 ran seed 1 the same way, disco-v37) with the default strict selection -> student -> eval: the control for fastest.sh.
set -euo pipefail
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
D=./disco-v36
$D collect --policy paper/base --guide paper/dynamics --examples paper/play --task switch_on \
  --episodes 200 --seed 0 --horizon 400 --parallel-envs 50 --repeats 1 --target-rms 0.12 \
  --other-negatives --select strict --after-success 8 --out exp/teacher-strict/switch_on_s0
$D distill --data exp/teacher-strict/switch_on_s0 --init paper/base --steps 2000 --batch-size 64 \
  --lr 1e-4 --seed 0 --checkpoint-every 500 --out exp/student-strict/switch_on_s0
$D eval --policy exp/student-strict/switch_on_s0 --task switch_on --early-stop none --seed 1000 \
  --episodes 100 --horizon 400 --parallel-envs 50 --label student-strict \
  --out exp/eval/student-strict
echo finished
