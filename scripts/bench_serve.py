"""Load a `disco serve` server with N robot clients at a fixed rate and report latency,
achieved rate, batch sizes and the server's CPU use (results/serving.md).

    python scripts/bench_serve.py --label student-cpu --clients 1,8,32,64 --seconds 8 \
        --out results/serving/cells -- --policy models/paper/base --task drawer_close

Everything after `--` goes to `disco serve` (the binary at --binary), started afresh for
each client count. The clients are `disco bench serve --client async|sync` (one process,
one thread, a connection and an episode per client; see its documentation). The server's policy time per call
comes from its /metrics, its CPU use from /proc. Finished cells are skipped on rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path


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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--label", required=True)
    parser.add_argument("--clients", default="1,8,32,64")
    parser.add_argument("--hz", type=float, default=30.0)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--binary", default="target/release/disco")
    parser.add_argument("--client", default="async", choices=["sync", "async"],
                        help="how each client steps (disco bench serve --client)")
    parser.add_argument("--threshold", type=float, default=0.5,
                        help="an async client's chunk_size_threshold (disco bench serve --threshold)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("serve", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    serve_args = [a for a in args.serve if a != "--"]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                           text=True).stdout.strip()
    cpu = next((l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                if l.startswith("model name")), "unknown")
    args.out.mkdir(parents=True, exist_ok=True)
    for n in map(int, args.clients.split(",")):
        mode = args.client if args.client == "sync" else f"async{args.threshold:g}"
        cell = args.out / f"{args.label}_{mode}_c{n}.json"
        if cell.exists():
            print(f"{cell}: done already")
            continue
        server = subprocess.Popen([args.binary, "serve", *serve_args, "--addr", "127.0.0.1:0",
                                   "--max-episodes", "4096"], stdout=subprocess.PIPE, text=True)
        line = server.stdout.readline()
        while "disco serve:" not in line:  # a calibration line comes first for a guided policy
            if not line:
                raise SystemExit(f"disco serve {' '.join(serve_args)} stopped before serving")
            line = server.stdout.readline()
        addr = line.rsplit("://", 1)[1].strip()
        load = [args.binary, "bench", "serve", "--addr", addr, "--hz", str(args.hz), "--client", args.client,
                "--threshold", str(args.threshold)]
        # Warm-up: one client for a second.
        subprocess.run(load + ["--clients", "1", "--seconds", "1"], check=True, capture_output=True)
        before, cpu0, wall0 = scrape(addr), cpu_seconds(server.pid), time.perf_counter()
        kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "load.json"
            subprocess.run(load + ["--clients", str(n), "--seconds", str(args.seconds), "--out", str(out)],
                           check=True, capture_output=True)
            [run] = json.loads(out.read_text())
        after, cpu1, wall1 = scrape(addr), cpu_seconds(server.pid), time.perf_counter()
        kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        clients_cpu = (kids1.ru_utime + kids1.ru_stime) - (kids0.ru_utime + kids0.ru_stime)
        server.terminate()
        server.wait(timeout=30)
        calls = after["disco_serve_batch_rows_count"] - before["disco_serve_batch_rows_count"]
        policy_s = after["disco_serve_policy_seconds_sum"] - before["disco_serve_policy_seconds_sum"]
        record = {
            "label": args.label, "serve_args": serve_args, "server": line.strip(), **run,
            "commit": commit + ("-dirty" if dirty else ""), "cpu": cpu, "cores": os.cpu_count(),
            "policy_calls": int(calls), "policy_ms_per_call": 1e3 * policy_s / max(calls, 1),
            "server_cpu_cores": (cpu1 - cpu0) / (wall1 - wall0),
            "clients_cpu_cores": clients_cpu / (wall1 - wall0),
        }
        cell.write_text(json.dumps(record, indent=1) + "\n")
        print(f"{args.label} clients {n}: p50 {record['p50_ms']:.1f} ms, p99 {record['p99_ms']:.1f} ms, "
              f"rate {record['rate_hz']:.1f} Hz, batch {record['mean_batch']:.2f}, cpu {record['server_cpu_cores']:.2f}")


if __name__ == "__main__":
    main()
