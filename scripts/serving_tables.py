"""The tables of results/serving.md from the raw cells in results/serving/cells/ (and the
served evaluations in results/serving/eval/).

    python scripts/serving_tables.py
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "results" / "serving"


def cells() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((ROOT / "cells").glob("*.json"))]


def budget_ms(cell: dict) -> float:
    """One chunk's execution time at the clients' rate."""
    steps = int(cell["server"].split("n_action_steps ")[1].split(")")[0])
    return 1e3 * steps / cell["hz"]


def table(rows: list[dict], title: str) -> str:
    out = [f"**{title}**", "",
           "| policy | clients | chunk p50 ms | p99 ms | budget ms | rate Hz | starved | mean batch | policy ms / call | server CPU cores | clients CPU |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for c in rows:
        ok = "✓" if c["p99_ms"] <= budget_ms(c) else "✗"
        out.append(
            f"| {c['label']} | {c['clients']} | {c['p50_ms']:.1f} | {c['p99_ms']:.1f} {ok} | {budget_ms(c):.0f} | "
            f"{c['rate_hz']:.1f} | {c['starved']:.3f} | {c['mean_batch']:.2f} | {c['policy_ms_per_call']:.1f} | "
            f"{c['server_cpu_cores']:.2f} | {c['clients_cpu_cores']:.2f} |")
    return "\n".join(out) + "\n"


def held(rows: list[dict]) -> str:
    """Per policy, the most clients whose chunk p99 stayed within one chunk's execution time."""
    best: dict[str, int] = {}
    for c in rows:
        best.setdefault(c["label"], 0)
        if c["p99_ms"] <= budget_ms(c):
            best[c["label"]] = max(best[c["label"]], c["clients"])
    return "\n".join(f"- {label}: {n} of the clients measured" for label, n in best.items()) + "\n"


def main() -> None:
    all_cells = cells()
    key = lambda c: (c["label"], c["clients"])
    groups = [
        ("async, chunk_size_threshold 1 (the next chunk asked as a chunk starts)",
         lambda c: c["mode"] == "async" and c["threshold"] == 1 and "nobatch" not in c["label"]),
        ("async, chunk_size_threshold 0.5", lambda c: c["mode"] == "async" and c["threshold"] == 0.5),
        ("sync (a tick that needs a chunk waits for it)", lambda c: c["mode"] == "sync"),
        ("no batching (--max-batch 1), async, threshold 1", lambda c: "nobatch" in c["label"]),
    ]
    for title, pick in groups:
        rows = sorted(filter(pick, all_cells), key=key)
        if rows:
            print(table(rows, title))
    print("Clients held at 30 Hz with chunk p99 within one chunk's execution time (async, threshold 1):\n")
    print(held([c for c in all_cells if c["mode"] == "async" and c["threshold"] == 1]))
    for path in sorted((ROOT / "eval").glob("*.json")):
        e = json.loads(path.read_text())
        print(f"- {path.name}: disco eval {e['disco_eval']['strict']:.3f}, served at {e['hz']:g} Hz "
              f"{e['served']['strict']:.3f} ({e['episodes']} episodes, seed {e['seed']}; "
              f"same outcome in {e['same_outcome']})")


if __name__ == "__main__":
    main()
