#!/bin/bash
# Copies what scripts/goals/*.sh finished in ${DISCO_RUNS:-runs}/goals into results/goals:
#
# - ranked/teachers/TASK_seedS.json: each ranked teacher's summary (yield, its rollouts);
# - ranked/cells/TASK_seedS.json: its student's evaluation cell, labelled `ranked-student`;
# - ranked/teacher_cells/TASK_seedS.json: the teacher's own 200 rollouts as a cell, labelled
#   `ranked-teacher`, and unranked_teacher_cells/ the same for the unranked fastest-half
#   teachers of results/disco.md §5 (`unranked-teacher`), so `disco report` puts teachers and
#   students of both kinds side by side (scripts/goals/report.sh);
# - goal8/cells/RUN/: the goal-conditioned and merged students' cells, labelled by run without
#   its seed (goal8_s0_u16000 → goal8_u16000), so seeds aggregate.
#
# A teacher summary or student cell already in results/goals/ranked is kept (delete it to
# replace it): a teacher collected again by a later build (item 3 collects its own) may differ
# in floating-point summation from the committed one, which item 1's tables rest on.
#
# Paths under this checkout are written relative to it and the binary as `disco` (the files
# record the machine, the revision and the command; no absolute path of the machine that ran
# them).
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
runs=${DISCO_RUNS:-$repo/runs}/goals
out=$repo/results/goals/ranked
mkdir -p "$out/teachers" "$out/cells" "$out/teacher_cells" "$out/unranked_teacher_cells"
. "$(dirname "$0")/relative.sh"
# label NAME: the cell on stdin with its top-level label set to NAME.
label() { python3 -c 'import json,sys; c=json.load(sys.stdin); c["label"]=sys.argv[1]; print(json.dumps(c, indent=2))' "$1"; }
# rollouts: a teacher summary on stdin → its rollouts cell.
rollouts() { python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)["rollouts"], indent=2))'; }
for t in "$runs"/teacher/*_k${K:-4}_${SELECT:-fastest-half}; do
  name=$(basename "$t"); unit=${name%_k*}; task=${unit%_s*}; seed=${unit##*_s}
  summary=$t/meta/disco_teacher.json
  [ -f "$summary" ] || continue
  [ -f "$out/teachers/${task}_seed${seed}.json" ] && continue
  relative < "$summary" > "$out/teachers/${task}_seed${seed}.json"
  rollouts < "$out/teachers/${task}_seed${seed}.json" | label ranked-teacher > "$out/teacher_cells/${task}_seed${seed}.json"
  cell="$runs/eval/$name/${task}__none__seed$((1000 + seed)).json"
  [ -f "$cell" ] && relative < "$cell" | label ranked-student > "$out/cells/${task}_seed${seed}.json"
done
for summary in "$repo"/results/disco/fastest-half/paper/teachers/*.json; do
  rollouts < "$summary" | label unranked-teacher > "$out/unranked_teacher_cells/$(basename "$summary")"
done
for run in "$runs"/eval/goal8_s* "$runs"/eval/goal8-* "$runs"/eval/goal7-* "$runs"/eval/merge8_s*; do
  [ -d "$run" ] || continue
  mkdir -p "$repo/results/goals/goal8/cells/$(basename "$run")"
  for cell in "$run"/*.json; do
    base=$(basename "$run")
    relative < "$cell" |
      sed -E '/^  "label": /s/_s[0-9]+(_|\+|")/\1/' \
      > "$repo/results/goals/goal8/cells/$base/$(basename "$cell")"
  done
done
ls "$out/teachers" "$out/cells"
