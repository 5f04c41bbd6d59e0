#!/usr/bin/env python3
"""Pairs the f32 and bf16 cells of scripts/bf16_cells.sh episode by episode.

    python3 scripts/bf16_cells.py RUNS_GOALS_DIR [--copy OUT_DIR]

For each student: strict success with f32 and with bf16 kernels (100 resets each, the same
resets), the episodes where exactly one of the two succeeded, and McNemar's exact two-sided
test on those discordant pairs (the null: rounding the kernels changes no episode's odds).
One markdown table on stdout; --copy also copies the cells into OUT_DIR/{f32,bf16}/NAME/,
the binary that ran them written as `disco` (their other paths are relative already).
"""

import json
import math
import sys
from pathlib import Path


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: a binomial(n, 1/2) test on the discordant pairs."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def cell(path: Path) -> dict:
    cells = sorted(path.glob("*.json"))
    if len(cells) != 1:
        sys.exit(f"{path}: expected one cell, found {len(cells)}")
    return json.loads(cells[0].read_text())


def main() -> None:
    args = sys.argv[1:]
    copy = None
    if "--copy" in args:
        i = args.index("--copy")
        copy = Path(args[i + 1])
        del args[i:i + 2]
    if len(args) != 1:
        sys.exit(__doc__)
    root = Path(args[0])
    names = sorted(p.name for p in (root / "eval-b1-bf16").iterdir() if p.is_dir())
    print("| student | resets | f32 strict | bf16 strict | only f32 | only bf16 | McNemar p |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    totals = [0, 0, 0, 0, 0]
    for name in names:
        a, b = cell(root / "eval-b1-f32" / name), cell(root / "eval-b1-bf16" / name)
        if a.get("weights", "f32") != "f32" or b.get("weights") != "bf16":
            sys.exit(f"{name}: the cells' weights are {a.get('weights')} and {b.get('weights')}")
        ea = {o["episode"]: o["success"] for o in a["outcomes"]}
        eb = {o["episode"]: o["success"] for o in b["outcomes"]}
        if ea.keys() != eb.keys():
            sys.exit(f"{name}: the cells hold different episodes")
        only_a = sum(ea[e] and not eb[e] for e in ea)
        only_b = sum(eb[e] and not ea[e] for e in ea)
        sa, sb = a["summary"]["strict_success"], b["summary"]["strict_success"]
        print(f"| {name} | {len(ea)} | {sa:.2f} | {sb:.2f} | {only_a} | {only_b} | "
              f"{mcnemar_exact(only_a, only_b):.2f} |")
        for i, v in enumerate([len(ea), sum(ea.values()), sum(eb.values()), only_a, only_b]):
            totals[i] += v
        if copy:
            for side, src in (("f32", "eval-b1-f32"), ("bf16", "eval-b1-bf16")):
                dst = copy / side / name
                dst.mkdir(parents=True, exist_ok=True)
                for f in (root / src / name).glob("*.json"):
                    c = json.loads(f.read_text())
                    c["command"] = " ".join(["disco"] + c["command"].split(" ")[1:])
                    (dst / f.name).write_text(json.dumps(c, indent=2) + "\n")
    n, sa, sb, oa, ob = totals
    print(f"| all | {n} | {sa / n:.3f} | {sb / n:.3f} | {oa} | {ob} | {mcnemar_exact(oa, ob):.2f} |")


if __name__ == "__main__":
    main()
