#!/usr/bin/env python3
"""Issue 30, item 2's tables from the committed cells (results/goals/goal8/cells/RUN/, written
by scripts/goals/collect.sh): the goal-conditioned student of the eight articulated tasks, its
no-goal and shuffled-goal controls (`disco eval --shown`), the unconditioned merge of the same
data, the student with switch_on held out, beside each task's single-task ranked student
(results/goals/ranked/cells/TASK_seedS.json) and its unranked fastest-half one (results/disco.md §5).

    scripts/goals/goal_student.sh 0 16000               # runs/goals
    HOLDOUT=switch_on scripts/goals/goal_student.sh 0 14000
    DROPOUT=0.1 GUIDANCE="1.5 2 3" scripts/goals/goal_student.sh 0 16000
    scripts/goals/collect.sh                            # copies the cells here
    python3 scripts/goals/goal_tables.py 0
"""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CELLS = ROOT / "results/goals/goal8/cells"
TASKS = ["button_on", "button_off", "switch_on", "switch_off",
         "drawer_open", "drawer_close", "door_left", "door_right"]


def load(path):
    return json.loads(path.read_text()) if path.exists() else None


def strict(path):
    cell = load(path)
    return None if cell is None else cell["summary"]["strict_success"]


def fmt(v):
    return "–" if v is None else f"{v:.2f}"


def mean(xs):
    xs = [x for x in xs if x is not None]
    return f"{sum(xs) / len(xs):.3f} ({len(xs)} tasks)" if xs else "–"


def main(seed):
    cell = lambda task, shown="": f"{task}__none__seed{1000 + seed}{shown}.json"
    columns = {
        "goal-conditioned, 4,000 updates": lambda t: strict(CELLS / f"goal8_s{seed}" / cell(t)),
        "merge, 4,000": lambda t: strict(CELLS / f"merge8_s{seed}" / cell(t)),
        "goal-conditioned, 16,000": lambda t: strict(CELLS / f"goal8_s{seed}_u16000" / cell(t)),
        "merge, 16,000": lambda t: strict(CELLS / f"merge8_s{seed}_u16000" / cell(t)),
        "no goal (16,000)": lambda t: strict(
            CELLS / f"goal8_s{seed}_u16000" / cell(t, "__shown-none")),
        "goal guidance W = 2 (16,000, no dropout)": lambda t: strict(
            CELLS / f"goal8_s{seed}_u16000-gg2" / cell(t)),
        "dropout 0.1 (16,000)": lambda t: strict(CELLS / f"goal8-d0.1_s{seed}_u16000" / cell(t)),
        "dropout 0.1, no goal": lambda t: strict(
            CELLS / f"goal8-d0.1_s{seed}_u16000" / cell(t, "__shown-none")),
        **{f"dropout 0.1, W = {w}": (lambda w: lambda t: strict(
            CELLS / f"goal8-d0.1_s{seed}_u16000-gg{w}" / cell(t)))(w) for w in ("1.5", "2", "3")},
        "switch_on held out, 14,000": lambda t: strict(
            CELLS / f"goal7-switch_on_s{seed}_u14000" / cell(t)),
        "single-task ranked": lambda t: strict(
            ROOT / "results/goals/ranked/cells" / f"{t}_seed{seed}.json"),
        "single-task unranked (results/disco.md §5)": lambda t: strict(
            ROOT / "results/disco/fastest-half/paper/cells/student" / f"{t}_seed{seed}" / cell(t)),
    }
    print("| task | " + " | ".join(columns) + " |")
    print("| --- |" + " ---: |" * len(columns))
    values = {name: [f(t) for t in TASKS] for name, f in columns.items()}
    for i, task in enumerate(TASKS):
        print(f"| {task} | " + " | ".join(fmt(values[n][i]) for n in columns) + " |")
    print("| mean | " + " | ".join(mean(values[n]) for n in columns) + " |")

    print()
    print("Shuffled goal (16,000 updates): each cell's resets and predicate are its task's, the "
          "student is shown another task's goal.")
    print()
    print("| cell task | shown goal | cell task strict | shown task strict | shown task feasible "
          "| cell task strict, its own goal shown | shown task strict in its own cells |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    own_rates, shown_rates = [], []
    for task in TASKS:
        for path in sorted((CELLS / f"goal8_s{seed}_u16000").glob(
                f"{task}__none__seed{1000 + seed}__shown-*.json")):
            c = load(path)
            s = c.get("shown") or {}
            success = s.get("success")
            if success is None:
                continue
            own_rates.append(c["summary"]["strict_success"])
            shown_rates.append(success["strict_success"])
            own_goal = strict(CELLS / f"goal8_s{seed}_u16000" / cell(task))
            shown_own = strict(CELLS / f"goal8_s{seed}_u16000" / cell(s["condition"]))
            print(f"| {task} | {s['condition']} | {c['summary']['strict_success']:.2f} | "
                  f"{success['strict_success']:.2f} ({success['successes']}/{success['feasible']}) | "
                  f"{success['feasible']} | {fmt(own_goal)} | {fmt(shown_own)} |")
    if own_rates:
        print(f"| mean | | {sum(own_rates) / len(own_rates):.3f} | "
              f"{sum(shown_rates) / len(shown_rates):.3f} | | | |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
