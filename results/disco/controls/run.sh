#!/usr/bin/env bash
# The controls of results/disco.md section 4 (run from the directory holding runs/quick3).
set -e
ev="--task door_left --early-stop none,first-motion --episodes 50 --seed 1000"
# (a) self-imitation: the base alone as teacher (no dynamics model), same selection and student.
disco collect --policy runs/quick3/base --task door_left --episodes 200 --seed 0 --out exp2/self-teacher
disco distill --data exp2/self-teacher --init runs/quick3/base --out exp2/self-student --steps 1500 --batch-size 64 --lr 1e-4 --checkpoint-every 500
disco eval --policy exp2/self-student $ev --label "self-imitation student" --out exp2/eval/self-student
# (c) the prefix-only teacher: DynaGuide stopped at the first motion, rollouts whose first event is the task's.
disco collect --policy runs/quick3/base --guide runs/quick3/dynamics --examples runs/quick3/play --repeats 1 --task door_left --episodes 200 --seed 0 \
  --early-stop first-motion --select target-first --out exp2/prefix-teacher
disco distill --data exp2/prefix-teacher --init runs/quick3/base --out exp2/prefix-student --steps 1500 --batch-size 64 --lr 1e-4 --checkpoint-every 500
disco eval --policy exp2/prefix-student $ev --label "prefix-teacher student" --out exp2/eval/prefix-student
# (b) the student from scratch on the quick pipeline's seed-0 teacher (the base's architecture).
disco distill --data runs/quick3/teacher/door_left/seed0 --out exp2/scratch-student --preset cpu --n-obs-steps 8 --steps 1500 --batch-size 64 --lr 1e-3 --checkpoint-every 500
disco eval --policy exp2/scratch-student $ev --label "student from scratch" --out exp2/eval/scratch-student
# Round 2: the seed-0 DiSCo student as the (unguided) teacher, a new student from the base.
disco collect --policy runs/quick3/student/door_left/seed0 --task door_left --episodes 200 --seed 0 --out exp4/teacher
disco distill --data exp4/teacher --init runs/quick3/base --out exp4/student --steps 1500 --batch-size 64 --lr 1e-4 --checkpoint-every 500
disco eval --policy exp4/student $ev --label "round-2 student" --out exp4/eval
