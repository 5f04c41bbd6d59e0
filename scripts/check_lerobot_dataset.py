#!/usr/bin/env python3
"""Check that a DiSCo dataset directory is a readable LeRobot v3.0 dataset.

Usage:
    python scripts/check_lerobot_dataset.py DATASET_DIR [--lerobot {auto,require,skip}]

Needs pyarrow and pandas. It loads every file with them and checks that meta/info.json agrees
with the files: totals, feature columns and shapes, contiguous `index`, episode frame ranges,
tasks stored as the pandas index of meta/tasks.parquet (LeRobot reads `tasks.iloc[i].name`),
stats.json dimensions, and segment labels within the vocabulary in
features.segment_label.info.labels.

If lerobot is importable (`--lerobot auto`, the default) it also opens the directory with
`LeRobotDataset(repo_id="local", root=DIR)` offline and reads a few frames, including a
windowed query through delta_timestamps. `--lerobot require` fails when lerobot is missing.

Prints one line per check and exits non-zero on the first failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DEFAULTS = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
INFO_KEYS = [
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
    "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path",
    "video_path", "robot_type", "splits",
]


class CheckError(Exception):
    pass


def ok(msg: str) -> None:
    print(f"ok    {msg}")


def need(cond: bool, msg: str) -> None:
    if not cond:
        raise CheckError(msg)


def check_with_pandas(root: Path) -> dict:
    import numpy as np
    import pandas as pd
    import pyarrow.parquet as pq

    info_path = root / "meta/info.json"
    need(info_path.exists(), f"{info_path}: not found")
    info = json.loads(info_path.read_text())
    missing = [k for k in INFO_KEYS if k not in info]
    need(not missing, f"{info_path}: missing keys {missing}")
    need(info["codebase_version"] == "v3.0", f"{info_path}: codebase_version {info['codebase_version']!r}")
    feats = info["features"]
    for name, dtype in DEFAULTS.items():
        need(name in feats and feats[name]["dtype"] == dtype, f"{info_path}: default feature {name} ({dtype})")
    ok(f"info.json: v3.0, {len(feats)} features, fps {info['fps']}")

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    need(len(tasks) == info["total_tasks"], f"tasks.parquet has {len(tasks)} rows, total_tasks {info['total_tasks']}")
    need(list(tasks["task_index"]) == list(range(len(tasks))), "tasks.parquet: task_index is not 0..n")
    task_names = [tasks.iloc[i].name for i in range(len(tasks))]
    need(all(isinstance(t, str) for t in task_names),
         f"tasks.parquet: the pandas index holds {task_names!r}, not task strings")
    ok(f"tasks.parquet: {len(tasks)} tasks in the pandas index: {task_names}")

    ep_files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    need(ep_files, "meta/episodes: no parquet files")
    episodes = pd.concat([pd.read_parquet(p) for p in ep_files], ignore_index=True).sort_values("episode_index")
    need(len(episodes) == info["total_episodes"],
         f"meta/episodes has {len(episodes)} rows, total_episodes {info['total_episodes']}")
    for col in ["episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
                "data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "meta/episodes/file_index"]:
        need(col in episodes.columns, f"meta/episodes: missing column {col}")
    need(list(episodes["episode_index"]) == list(range(len(episodes))), "meta/episodes: episode_index not 0..n")
    need((episodes["dataset_to_index"] - episodes["dataset_from_index"] == episodes["length"]).all(),
         "meta/episodes: length != to - from")
    need(int(episodes["length"].sum()) == info["total_frames"], "meta/episodes: lengths do not sum to total_frames")
    stat_cols = [c for c in episodes.columns if c.startswith("stats/")]
    ok(f"meta/episodes: {len(episodes)} episodes, {len(stat_cols)} per-episode stats columns")

    data_files = []
    for _, ep in episodes.iterrows():
        rel = info["data_path"].format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))
        if rel not in data_files:
            data_files.append(rel)
    frames = []
    for rel in data_files:
        path = root / rel
        need(path.exists(), f"{path}: not found")
        schema = pq.read_schema(path)
        for name, ft in feats.items():
            if ft["dtype"] in ("video",):
                continue
            need(name in schema.names, f"{path}: missing column {name!r}")
        frames.append(pd.read_parquet(path))
    data = pd.concat(frames, ignore_index=True)
    need(len(data) == info["total_frames"], f"data has {len(data)} rows, total_frames {info['total_frames']}")
    need((data["index"].to_numpy() == np.arange(len(data))).all(), "data: index is not 0..n")
    for _, ep in episodes.iterrows():
        rows = data.iloc[int(ep["dataset_from_index"]):int(ep["dataset_to_index"])]
        need((rows["episode_index"] == ep["episode_index"]).all(), f"episode {ep['episode_index']}: episode_index")
        need((rows["frame_index"].to_numpy() == np.arange(len(rows))).all(), f"episode {ep['episode_index']}: frame_index")
        ts = rows["timestamp"].to_numpy(np.float64)
        need(np.allclose(ts, np.arange(len(rows)) / info["fps"], atol=1e-4), f"episode {ep['episode_index']}: timestamps")
        need(list(ep["tasks"]) == [task_names[t] for t in sorted(set(rows["task_index"]))],
             f"episode {ep['episode_index']}: tasks column disagrees with task_index")
    for name, ft in feats.items():
        if ft["dtype"] in ("video", "image", "string"):
            continue
        col = data[name]
        dim = ft["shape"][0]
        if dim == 1 and len(ft["shape"]) == 1:
            need(np.isscalar(col.iloc[0]) or np.ndim(col.iloc[0]) == 0, f"{name}: expected scalars")
        else:
            arr = np.stack(col.to_numpy())
            need(arr.shape == (len(data), dim), f"{name}: values have shape {arr.shape[1:]}, info says {ft['shape']}")
            need(str(arr.dtype) == ft["dtype"], f"{name}: dtype {arr.dtype}, info says {ft['dtype']}")
    ok(f"data: {len(data_files)} file(s), {len(data)} frames, columns and shapes match info.json")

    stats = json.loads((root / "meta/stats.json").read_text())
    for name, ft in feats.items():
        if ft["dtype"] in ("video", "image", "string"):
            continue
        need(name in stats, f"stats.json: no stats for {name}")
        for key in ("min", "max", "mean", "std", "count"):
            need(key in stats[name], f"stats.json: {name} lacks {key}")
        need(len(stats[name]["mean"]) == ft["shape"][0], f"stats.json: {name} mean has wrong length")
        if ft["dtype"] == "float32" and ft["shape"][0] > 1:
            arr = np.stack(data[name].to_numpy()).astype(np.float64)
            need(np.allclose(arr.mean(0), stats[name]["mean"], atol=1e-9), f"stats.json: {name} mean disagrees")
            need(np.allclose(arr.std(0), stats[name]["std"], atol=1e-9), f"stats.json: {name} std disagrees")
            need(np.array_equal(arr.min(0), stats[name]["min"]), f"stats.json: {name} min disagrees")
    ok("stats.json: every numeric feature, recomputed mean/std/min agree")

    if "segment_label" in feats:
        labels = (feats["segment_label"].get("info") or {}).get("labels")
        need(isinstance(labels, list) and labels, "segment_label: info.labels missing")
        need(data["segment_label"].between(0, len(labels) - 1).all(), "segment_label: index out of range")
        seg = data["segment_index"].to_numpy()
        need((np.diff(seg) >= 0).all(), "segment_index: not non-decreasing")
        counts = data.groupby("segment_index")["segment_label"].nunique()
        need((counts == 1).all(), "segment_index: a segment has several labels")
        named = pd.Series(labels).iloc[data["segment_label"]].value_counts().to_dict()
        ok(f"segments: {len(counts)} segments, frames per label {named}")
    return info


def check_with_lerobot(root: Path, info: dict) -> str:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:
        try:
            from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
        except ImportError as e:
            return f"not installed ({e})"
    ds = LeRobotDataset(repo_id="local", root=root)
    need(len(ds) == info["total_frames"], f"LeRobotDataset has {len(ds)} frames, expected {info['total_frames']}")
    need(ds.num_episodes == info["total_episodes"], "LeRobotDataset: episode count")
    item = ds[0]
    for name, ft in info["features"].items():
        need(name in item, f"LeRobotDataset item lacks {name}")
        if ft["dtype"] == "float32" and ft["shape"][0] > 1:
            need(tuple(item[name].shape) == tuple(ft["shape"]), f"LeRobotDataset {name} shape {tuple(item[name].shape)}")
    need(isinstance(item["task"], str), f"LeRobotDataset task is {item['task']!r}, not a string")
    last = ds[len(ds) - 1]
    fps = info["fps"]
    windowed = LeRobotDataset(
        repo_id="local",
        root=root,
        delta_timestamps={
            "observation.state": [-1 / fps, 0.0],
            "action": [i / fps for i in range(-1, 15)],
        },
    )
    w0 = windowed[0]
    need(tuple(w0["action"].shape) == (16, info["features"]["action"]["shape"][0]), "windowed action shape")
    need(bool(w0["action_is_pad"][0]) and not bool(w0["action_is_pad"][1]), "windowed: first step should be padding")
    need(bool((w0["action"][0] == w0["action"][1]).all()), "windowed: padding should repeat the edge frame")
    return (f"loaded: {len(ds)} frames, {ds.num_episodes} episodes, task[0]={item['task']!r}, "
            f"task[-1]={last['task']!r}, windowed action {tuple(w0['action'].shape)}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--lerobot", choices=["auto", "require", "skip"], default="auto")
    args = p.parse_args()
    try:
        info = check_with_pandas(args.root)
        if args.lerobot != "skip":
            result = check_with_lerobot(args.root, info)
            if result.startswith("not installed"):
                need(args.lerobot != "require", f"LeRobotDataset: {result}")
                print(f"skip  LeRobotDataset: {result}")
            else:
                ok(f"LeRobotDataset: {result}")
    except CheckError as e:
        print(f"FAIL  {e}")
        return 1
    print("dataset OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
