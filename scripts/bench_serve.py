"""Load a `disco serve` server with N synchronous robot clients at a fixed rate and report
latency, achieved rate, batch sizes and the server's CPU use (results/serving.md).

    python scripts/bench_serve.py --label student-cpu --clients 1,8,32,64 --seconds 8 \
        --out results/serving/cells -- --policy models/paper/base --task drawer_close

Everything after `--` goes to `disco serve` (the binary at --binary). Each client is a
disco.RemotePolicy in its own thread and connection, stepping at --hz: one call per step,
Observe on most steps, PredictChunk when its action queue runs dry (every n_action_steps
steps). The round trip of those chunk calls is the latency reported; the server's own
counters (batch rows per policy call) come from its /metrics; its CPU from /proc.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

import disco


def scrape(addr: str) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://{addr}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(disco_serve_[a-z_]+(?:_sum|_count))\s+([0-9.e+-]+)$", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def client(addr: str, index: int, hz: float, seconds: float, frames: np.ndarray, out: list) -> None:
    policy = disco.RemotePolicy(addr)
    policy.reset(seed=0, episode=index)
    period, k = 1.0 / hz, policy.n_action_steps
    chunk_ms, steps = [], 0
    start = next_tick = time.perf_counter()
    while time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        policy.select_action(frames[steps % len(frames)])
        if steps % k == 0:
            chunk_ms.append((time.perf_counter() - t0) * 1e3)
        steps += 1
        next_tick += period
        time.sleep(max(0.0, next_tick - time.perf_counter()))
    out.append({"steps": steps, "elapsed": time.perf_counter() - start, "chunk_ms": chunk_ms})
    policy.close()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--label", required=True)
    parser.add_argument("--clients", default="1,8,32,64")
    parser.add_argument("--hz", type=float, default=30.0)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--binary", default="target/release/disco")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("serve", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    serve_args = [a for a in args.serve if a != "--"]
    args.out.mkdir(parents=True, exist_ok=True)
    env = disco.PlaytableEnv(task="drawer_close")
    frames = np.stack([env.reset(seed=s)[0] for s in range(16)]).astype(np.float32)

    for n in map(int, args.clients.split(",")):
        cell = args.out / f"{args.label}_c{n}.json"
        if cell.exists():
            print(f"{cell}: done already")
            continue
        server = subprocess.Popen([args.binary, "serve", *serve_args, "--addr", "127.0.0.1:0",
                                   "--max-episodes", "4096"], stdout=subprocess.PIPE, text=True)
        line = server.stdout.readline()
        addr = line.rsplit("://", 1)[1].strip()
        # Warm-up: one client, a few chunks.
        client(addr, 10_000, args.hz, 1.0, frames, [])
        before, cpu0, wall0 = scrape(addr), cpu_seconds(server.pid), time.perf_counter()
        results: list = []
        threads = [threading.Thread(target=client, args=(addr, i, args.hz, args.seconds, frames, results))
                   for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        after, cpu1, wall1 = scrape(addr), cpu_seconds(server.pid), time.perf_counter()
        server.terminate()
        server.wait(timeout=30)
        lat = np.concatenate([r["chunk_ms"] for r in results])
        rate = np.mean([r["steps"] / r["elapsed"] for r in results])
        rows = after["disco_serve_batch_rows_sum"] - before["disco_serve_batch_rows_sum"]
        calls = after["disco_serve_batch_rows_count"] - before["disco_serve_batch_rows_count"]
        policy_s = after["disco_serve_policy_seconds_sum"] - before["disco_serve_policy_seconds_sum"]
        record = {
            "label": args.label, "clients": n, "hz": args.hz, "seconds": args.seconds,
            "serve_args": serve_args, "server": line.strip(),
            "chunks": int(lat.size), "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
            "rate_hz": float(rate), "mean_batch": rows / max(calls, 1),
            "policy_calls": int(calls), "policy_ms_per_call": 1e3 * policy_s / max(calls, 1),
            "server_cpu_cores": (cpu1 - cpu0) / (wall1 - wall0),
        }
        cell.write_text(json.dumps(record, indent=1) + "\n")
        print(f"{args.label} clients {n}: p50 {record['p50_ms']:.1f} ms, p99 {record['p99_ms']:.1f} ms, "
              f"rate {rate:.1f} Hz, batch {record['mean_batch']:.2f}, cpu {record['server_cpu_cores']:.2f}")


if __name__ == "__main__":
    main()
