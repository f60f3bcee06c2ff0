#!/usr/bin/env python3
"""Baseline for the `unimem samples` loader benchmark (issue 5): the same samples loaded the way
lerobot's PyAV video path loads them.

`unimem samples --bench N --plans-out plans.jsonl` writes, per sample, the source frame index of
every image slot per camera (null = black pad). This script loads exactly those frames: per
frame, as LeRobotDataset.__getitem__ does for each query (the reference's EventMemoryDataset
fetches the current frame and every keyframe through separate item loads), it opens the camera's
mp4 with PyAV, seeks to the timestamp (backward to a keyframe), decodes forward to the nearest
frame, converts to RGB, resizes with pad to 224x224 (bilinear, aspect kept) and stacks the batch
as uint8 [B, cams, T, 224, 224, 3].

    python benchmarks/samples_pyav_baseline.py DATASET plans.jsonl [--batch 44] [--workers 1]

Prints `samples=N seconds=S samples_per_s=R peak_rss_mib=M`. Needs: av, numpy, pyarrow
(pip install av==15.1.0 numpy==2.2.6 pyarrow).
"""
import argparse
import json
import multiprocessing as mp
import os
import resource
import time

import av
import numpy as np
import pyarrow.parquet as pq

SIZE = 224
TOL = 1e-4


def load_meta(root):
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    fps = info["fps"]
    eps = {}
    if info["codebase_version"] == "v2.1":
        chunks = info.get("chunks_size", 1000)
        for line in open(os.path.join(root, "meta", "episodes.jsonl")):
            if not line.strip():
                continue
            e = json.loads(line)
            i = e["episode_index"]
            videos = {
                c: (os.path.join(root, info["video_path"].format(episode_chunk=i // chunks, video_key=c, episode_index=i)), 0.0)
                for c in cams
            }
            data = os.path.join(root, info["data_path"].format(episode_chunk=i // chunks, episode_index=i))
            eps[i] = (videos, data, 0)
    else:
        import glob

        rows = []
        for p in sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet"))):
            rows.extend(pq.read_table(p).to_pylist())
        first = {}
        for r in rows:
            key = (r["data/chunk_index"], r["data/file_index"])
            first[key] = min(first.get(key, r["dataset_from_index"]), r["dataset_from_index"])
        for r in rows:
            i = r["episode_index"]
            videos = {}
            for c in cams:
                p = info["video_path"].format(video_key=c, chunk_index=r[f"videos/{c}/chunk_index"], file_index=r[f"videos/{c}/file_index"])
                videos[c] = (os.path.join(root, p), r[f"videos/{c}/from_timestamp"])
            key = (r["data/chunk_index"], r["data/file_index"])
            data = os.path.join(root, info["data_path"].format(chunk_index=key[0], file_index=key[1]))
            eps[i] = (videos, data, r["dataset_from_index"] - first[key])
    return cams, fps, eps


_TS = {}


def timestamps(eps, e):
    if e not in _TS:
        videos, data, off = eps[e]
        t = pq.read_table(data, columns=["timestamp", "episode_index"]).to_pandas()
        _TS[e] = t[t.episode_index == e]["timestamp"].to_numpy(dtype=np.float64)
    return _TS[e]


def decode_frame(path, ts):
    """lerobot-style: seek backward to a keyframe before ts, decode until past ts, take the nearest."""
    with av.open(path) as c:
        s = c.streams.video[0]
        c.seek(int(max(ts - 1e-3, 0) / s.time_base), stream=s, backward=True, any_frame=False)
        best, best_d = None, None
        for f in c.decode(s):
            ft = float(f.pts * s.time_base)
            d = abs(ft - ts)
            if best_d is None or d < best_d:
                best, best_d = f, d
            if ft >= ts:
                break
    if best is None or best_d > TOL:
        raise RuntimeError(f"{path}: no frame within {TOL}s of {ts}")
    w, h = best.width, best.height
    ratio = max(w / SIZE, h / SIZE)
    nw, nh = int(w / ratio), int(h / ratio)
    img = best.reformat(width=nw, height=nh, format="rgb24", interpolation="BILINEAR").to_ndarray()
    out = np.zeros((SIZE, SIZE, 3), np.uint8)
    top, left = (SIZE - nh) // 2, (SIZE - nw) // 2
    out[top : top + nh, left : left + nw] = img
    return out


def load_sample(args):
    root, plan = args
    cams, fps, eps = META
    e = plan["episode"]
    ts = timestamps(eps, e)
    per_cam = []
    for ci, c in enumerate(cams):
        path, from_ts = eps[e][0][c]
        slots = []
        for f in plan["frames"][ci]:
            slots.append(np.zeros((SIZE, SIZE, 3), np.uint8) if f is None else decode_frame(path, from_ts + ts[f]))
        per_cam.append(np.stack(slots))
    return np.stack(per_cam)


META = None


def init(root):
    global META
    META = load_meta(root)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("plans")
    ap.add_argument("--batch", type=int, default=44)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    plans = [json.loads(l) for l in open(a.plans) if l.strip()]
    init(a.dataset)
    t0 = time.time()
    n = 0
    pool = mp.Pool(a.workers, initializer=init, initargs=(a.dataset,)) if a.workers > 1 else None
    for i in range(0, len(plans), a.batch):
        chunk = [(a.dataset, p) for p in plans[i : i + a.batch]]
        items = pool.map(load_sample, chunk) if pool else [load_sample(x) for x in chunk]
        batch = np.stack(items)
        n += batch.shape[0]
    dt = time.time() - t0
    if pool:
        pool.close()
        pool.join()
    # Peak RSS of this process; with workers, also the largest worker's (ru_maxrss is per process).
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rss_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"samples={n} seconds={dt:.2f} samples_per_s={n / dt:.1f} peak_rss_mib={rss:.0f} largest_worker_rss_mib={rss_child:.0f} workers={a.workers}")


if __name__ == "__main__":
    main()
