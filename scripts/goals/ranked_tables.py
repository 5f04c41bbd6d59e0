#!/usr/bin/env python3
"""Issue 30, item 1's tables from the committed files: the completion-aware (ranked) teachers
and their students against the unranked fastest-half ones of results/disco.md §5 (same base,
dynamics model, seeds, resets and rollout budget).

    scripts/goals/collect.sh    # copies runs/goals/{teacher,eval} into results/goals/ranked
    python3 scripts/goals/ranked_tables.py > results/goals/ranked/tables.md
"""
import json
import statistics
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RANKED = ROOT / "results/goals/ranked"
BASE = ROOT / "results/disco/fastest-half/paper"
# The research's four first (the only ones with unranked teachers to compare), then the rest.
TASKS = ["switch_on", "drawer_close", "door_left", "button_on",
         "button_off", "switch_off", "drawer_open", "door_right"]
SEEDS = [0, 1, 2, 3]


def load(path):
    return json.loads(path.read_text()) if path.exists() else None


def mean_std(xs):
    if not xs:
        return "–"
    if len(xs) == 1:
        return f"{xs[0]:.3f} (1 seed)"
    return f"{statistics.mean(xs):.3f} ± {statistics.stdev(xs):.3f} ({len(xs)} seeds)"


def rows(task):
    out = []
    for s in SEEDS:
        ranked_t = load(RANKED / "teachers" / f"{task}_seed{s}.json")
        ranked_c = load(RANKED / "cells" / f"{task}_seed{s}.json")
        base_t = load(BASE / "teachers" / f"{task}_seed{s}.json")
        base_c = load(BASE / "cells/student" / f"{task}_seed{s}" / f"{task}__none__seed{1000 + s}.json")
        if ranked_t is None:
            continue
        out.append((s, ranked_t, ranked_c, base_t, base_c))
    return out


def main():
    print("| task | seed | teacher strict: ranked / unranked | kept of 200: ranked / unranked | "
          "ranked teacher target-first | student strict: ranked / unranked | "
          "student target-first: ranked / unranked |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    summary = []
    for task in TASKS:
        got = rows(task)
        cols = {k: [] for k in ["rt", "ut", "rk", "uk", "rs", "us"]}
        for s, rt, rc, ut, uc in got:
            rs = rc["summary"]["strict_success"] if rc else None
            us = uc["summary"]["strict_success"] if uc else None
            rf = rc["summary"]["target_first_motion"] if rc else None
            uf = uc["summary"]["target_first_motion"] if uc else None
            fmt = lambda v, d=2: "–" if v is None else f"{v:.{d}f}"
            u_rate = ut["success_rate"] if ut else None
            u_kept = ut["kept"] if ut else "–"
            print(f"| {task} | {s} | {rt['success_rate']:.3f} / {fmt(u_rate, 3)} | "
                  f"{rt['kept']} / {u_kept} | {rt['target_first_motion']:.3f} | "
                  f"{fmt(rs)} / {fmt(us)} | {fmt(rf)} / {fmt(uf)} |")
            cols["rt"].append(rt["success_rate"])
            cols["rk"].append(rt["kept"] / rt["collected"])
            if ut:
                cols["ut"].append(ut["success_rate"])
                cols["uk"].append(ut["kept"] / ut["collected"])
            if rs is not None:
                cols["rs"].append(rs)
            if us is not None:
                cols["us"].append(us)
        if got:
            summary.append((task, cols))
    print()
    print("| task | teacher strict, ranked | unranked | yield (kept / rollout), ranked | unranked | "
          "student strict, ranked | unranked |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for task, c in summary:
        print(f"| {task} | {mean_std(c['rt'])} | {mean_std(c['ut'])} | {mean_std(c['rk'])} | "
              f"{mean_std(c['uk'])} | {mean_std(c['rs'])} | {mean_std(c['us'])} |")


if __name__ == "__main__":
    main()
