#!/usr/bin/env bash
# Every cell of results/serving.md's tables (run from the repository root; finished cells are
# skipped). Needs the release binary, the paper play data at $PLAY (disco play --out $PLAY
# --episodes 400 --heldout 0.2 --goal-examples 20 --seed 0) for the goal examples, and a
# paper-preset policy and dynamics model at $PAPER_POLICY / $PAPER_DYN (timing only: one
# update each, `disco train policy|dynamics --preset paper --steps 1 --batch-size 8`).
set -uo pipefail
B="python3 scripts/bench_serve.py --seconds 8 --binary target/release/disco --out results/serving/cells"
STUDENT="--policy models/paper/base --task drawer_close"
TEACHER="$STUDENT --guide models/paper/dynamics --examples $PLAY --target-rms 0.12 --other-negatives --repeats 1"
PSTUDENT="--policy $PAPER_POLICY --task drawer_close"
PTEACHER="$PSTUDENT --guide $PAPER_DYN --examples $PLAY --scale 1.5 --other-negatives --repeats 1"
$B --label student-cpu --threshold 1 -- $STUDENT
$B --label teacher-cpu --threshold 1 -- $TEACHER
$B --label student-paper --threshold 1 --clients 1,8,32 -- $PSTUDENT
$B --label teacher-paper --threshold 1 --clients 1,8 -- $PTEACHER
$B --label student-cpu --threshold 0.5 -- $STUDENT
$B --label teacher-cpu --threshold 0.5 -- $TEACHER
$B --label student-cpu --client sync -- $STUDENT
$B --label teacher-cpu --client sync -- $TEACHER
$B --label student-cpu-nobatch --threshold 1 --clients 8,32,64 -- $STUDENT --max-batch 1
$B --label teacher-cpu-nobatch --threshold 1 --clients 8,32 -- $TEACHER --max-batch 1
