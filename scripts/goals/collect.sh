#!/bin/bash
# Copies what scripts/goals/*.sh finished in ${DISCO_RUNS:-runs}/goals into results/goals:
# the ranked teachers' summaries and their students' cells (ranked/teachers/TASK_seedS.json,
# ranked/cells/TASK_seedS.json) and the eight-task students' cells (goal8/cells/RUN/), for
# scripts/goals/ranked_tables.py, goal_tables.py and `disco report`. Paths under
# this checkout are written relative to it and the binary as `disco` (the files record the
# machine, the revision and the command; no absolute path of the machine that ran them).
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
runs=${DISCO_RUNS:-$repo/runs}/goals
out=$repo/results/goals/ranked
mkdir -p "$out/teachers" "$out/cells"
bin=${DISCO_BIN:-$repo/target/release/disco}
relative() { sed -e "s#$repo/##g" -e "s#\"$bin #\"disco #g" -e "s#$runs/##g"; }
for t in "$runs"/teacher/*_k${K:-4}_${SELECT:-fastest-half}; do
  name=$(basename "$t"); unit=${name%_k*}; task=${unit%_s*}; seed=${unit##*_s}
  [ -f "$t/meta/disco_teacher.json" ] && relative < "$t/meta/disco_teacher.json" > "$out/teachers/${task}_seed${seed}.json"
  cell="$runs/eval/$name/${task}__none__seed$((1000 + seed)).json"
  [ -f "$cell" ] && relative < "$cell" > "$out/cells/${task}_seed${seed}.json"
done
for run in "$runs"/eval/goal8_s* "$runs"/eval/merge8_s*; do
  [ -d "$run" ] || continue
  mkdir -p "$repo/results/goals/goal8/cells/$(basename "$run")"
  for cell in "$run"/*.json; do
    relative < "$cell" > "$repo/results/goals/goal8/cells/$(basename "$run")/$(basename "$cell")"
  done
done
ls "$out/teachers" "$out/cells"
