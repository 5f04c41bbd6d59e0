#!/bin/bash
# Issue 5's switch_on ablations on the paper configuration base (30,000 updates) and 10,000-update dynamics model:
# first-motion early stop, 3 seeds x 50 rollouts per setting. Reference point: --target-rms 0.12 (scale calibrated per setting),
# alpha 30 (the preset), M = 1, 20 goal examples, the other behaviours' goals as negatives.
set -e
# The runs directory: runs/ under the repository root unless DISCO_RUNS names another.
cd "${DISCO_RUNS:-runs}"
run() { # name, extra flags
  local name=$1; shift
  ./disco-v27 eval --policy paper/base --guide paper/dynamics --examples paper/play \
    --task switch_on --early-stop first-motion --seed 0,1,2 --episodes 50 \
    --label "$name" --out exp8/ablate/$name "$@"
}
./disco-v27 eval --policy paper/base --task switch_on --early-stop first-motion --seed 0,1,2 \
  --episodes 50 --label base --out exp8/ablate/base
run ref --target-rms 0.12 --alpha 30 --repeats 1 --other-negatives
for r in 0.03 0.06 0.25; do run rms$r --target-rms $r --alpha 30 --repeats 1 --other-negatives; done
for a in 10 100; do run alpha$a --target-rms 0.12 --alpha $a --repeats 1 --other-negatives; done
for m in 2 4; do run m$m --target-rms 0.12 --alpha 30 --repeats $m --other-negatives; done
for n in 5 10; do run examples$n --target-rms 0.12 --alpha 30 --repeats 1 --other-negatives --max-examples $n; done
run positives-only --target-rms 0.12 --alpha 30 --repeats 1
run preset --repeats 4   # the reference's switch_on preset: scale 1.5, alpha 30, M 4, positives only
./disco-v27 report exp8/ablate --out exp8/ablate/report
