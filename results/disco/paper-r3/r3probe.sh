#!/bin/bash
# Round 3 probe (session 10): the round-2 switch_on student of seed 0, on the teacher's resets
# (seed 0, 200 rollouts as the teacher), unguided and at a weaker guidance strength.
set -ex
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
B=./disco-v33
P=paper-r2/student-r2/switch_on/seed0
G="--guide paper/dynamics --examples paper/play --repeats 1 --other-negatives"
$B eval --policy $P --task switch_on --early-stop none --seed 0 --episodes 200 --horizon 400 --parallel-envs 50 --out ablate/eval/r3probe_unguided
$B eval --policy $P --task switch_on --early-stop none --seed 0 --episodes 200 --horizon 400 --parallel-envs 50 $G --target-rms 0.06 --out ablate/eval/r3probe_rms006
$B eval --policy $P --task switch_on --early-stop none --seed 0 --episodes 200 --horizon 400 --parallel-envs 50 $G --target-rms 0.03 --out ablate/eval/r3probe_rms003
