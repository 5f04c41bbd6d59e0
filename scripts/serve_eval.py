"""Strict success of a policy evaluated through `disco serve` by the asynchronous robot client
at a fixed control rate, beside `disco eval`'s cell on the same seeds (results/serving.md).

    python scripts/serve_eval.py --policy RUN --task drawer_close --seed 0 --episodes 50 \
        --out results/serving/eval/student-drawer_close.json

The cell is `disco eval` (the rollout engine, --early-stop as given, none by default: full
episodes, the protocol of results/disco.md's students; --parallel-envs 1); the
served run drives `disco/Playtable-v0` (the same resets) at --hz with `disco.RobotClient`
against `disco serve` (both the binary at --binary), so the chunk for the next actions is drawn from an observation
some steps old while the current ones execute: the comparison says what asynchronous
execution costs or gains. The synchronous client equals the cell bitwise (python/tests).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import disco


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--policy", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--early-stop", default="none", choices=["none", "first-motion"])
    p.add_argument("--hz", type=float, default=30.0)
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--aggregate", default="latest")
    p.add_argument("--binary", default="target/release/disco")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    if a.out.exists():
        print(f"{a.out}: done already")
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cell.json"
        subprocess.run([a.binary, "eval", "--policy", a.policy, "--task", a.task, "--seed", str(a.seed),
                        "--episodes", str(a.episodes), "--parallel-envs", "1", "--early-stop", a.early_stop,
                        "--out", str(out)],
                       check=True, capture_output=True)
        cell = json.loads(out.read_text())
    env = disco.PlaytableEnv(task=a.task, early_stop=a.early_stop)
    served, stats = [], []
    server = subprocess.Popen([a.binary, "serve", "--policy", a.policy, "--task", a.task,
                               "--addr", "127.0.0.1:0"], stdout=subprocess.PIPE, text=True)
    line = server.stdout.readline()
    try:
        robot = disco.RobotClient(line.rsplit("://", 1)[1].strip(), chunk_size_threshold=a.threshold,
                                  aggregate=a.aggregate)
        for e in range(a.episodes):
            info, s = disco.remote.drive(env, robot, hz=a.hz, seed=a.seed if e == 0 else None)
            served.append({"episode": info["episode"], "success": bool(info["is_success"]),
                           "steps": info["steps"], "stop": info["stop"]})
            stats.append({k: s[k] for k in ("chunks", "starved", "late_ticks", "wall_s")}
                         | {"p50_latency_ms": float(np.median(s["latency_us"])) / 1e3})
            print(f"episode {e}: {served[-1]}")
    finally:
        server.terminate()
        server.wait(timeout=30)
    eval_success = [o["success"] for o in cell["outcomes"]]
    record = {
        "policy": a.policy, "task": a.task, "seed": a.seed, "episodes": a.episodes, "hz": a.hz,
        "early_stop": a.early_stop,
        "chunk_size_threshold": a.threshold, "aggregate": a.aggregate,
        "disco_eval": {"strict": float(np.mean(eval_success)), "outcomes": cell["outcomes"]},
        "served": {"strict": float(np.mean([o["success"] for o in served])), "outcomes": served,
                   "stats": stats},
        "same_outcome": int(sum(o["success"] == s for o, s in zip(served, eval_success))),
        "date": time.strftime("%Y-%m-%d"),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"disco eval {record['disco_eval']['strict']:.3f}, served at {a.hz:g} Hz "
          f"{record['served']['strict']:.3f} ({a.episodes} episodes, seed {a.seed})")


if __name__ == "__main__":
    main()
