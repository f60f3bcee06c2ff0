#!/usr/bin/env python3
"""Convert a tools/gen_samples.py xArm dataset (LeRobot v2.1, labelers/xarm_samples.yaml) into the
UniMem authors' xArm layout (labelers/xarm_authors.yaml), so their labeler can run on it unchanged.

    python benchmarks/to_authors_layout.py SRC DST [--episodes N] [--yaw-offset DEG] [--overwrite]

Per frame, as the authors' recorder (examples/xarm/demo_collection.py) stores it:
    state            float32[6]  x, y, z mm; roll, pitch, yaw rad, roll and yaw taken mod 360 deg first
    gripper_position float32     larger = more closed
    actions          float32[7]  the next pose in the same units + gripper
    human_event      float32     1.0 on the tap frame
plus LeRobot's timestamp / frame_index / episode_index / index / task_index. One parquet per episode in
data/chunk-000, meta/info.json (v2.1), episodes.jsonl, tasks.jsonl and episodes_stats.jsonl.
The source has no cameras (--no-video), so neither has the result.

Yaw: gen_samples draws yaw near 0 deg, where the recorder's mod 360 would make it jump between ~0 and
~360 deg on sensor noise; the authors' rig works near yaw = +-180 deg (their xarm_inference.py homes at
yaw -179.9), where mod 360 is continuous. So the synthetic yaw is turned by --yaw-offset (default 180)
into that frame before the mod; --yaw-offset 0 keeps the wrapping yaw.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SRC_STATE, SRC_GRIP, SRC_ACTION = "observation.state", "observation.gripper_position", "action"
SRC_FLAG = ("observation.human_event", "human_event")
INDEX_COLS = ["timestamp", "frame_index", "episode_index", "index", "task_index"]

FEATURES = {
    "state": {"dtype": "float32", "shape": [6], "names": ["state"]},
    "gripper_position": {"dtype": "float32", "shape": [1], "names": ["gripper_position"]},
    "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
    "human_event": {"dtype": "float32", "shape": [1], "names": ["human_event"]},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def die(msg: str) -> None:
    sys.exit(f"to_authors_layout: {msg}")


def hf_features() -> dict:
    # The `huggingface` schema metadata that `datasets` (LeRobot v2.1's writer) leaves in every parquet:
    # shape [1] features are plain values, longer vectors fixed-length sequences.
    out = {}
    for k, f in FEATURES.items():
        v = {"dtype": f["dtype"], "_type": "Value"}
        out[k] = v if f["shape"] == [1] else {"feature": v, "length": f["shape"][0], "_type": "Sequence"}
    return {"info": {"features": out}}


def to_recorder_angles(pose_deg: np.ndarray, yaw_offset: float) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw deg] -> the recorder's [x, y, z mm, roll, pitch, yaw rad]."""
    out = pose_deg.astype(np.float64, copy=True)
    out[:, 3] = np.mod(out[:, 3], 360.0)
    out[:, 5] = np.mod(out[:, 5] + yaw_offset, 360.0)
    out[:, 3:6] = np.radians(out[:, 3:6])
    return out


def fixed_list(a: np.ndarray) -> pa.FixedSizeListArray:
    a = np.ascontiguousarray(a, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])


def vectors(t: pa.Table, col: str, width: int, path: Path) -> np.ndarray:
    c = t.column(col).combine_chunks()
    if not pa.types.is_fixed_size_list(c.type) and not pa.types.is_list(c.type):
        die(f"{path}: column {col} is {c.type}, expected a list of {width} numbers")
    a = np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    if a.size != width * len(c):
        die(f"{path}: column {col} does not hold {width} numbers per frame")
    return a.reshape(len(c), width)


def scalars(t: pa.Table, col: str) -> np.ndarray:
    c = t.column(col).combine_chunks()
    if pa.types.is_fixed_size_list(c.type) or pa.types.is_list(c.type):
        c = c.flatten()
    return np.asarray(c.to_numpy(zero_copy_only=False), dtype=np.float64)


def stats(v: np.ndarray) -> dict:
    v = v.astype(np.float64)
    if v.ndim == 1:
        v = v[:, None]
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [len(v)]}


def convert(src: Path, dst: Path, episodes: int | None, yaw_offset: float) -> tuple[int, int]:
    info_p = src / "meta" / "info.json"
    if not info_p.is_file():
        die(f"{src} has no meta/info.json (make it with tools/gen_samples.py --only xarm --version v2.1)")
    info = json.loads(info_p.read_text())
    if info.get("codebase_version") != "v2.1":
        die(f"{src} is LeRobot {info.get('codebase_version')}; this converter reads v2.1 only (--version v2.1)")
    feats = info.get("features", {})
    missing = [c for c in (SRC_STATE, SRC_GRIP, SRC_ACTION) if c not in feats]
    flag = next((c for c in SRC_FLAG if c in feats), None)
    if missing or flag is None:
        die(f"{src} is not the gen_samples xArm layout: missing {missing or [' or '.join(SRC_FLAG)]}")
    total = int(info["total_episodes"])
    n_eps = total if episodes is None else episodes
    if not 0 < n_eps <= total:
        die(f"--episodes {n_eps}: {src} has {total} episodes")
    eps_meta = [json.loads(line) for line in (src / "meta" / "episodes.jsonl").read_text().splitlines() if line.strip()]
    eps_meta = sorted(eps_meta, key=lambda e: e["episode_index"])[:n_eps]
    if [e["episode_index"] for e in eps_meta] != list(range(n_eps)):
        die(f"{src}/meta/episodes.jsonl does not list episodes 0..{n_eps - 1}")

    chunks = int(info.get("chunks_size", 1000))
    if n_eps > chunks:
        # The authors' CLI reads one chunk folder (--dataset-root .../data/chunk-000).
        die(f"{n_eps} episodes do not fit one chunk of {chunks}; the authors' CLI reads a single chunk folder")
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "data" / "chunk-000").mkdir(parents=True)
    (tmp / "meta").mkdir()
    schema_meta = {b"huggingface": json.dumps(hf_features()).encode()}
    frames = 0
    ep_stats = []
    for e in eps_meta:
        i = e["episode_index"]
        rel = info["data_path"].format(episode_chunk=i // chunks, episode_index=i)
        t = pq.read_table(src / rel)
        if t.num_rows != e["length"]:
            die(f"{src / rel}: {t.num_rows} rows, episodes.jsonl says {e['length']}")
        state = to_recorder_angles(vectors(t, SRC_STATE, 6, src / rel), yaw_offset)
        act = vectors(t, SRC_ACTION, 7, src / rel)
        act[:, :6] = to_recorder_angles(act[:, :6], yaw_offset)
        grip = scalars(t, SRC_GRIP)
        tap = scalars(t, flag)
        cols = {
            "state": fixed_list(state),
            "gripper_position": pa.array(grip.astype(np.float32)),
            "actions": fixed_list(act),
            "human_event": pa.array(tap.astype(np.float32)),
        }
        for c in INDEX_COLS:
            cols[c] = t.column(c).cast(pa.float32() if c == "timestamp" else pa.int64())
        out = pa.table(cols).replace_schema_metadata(schema_meta)
        pq.write_table(out, tmp / "data" / "chunk-000" / f"episode_{i:06d}.parquet")
        frames += t.num_rows
        s = {k: stats(v) for k, v in (("state", state), ("gripper_position", grip), ("actions", act),
                                        ("human_event", tap))}
        for c in INDEX_COLS:
            s[c] = stats(scalars(t, c))
        ep_stats.append({"episode_index": i, "stats": s})

    out_info = {
        "codebase_version": "v2.1", "robot_type": "xarm6", "total_episodes": n_eps, "total_frames": frames,
        "total_tasks": info.get("total_tasks", 1), "total_videos": 0, "total_chunks": 1, "chunks_size": chunks,
        "fps": info.get("fps", 20), "splits": {"train": f"0:{n_eps}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None, "features": FEATURES,
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(out_info, indent=4))
    (tmp / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps_meta))
    shutil.copyfile(src / "meta" / "tasks.jsonl", tmp / "meta" / "tasks.jsonl")
    (tmp / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(e) + "\n" for e in ep_stats))
    # Built aside and renamed last, so an interrupted run never leaves a half dataset that looks cached.
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    return n_eps, frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src", type=Path, help="gen_samples xArm dataset (LeRobot v2.1)")
    ap.add_argument("dst", type=Path, help="output folder (the authors' layout)")
    ap.add_argument("--episodes", type=int, help="convert only the first N episodes (default all)")
    ap.add_argument("--yaw-offset", type=float, default=180.0,
                    help="degrees added to yaw before the mod 360 (default 180: the rig's frame; 0: as generated)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing DST")
    a = ap.parse_args(argv)
    if a.dst.exists() and not a.overwrite:
        die(f"{a.dst} exists (pass --overwrite to replace it)")
    n, frames = convert(a.src, a.dst, a.episodes, a.yaw_offset)
    print(f"{a.dst}: {n} episodes, {frames} frames (authors' xArm layout)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
