#!/bin/bash
# Issue 31, bf16 kernels: does rounding the U-Net's convolution kernels to bf16 change what the
# policy does? Each student of item 3 (results/goals.md §4: the hard three, teacher seeds
# 0 and 1) is evaluated twice on the same 100 resets (seed 1000 + S, full episodes), once with
# f32 and once with bf16 kernels, both at --parallel-envs 1 so every chunk is a batch-1
# chunk: the bf16 run goes through the few-row bf16 product, the f32 run through the f32
# path, with the same noise. Cells land in ${DISCO_RUNS:-runs}/goals/eval-b1-{f32,bf16}/;
# scripts/bf16_cells.py pairs them episode by episode. Finished cells are skipped.
#
#   DISCO_BIN=… scripts/bf16_cells.sh
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
B=${DISCO_BIN:-$repo/target/release/disco}
cd "${DISCO_RUNS:-$repo/runs}/goals"
for seed in 0 1; do
  for task in switch_on drawer_close door_left; do
    name=${task}_s${seed}_k4_fastest-half
    for w in f32 bf16; do
      $B eval --policy "student/$name" --task "$task" --early-stop none --seed $((1000 + seed)) \
        --episodes 100 --horizon 400 --parallel-envs 1 --weights "$w" --out "eval-b1-$w/$name"
    done
  done
done
