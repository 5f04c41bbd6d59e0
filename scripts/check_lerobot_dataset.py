#!/usr/bin/env python3
"""Check that a DiSCo dataset directory is a readable LeRobot v3.0 dataset.

Usage:
    python scripts/check_lerobot_dataset.py DATASET_DIR [--lerobot {auto,require,skip}]

Needs pyarrow and pandas. It loads every file with them and checks that meta/info.json agrees
with the files: totals, feature columns and shapes, contiguous `index`, episode frame ranges,
tasks stored as the pandas index of meta/tasks.parquet (LeRobot reads `tasks.iloc[i].name`),
stats.json dimensions, and segment labels within the vocabulary in
features.segment_label.info.labels.

Image features (dtype "image", shape [H, W, 3], names [height, width, channels]) must be a
struct<bytes: binary, path: string> column (HF datasets' Image type) whose every row holds PNG
bytes; the first frame of each file is decoded with the standard library only (PNG signature,
IHDR size against info.json, chunk CRCs, the inflated IDAT size), and their stats must be
per-channel arrays of shape [3, 1, 1] within [0, 1].

If lerobot is importable (`--lerobot auto`, the default) it also opens the directory with
`LeRobotDataset(repo_id="local", root=DIR)` offline and reads a few frames, including a
windowed query through delta_timestamps. `--lerobot require` fails when lerobot is missing.

Prints one line per check and exits non-zero on the first failure.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import zlib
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


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Channels per PNG colour type (gray, RGB, palette, gray+alpha, RGBA).
PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def png_header(data: bytes, where: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk."""
    need(data[:8] == PNG_SIGNATURE, f"{where}: not a PNG (signature {data[:8]!r})")
    need(len(data) >= 33 and data[12:16] == b"IHDR", f"{where}: PNG without an IHDR chunk first")
    width, height, depth, color = struct.unpack(">IIBB", data[16:26])
    return width, height, depth, color


def decode_png_size(data: bytes, where: str) -> tuple[int, int]:
    """Walks every chunk of a PNG (CRCs checked), inflates its IDAT stream and checks it holds
    exactly the filtered scanlines IHDR promises (non-interlaced). Returns (width, height)."""
    width, height, depth, color = png_header(data, where)
    need(color in PNG_CHANNELS, f"{where}: PNG colour type {color}")
    pos, idat, seen_end = 8, [], False
    while pos + 12 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length] or b"\0\0\0\0")
        need(len(body) == length and zlib.crc32(kind + body) == crc, f"{where}: PNG chunk {kind!r} is corrupt")
        if kind == b"IHDR":
            need(body[12] == 0, f"{where}: interlaced PNG")
        if kind == b"IDAT":
            idat.append(body)
        pos += 12 + length
        if kind == b"IEND":
            seen_end = True
            break
    need(seen_end, f"{where}: PNG has no IEND chunk")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as e:
        raise CheckError(f"{where}: PNG image data does not inflate ({e})")
    row = (width * PNG_CHANNELS[color] * depth + 7) // 8
    need(len(raw) == height * (1 + row), f"{where}: PNG data is {len(raw)} bytes, IHDR needs {height * (1 + row)}")
    need(all(raw[y * (1 + row)] <= 4 for y in range(height)), f"{where}: PNG has an unknown row filter")
    return width, height


def check_image_column(path: Path, name: str, ft: dict, rows: int) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    shape = ft["shape"]
    need(len(shape) == 3 and shape[2] == 3 and shape[0] > 0 and shape[1] > 0,
         f"info.json: image {name} has shape {shape}, expected [height, width, 3]")
    need(ft.get("names") == ["height", "width", "channels"],
         f"info.json: image {name} names {ft.get('names')!r}, expected ['height', 'width', 'channels']")
    col = pq.read_table(path, columns=[name]).column(name)
    typ = col.type
    need(pa.types.is_struct(typ), f"{path}: image column {name} is {typ}, expected struct<bytes, path>")
    fields = {typ.field(i).name: typ.field(i).type for i in range(typ.num_fields)}
    need(set(fields) == {"bytes", "path"}, f"{path}: image column {name} has fields {sorted(fields)}")
    need(pa.types.is_binary(fields["bytes"]) or pa.types.is_large_binary(fields["bytes"]),
         f"{path}: {name}.bytes is {fields['bytes']}")
    need(pa.types.is_string(fields["path"]) or pa.types.is_large_string(fields["path"]),
         f"{path}: {name}.path is {fields['path']}")
    need(len(col) == rows, f"{path}: image column {name} has {len(col)} rows")
    data = col.combine_chunks().field("bytes")
    need(data.null_count == 0, f"{path}: {data.null_count} rows of {name} have no image bytes")
    for i, v in enumerate(data):
        b = v.as_py()
        need(b[:8] == PNG_SIGNATURE, f"{path}: {name} row {i} is not a PNG")
        if i in (0, len(data) - 1):
            w, h, _, _ = png_header(b, f"{path}: {name} row {i}")
            need((h, w) == (shape[0], shape[1]), f"{path}: {name} row {i} is {w}x{h} (WxH), info.json says {shape}")
    w, h = decode_png_size(data[0].as_py(), f"{path}: {name} row 0")
    need((h, w) == (shape[0], shape[1]), f"{path}: {name} row 0 decodes to {w}x{h}")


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
    images = [name for name, ft in feats.items() if ft["dtype"] == "image"]
    for rel in data_files:
        path = root / rel
        need(path.exists(), f"{path}: not found")
        schema = pq.read_schema(path)
        for name, ft in feats.items():
            if ft["dtype"] in ("video",):
                continue
            need(name in schema.names, f"{path}: missing column {name!r}")
        # Images are checked column by column (they are most of the bytes), the rest in pandas.
        frame = pd.read_parquet(path, columns=[c for c in schema.names if c not in images])
        for name in images:
            check_image_column(path, name, feats[name], len(frame))
        frames.append(frame)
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
    if images:
        sizes = ", ".join(f"{n} {feats[n]['shape'][1]}x{feats[n]['shape'][0]}" for n in images)
        ok(f"images: {sizes}: PNG in struct<bytes, path> columns, first frames decode to the declared size")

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
    for name in images:
        need(name in stats, f"stats.json: no stats for image {name}")
        st = {k: np.asarray(stats[name][k], dtype=np.float64) for k in ("min", "max", "mean", "std")}
        for k, v in st.items():
            need(v.shape == (3, 1, 1), f"stats.json: image {name} {k} has shape {v.shape}, expected (3, 1, 1)")
        need(((0 <= st["min"]) & (st["min"] <= st["mean"]) & (st["mean"] <= st["max"]) & (st["max"] <= 1)).all(),
             f"stats.json: image {name} stats are not ordered within [0, 1]")
        need((st["std"] >= 0).all() and (st["std"] <= 0.5).all(), f"stats.json: image {name} std out of range")
        need(stats[name]["count"] == [info["total_frames"]], f"stats.json: image {name} count {stats[name]['count']}")
    ok("stats.json: every numeric feature, recomputed mean/std/min agree"
       + (f"; {len(images)} image feature(s) with [3, 1, 1] stats in [0, 1]" if images else ""))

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
        if ft["dtype"] == "image":
            h, w, c = ft["shape"]
            need(tuple(item[name].shape) == (c, h, w), f"LeRobotDataset {name} shape {tuple(item[name].shape)}")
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
