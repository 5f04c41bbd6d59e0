#!/usr/bin/env bash
# After the paper pipeline's dynamics model: switch_on seed 0, round 1, the teacher's faster
# half (--select fastest-half) -> student (2,000 updates from the base) -> 100 rollouts at seed 1000.
set -euo pipefail
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
until [ -f paper/dynamics/checkpoints/step-00010000.json ]; do sleep 20; done
sleep 5
pkill -f "disco-v35 pipeline" || true
sleep 3
D=./disco-v36
$D collect --policy paper/base --guide paper/dynamics --examples paper/play --task switch_on \
  --episodes 200 --seed 0 --horizon 400 --parallel-envs 50 --repeats 1 --target-rms 0.12 \
  --other-negatives --select fastest-half --after-success 8 --out exp/teacher-fastest/switch_on_s0
$D distill --data exp/teacher-fastest/switch_on_s0 --init paper/base --steps 2000 --batch-size 64 \
  --lr 1e-4 --seed 0 --checkpoint-every 500 --out exp/student-fastest/switch_on_s0
$D eval --policy exp/student-fastest/switch_on_s0 --task switch_on --early-stop none --seed 1000 \
  --episodes 100 --horizon 400 --parallel-envs 50 --label student-fastest-half \
  --out exp/eval/student-fastest
echo finished
