#!/bin/bash
# DiSCo against PyTorch on the same networks in one command: ROUNDS alternated rounds of
# `disco bench roofline` and scripts/bench_torch.py (so a machine that drifts during the run
# moves both sides), then scripts/bench_table.py's table of the per-id medians with each
# round's ratio range. Not part of CI: it needs torch and torchvision in $PYTHON.
#
#   scripts/bench_vs_torch.sh [ROUNDS] [--only unet,resnet …]     (ROUNDS: 3)
#
# Environment: PYTHON (default python3), DISCO_BIN (default target/release/disco), OUT (the
# directory for the JSON files and table.md; default runs/bench-vs-torch), REPEATS (timed
# calls per network and round; 5).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
rounds=${1:-3}
shift || true
B=${DISCO_BIN:-$repo/target/release/disco}
py=${PYTHON:-python3}
out=${OUT:-$repo/runs/bench-vs-torch}
repeats=${REPEATS:-5}
mkdir -p "$out"
disco=() torch=()
for i in $(seq 1 "$rounds"); do
  "$B" bench roofline --repeats "$repeats" --out "$out/disco-$i.json" "$@" >&2
  "$py" "$repo/scripts/bench_torch.py" --repeats "$repeats" --out "$out/torch-$i.json" "$@" > /dev/null
  disco+=("$out/disco-$i.json") torch+=("$out/torch-$i.json")
done
python3 "$repo/scripts/bench_table.py" "$(IFS=,; echo "${disco[*]}")" "$(IFS=,; echo "${torch[*]}")" |
  tee "$out/table.md"
