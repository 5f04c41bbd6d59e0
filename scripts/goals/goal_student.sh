#!/bin/bash
# One goal-conditioned student for the eight articulated tasks (issue 30, item 2), teacher
# seed S: each task's completion-aware teacher (scripts/goals/ranked_teacher.sh's settings,
# K = 4, fastest half; collected here when missing), one student from the base on the union
# of their kept rollouts conditioned on the goal-example embedding of each episode's task
# (`disco distill --task-condition goal-demo`: the mean normalised final frame of the task's
# goal segments, what DynaGuide's targets are made of), and the unconditioned merge of the
# same data as the control; both evaluated unguided on every task (100 resets, seed 1000 + S;
# the conditioned one is told the cell's task), the conditioned one also with the controls
# of `disco eval --shown`: no goal (a zero condition) and a shuffled goal (each cell shown
# the task two places on in the list below, on another object, so both can be feasible).
# Finished steps are skipped.
#
#   scripts/goals/goal_student.sh SEED [STEPS]     (MERGE=0: no merge control)
#   HOLDOUT=TASK scripts/goals/goal_student.sh SEED [STEPS]
#   DROPOUT=P GUIDANCE="W …" scripts/goals/goal_student.sh SEED [STEPS]
#
# Runs are named goal8_sS and merge8_sS at the default 4,000 updates, with `_uSTEPS` added
# otherwise. With HOLDOUT, the student trains without TASK's teacher data but knows TASK's
# goal embedding (`--condition-tasks` lists all eight), is evaluated on all eight, and is
# named goal7-TASK_sS…; no merge. With DROPOUT, the goal-conditioned student trains with its
# condition zeroed in a fraction P of the samples (`--condition-dropout`), is named
# goal8-dP_sS…, and is also evaluated with classifier-free goal guidance at each weight of
# GUIDANCE (`--goal-guidance W`, cells in eval/RUN-ggW); no merge (the plain run's is the same).
set -euo pipefail
seed=$1 steps=${2:-4000}
suffix=$([ "$steps" = 4000 ] || echo "_u$steps")
repo=$(cd "$(dirname "$0")/../.." && pwd)
B=${DISCO_BIN:-$repo/target/release/disco}
runs=${DISCO_RUNS:-$repo/runs}/goals
models=$repo/models/paper
tasks="button_on button_off switch_on switch_off drawer_open drawer_close door_left door_right"
shown="switch_on,switch_off,drawer_open,drawer_close,door_left,door_right,button_on,button_off"
holdout=${HOLDOUT:-}
cd "$runs"
data=()
for task in $tasks; do
  t=teacher/${task}_s${seed}_k4_fastest-half
  $B collect --policy "$models/base" --guide "$models/dynamics" --examples play --task "$task" \
    --episodes 200 --seed "$seed" --horizon 400 --parallel-envs 50 --early-stop none \
    --select fastest-half --after-success 8 --target-rms 0.12 --repeats 1 --other-negatives \
    --progress-model progress --candidates 4 --out "$t"
  [ "$task" = "$holdout" ] || data+=("$t")
done
list=$(IFS=,; echo "${data[*]}")
all=$(echo $tasks | tr ' ' ',')
train() {
  local out=$1; shift
  [ -f "$out/checkpoints/step-$(printf %08d "$steps").json" ] ||
    $B distill --data "$list" --out "$out" --init "$models/base" --steps "$steps" --batch-size 64 \
      --lr 1e-4 --checkpoint-every 500 --seed "$seed" "$@"
}
evaluate() {
  local run=$1; shift
  $B eval --policy "student/$run" --task "$all" --early-stop none --seed $((1000 + seed)) \
    --episodes 100 --horizon 400 --parallel-envs 50 --out "eval/$run" "$@"
}
if [ -n "$holdout" ]; then
  goal=goal7-${holdout}_s$seed$suffix
  train "student/$goal" --task-condition goal-demo --examples play --condition-tasks "$all"
  evaluate "$goal"
  exit
fi
dropout=${DROPOUT:-}
if [ -n "$dropout" ]; then
  goal=goal8-d${dropout}_s$seed$suffix
  train "student/$goal" --task-condition goal-demo --examples play --condition-dropout "$dropout"
else
  goal=goal8_s$seed$suffix
  train "student/$goal" --task-condition goal-demo --examples play
fi
evaluate "$goal"
evaluate "$goal" --shown none
evaluate "$goal" --shown "$shown"
for w in ${GUIDANCE:-}; do
  $B eval --policy "student/$goal" --task "$all" --early-stop none --seed $((1000 + seed)) \
    --episodes 100 --horizon 400 --parallel-envs 50 --goal-guidance "$w" \
    --label "$goal+gg$w" --out "eval/$goal-gg$w"
done
[ -z "$dropout" ] || exit 0
if [ "${MERGE:-1}" != 0 ]; then
  train "student/merge8_s$seed$suffix"
  evaluate "merge8_s$seed$suffix"
fi
