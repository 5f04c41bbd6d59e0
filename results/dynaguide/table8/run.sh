#!/bin/bash
# Issue 5's 8-task table on the paper configuration's base (30,000 updates, To 8) and dynamics
# model (10,000 updates): base + DynaGuide at one guidance strength for every task,
# --target-rms 0.12 (tuned on seed 9: exp8/tune), the other behaviours' goals as negatives,
# M = 1, per-task alpha; 100 rollouts x 3 seeds, both early-stop rules. The base's own cells
# (same seeds, 100 rollouts) come last. Resumable: finished cells are skipped.
set -e
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
T=button_on,button_off,switch_on,switch_off,drawer_open,drawer_close,door_left,door_right
./disco-v27 eval --policy paper/base --guide paper/dynamics --examples paper/play --task $T \
  --early-stop first-motion,none --seed 0,1,2 --episodes 100 --target-rms 0.12 --repeats 1 \
  --other-negatives --label base+dynaguide --out exp8/dg8/dynaguide
./disco-v27 eval --policy paper/base --task $T --early-stop first-motion,none --seed 0,1,2 \
  --episodes 100 --label base --out exp8/dg8/base
./disco-v27 report exp8/dg8/base exp8/dg8/dynaguide --out exp8/dg8/report
