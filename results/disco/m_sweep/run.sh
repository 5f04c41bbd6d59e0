#!/usr/bin/env bash
# DynaGuide scale x M sweep on the quick pipeline's base (door_left, full episodes, 50 rollouts, seed 0).
set -e
cd "${1:-.}"
B=disco
P=runs/quick2
common="--policy $P/base --task door_left --early-stop none --episodes 50 --seed 0"
$B eval $common --label base --out m_sweep/base
for cfg in "0 1" "0 4" "1.5 4" "1.5 1" "30 1" "100 1" "300 1" "1000 1"; do
  set -- $cfg
  $B eval $common --guide $P/dynamics --examples $P/play --scale $1 --repeats $2 \
    --label "dg s$1 M$2" --out m_sweep/s$1_m$2
done
