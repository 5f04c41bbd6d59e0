"""When do switch_on's teachers and students first touch the switch, and how do they fail?

Reads stored teacher summaries (meta/disco_teacher.json copies) and evaluation cells, all in
this directory tree, and prints per file: the strict successes whose first event is the task's,
the quartiles of the step of that first event and of the steps from it to success, and the
failures by first event ("none": nothing moved in 400 steps). Other files can be named on
the command line instead. Standard library only:

    python3 results/disco/paper/approach_times.py [FILE ...]
"""

import collections
import json
import pathlib
import sys

HERE = pathlib.Path(__file__).parent / "student_length"
FILES = [
    "round2_teacher_switch_on_s0.json",
    "round2_teacher_switch_on_s1.json",
    "round2_teacher_drawer_close_s0.json",
    "cells/switch_on_s0_2k_pipeline.json",
    "cells/round2_switch_on_s0_2k_100.json",
    "cells/round2_switch_on_s1_2k_100.json",
    "cells/round2_drawer_close_s0_2k_100.json",
]


def quantiles(values):
    """The 10th, 25th, 50th, 75th and 90th percentiles (nearest rank, lower)."""
    v = sorted(values)
    return tuple(v[int(q * (len(v) - 1))] for q in (0.1, 0.25, 0.5, 0.75, 0.9)) if v else ()


def main():
    paths = [pathlib.Path(a) for a in sys.argv[1:]] or [HERE / name for name in FILES]
    for path in paths:
        name = path.name if path.parent == HERE else str(path)
        data = json.loads(path.read_text())
        outcomes = data["rollouts"]["outcomes"] if "rollouts" in data else data["outcomes"]
        direct = [o for o in outcomes if o["success"] and o["target_first"]]
        fails = collections.Counter(
            (o["first_event"] or {}).get("event", "none")
            for o in outcomes
            if not o["success"]
        )
        print(
            f"{name}: {len(outcomes)} rollouts, {sum(o['success'] for o in outcomes)} strict, "
            f"{len(direct)} of them target-first"
        )
        print(
            "  first contact, step p10/25/50/75/90:",
            quantiles([o["first_event"]["step"] for o in direct]),
        )
        print(
            "  contact to success, steps p10/25/50/75/90:",
            quantiles([o["steps_to_success"] - o["first_event"]["step"] for o in direct]),
        )
        print("  failures by first event:", dict(fails.most_common()))


if __name__ == "__main__":
    main()
