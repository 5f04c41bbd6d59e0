#!/usr/bin/env python3
"""Issue 30, item 2's table from the committed cells: the goal-conditioned student of the eight
articulated tasks and the unconditioned merge of the same data (results/goals/goal8/cells/
{goal8,merge8}_sS/TASK__none__seedN.json), beside each task's single-task ranked student
(results/goals/ranked/cells/TASK_seedS.json) and its unranked fastest-half one (results/disco.md §5)
where there is one.

    scripts/goals/goal_student.sh 0 4000        # runs/goals
    scripts/goals/collect.sh                    # copies the cells here
    python3 scripts/goals/goal_tables.py 0
"""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TASKS = ["button_on", "button_off", "switch_on", "switch_off",
         "drawer_open", "drawer_close", "door_left", "door_right"]


def strict(path):
    if not path.exists():
        return None
    return json.loads(path.read_text())["summary"]["strict_success"]


def main(seed):
    cells = ROOT / "results/goals/goal8/cells"
    fmt = lambda v: "–" if v is None else f"{v:.2f}"
    print("| task | goal-conditioned student, 4,000 updates | 16,000 updates | "
          "unconditioned merge, 4,000 | single-task ranked student | "
          "single-task unranked student (results/disco.md §5) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    sums = {"goal8": [], "long": [], "merge8": []}
    for task in TASKS:
        cell = f"{task}__none__seed{1000 + seed}.json"
        g = strict(cells / f"goal8_s{seed}" / cell)
        m = strict(cells / f"merge8_s{seed}" / cell)
        long = strict(cells / f"goal8_s{seed}_u16000" / cell)
        single = strict(ROOT / "results/goals/ranked/cells" / f"{task}_seed{seed}.json")
        unranked = strict(ROOT / "results/disco/fastest-half/paper/cells/student"
                          / f"{task}_seed{seed}" / cell)
        for k, v in (("goal8", g), ("long", long), ("merge8", m)):
            if v is not None:
                sums[k].append(v)
        print(f"| {task} | {fmt(g)} | {fmt(long)} | {fmt(m)} | {fmt(single)} | {fmt(unranked)} |")
    mean = lambda xs: f"{sum(xs) / len(xs):.3f} ({len(xs)} tasks)" if xs else "–"
    print(f"| mean | {mean(sums['goal8'])} | {mean(sums['long'])} | {mean(sums['merge8'])} | | |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
