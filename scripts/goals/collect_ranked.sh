#!/bin/bash
# Copies the finished ranked teachers' summaries and their students' cells from
# ${DISCO_RUNS:-runs}/goals into results/goals/ranked (teachers/TASK_seedS.json,
# cells/TASK_seedS.json), for scripts/goals/ranked_tables.py and `disco report`. Paths under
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
ls "$out/teachers" "$out/cells"
