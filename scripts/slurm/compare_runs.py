#!/usr/bin/env python3
"""Checks that two pipeline directories hold the same results: every evaluation cell alike
(outcomes, summary, weights digests, guidance settings and statistics) and the same report
tables. What two runs of the same work may differ in is left out, as the Rust sharding test
(crates/disco/tests/integration/sharding.rs) leaves it out: where, when and how a cell ran,
absolute paths, and the goal examples' digest (their file names the play dataset's path).

Usage: scripts/slurm/compare_runs.py UNSHARDED SHARDED   (exit 0: identical)
"""
import json
import sys
from pathlib import Path

VOLATILE = {"policy", "wall_s", "machine", "command", "git_revision", "policy_timing"}
PATHS_IN_GUIDANCE = {"dynamics", "examples", "examples_digest"}
NOT_TABLES = {"## Deployment cost", "## Provenance"}


def cells(run: Path) -> dict:
    out = {}
    for path in sorted((run / "eval").rglob("*.json")):
        cell = json.loads(path.read_text())
        for key in VOLATILE:
            cell.pop(key)
        if cell.get("guidance"):
            for key in PATHS_IN_GUIDANCE:
                cell["guidance"].pop(key, None)
        out[str(path.relative_to(run))] = cell
    return out


def tables(run: Path) -> str:
    keep, lines = True, []
    for line in (run / "report" / "report.md").read_text().splitlines():
        if line.startswith("## "):
            keep = line not in NOT_TABLES
        if keep and not line.startswith("# "):
            lines.append(line)
    return "\n".join(lines)


def main() -> int:
    whole, sharded = (Path(a) for a in sys.argv[1:3])
    a, b = cells(whole), cells(sharded)
    if a.keys() != b.keys():
        print(f"different cells: {sorted(a.keys() ^ b.keys())}")
        return 1
    differ = [k for k in a if a[k] != b[k]]
    for k in differ:
        print(f"{k}: differs")
    same_tables = tables(whole) == tables(sharded)
    print(f"{len(a)} cells compared, {len(differ)} differ; report tables "
          f"{'identical' if same_tables else 'DIFFER'}")
    return 0 if not differ and same_tables else 1


if __name__ == "__main__":
    sys.exit(main())
