"""Drive the gymnasium playtable at 30 Hz through a policy server, as a robot would.

    python examples/serve_playtable.py RUN_DIR [--addr HOST:PORT] [--task drawer_open]

Without ``--addr`` the policy in RUN_DIR is served from this process (``disco.serve``); with
it, the client connects to a running ``disco serve --policy RUN_DIR`` instead. The robot
client executes one action per 1/30 s tick from its queue and asks for the next chunk while
half a chunk is still queued, so the policy's latency hides behind execution.
"""

from __future__ import annotations

import argparse
import contextlib

import disco


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--addr", help="a running `disco serve` (default: serve RUN_DIR here)")
    parser.add_argument("--token", help="the server's bearer token")
    parser.add_argument("--task", default="drawer_open")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=360)
    parser.add_argument("--hz", type=float, default=30.0)
    parser.add_argument("--threshold", type=float, default=0.5, help="chunk_size_threshold")
    parser.add_argument("--aggregate", default="latest", choices=sorted(disco.remote.AGGREGATES))
    args = parser.parse_args()

    with contextlib.ExitStack() as stack:
        addr = args.addr or stack.enter_context(disco.serve(args.run_dir, task=args.task)).address
        robot = disco.RobotClient(addr, token=args.token, chunk_size_threshold=args.threshold,
                                  aggregate=args.aggregate)
        env = disco.PlaytableEnv(task=args.task, horizon=args.horizon)
        successes = 0
        for episode in range(args.episodes):
            info, stats = disco.remote.drive(env, robot, hz=args.hz,
                                             seed=args.seed if episode == 0 else None)
            successes += bool(info["is_success"])
            lat = sorted(stats["latency_us"])
            print(f"episode {info['episode']}: {info['steps']} steps, success {info['is_success']}, "
                  f"{stats['chunks']} chunks, p50 server latency {lat[len(lat) // 2] / 1e3:.1f} ms, "
                  f"{stats['starved']} steps waited for a chunk, {stats['late_ticks']} ticks late")
        print(f"strict success {successes}/{args.episodes} at {args.hz:g} Hz")


if __name__ == "__main__":
    main()
