#!/bin/bash
# Student length on the paper base (session 9): the paper pipeline's seed-0 teachers, students
# of 6,000 updates (cosine schedule over 6,000) checkpointed every 1,000, each checkpoint
# evaluated unguided, no early stop, 50 rollouts at the pipeline's evaluation seed 1000.
# Machine: Intel Xeon, 2 logical CPUs, no GPU; release build (disco-v29 = session 9's 1f5d64e).
set -e
cd runs   # the directory holding the paper pipeline (`disco pipeline --config configs/paper.toml --out paper`)
for task in drawer_close switch_on; do
  disco distill --data paper/teacher/$task/seed0 --out ablate/${task}_s0_6k --init paper/base \
    --steps 6000 --batch-size 64 --lr 1e-4 --checkpoint-every 1000 --seed 0
  for step in 1000 2000 3000 5000 6000; do
    disco eval --policy ablate/${task}_s0_6k/checkpoints/step-$(printf %08d $step).json --task $task \
      --early-stop none --seed 1000 --episodes 50 --horizon 400 --parallel-envs 50 \
      --out ablate/eval/${task}_s0_6k_$step
  done
done
