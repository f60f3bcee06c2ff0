#!/usr/bin/env python3
"""TapScoopPour labeling written the way per-robot labeling scripts are written today.

Baseline (b) of the `unimem label` benchmark (issue 3): a plain pandas/numpy implementation of
the same rules as tasks/TapScoopPour.yaml (the reference's xarm10 labeler with its CLI defaults).
It reads a LeRobot v2.1 dataset folder (data/chunk-*/episode_*.parquet), one parquet per
episode, with pandas, and computes the per-frame `labels` and `phase_history` columns.

    python3 benchmarks/label_baseline_tapscooppour.py DATASET [--out DIR] [--events-json FILE]

--out writes each labeled episode to DIR/data/chunk-XXX/episode_XXXXXX.parquet (df.to_parquet),
--events-json writes the detected trigger frames per episode for cross-checking with unimem.
The last line printed is `episodes=N frames=F seconds=S`.

Needs: pandas, numpy, pyarrow (pip install pandas==3.1.1 pyarrow==26.0.1).
"""
import argparse
import glob
import json
import os
import sys
import time

import numpy as np
import pandas as pd

GRIPPER_CLOSED_THRESHOLD = 0.25
PLATEAU_LOOKAHEAD = 60
PLATEAU_TOL = 0.01
SMOOTH_WINDOW = 5
SCOOP_DETECT_WINDOW = 40
SCOOP_ANCHOR_OFFSET = 30
TAP_BACK = -5
TAP_FORWARD = 31
TRANSITION_BACK = 1
TRANSITION_FORWARD = 50

EVENTS = {0: "human tap", 1: "grabbed spoon", 2: "scooped beans", 3: "poured beans", 4: "placed spoon"}


def smooth(x, w=SMOOTH_WINDOW):
    pad = w // 2
    xp = np.pad(x, pad, mode="edge")
    return np.convolve(xp, np.ones(w) / w, mode="valid")[: len(x)]


def gripper_crossings(grip, thr=GRIPPER_CLOSED_THRESHOLD):
    closes, opens = [], []
    closed = grip >= thr
    for i in range(1, len(grip)):
        if not closed[i - 1] and closed[i]:
            closes.append(i)
        elif closed[i - 1] and not closed[i]:
            opens.append(i)
    return closes, opens


def closed_plateau(grip, c):
    end = min(len(grip), c + PLATEAU_LOOKAHEAD)
    plateau = np.max(grip[c:end])
    for i in range(c, len(grip)):
        if grip[i] >= plateau - PLATEAU_TOL:
            return i
    return c


def detect_scoop(roll, yaw, z, pitch, grab):
    n = len(roll)
    dpitch = np.diff(smooth(pitch), prepend=smooth(pitch)[0])
    start = grab + 10
    stop = max(grab + 11, n - 45)
    for i in range(start, stop):
        r = roll[i : i + SCOOP_DETECT_WINDOW]
        yw = yaw[i : i + SCOOP_DETECT_WINDOW]
        zz = z[i : i + SCOOP_DETECT_WINDOW]
        dp = dpitch[i : i + SCOOP_DETECT_WINDOW]
        if len(r) == 0:
            continue
        if np.std(r) > 5.0:
            continue
        m = np.mean(r)
        if not ((160.0 <= m <= 200.0) or (-200.0 <= m <= -160.0)):
            continue
        if np.std(yw) > 5.0:
            continue
        if np.mean(zz) > 255.0:
            continue
        if np.sum(dp > 0) < int(0.6 * SCOOP_DETECT_WINDOW):
            continue
        return min(i + SCOOP_ANCHOR_OFFSET, n - 1)
    return None


def label_episode(df, ep):
    state = np.stack(df["observation.state"].to_numpy()).astype(np.float64)
    grip = df["observation.gripper_position"].to_numpy()
    if grip.dtype == object:
        grip = np.stack(grip)[:, 0]
    grip = grip.astype(np.float64)
    z = state[:, 2]
    roll = np.mod(state[:, 3], 360.0)  # the recorder's "mod 360" convention, as labelers/xarm_samples.yaml
    pitch, yaw = state[:, 4], state[:, 5]
    n = len(df)

    flag_col = "observation.human_event" if "observation.human_event" in df.columns else "human_event"
    tap = grab = scoop = pour = place = None
    if flag_col in df.columns:
        he = df[flag_col].to_numpy()
        if he.dtype == object:
            he = np.stack(he)[:, 0]
        idx = np.where(he == 1.0)[0]
        if len(idx) > 1:
            print(f"WARNING: {len(idx)} human_event markers; mem10 expects 1 (using the first)", file=sys.stderr)
        if len(idx) > 0:
            tap = int(idx[0])
    closes, opens = gripper_crossings(grip)
    if tap is not None:
        after = [c for c in closes if c > tap]
        if after:
            grab = closed_plateau(grip, after[0])
    if grab is not None:
        scoop = detect_scoop(roll, yaw, z, pitch, grab)
    if scoop is not None:
        lo, hi = scoop + 150, min(scoop + 450, n)
        if lo < hi:
            pour = lo + int(np.argmin(roll[lo:hi]))
    ref = scoop if scoop is not None else grab
    if ref is not None:
        after = [o for o in opens if o > ref]
        if after:
            place = after[0]

    triggers = {0: tap, 1: grab, 2: scoop, 3: pour, 4: place}
    for k, v in triggers.items():
        if v is None:
            print(f"MISSING: episode {ep} {EVENTS[k]}", file=sys.stderr)
    tb, tf = TRANSITION_BACK, TRANSITION_FORWARD
    windows = {0: (TAP_BACK, TAP_FORWARD), 1: (tb - 5, tf - 30), 2: (tb - 30, tf + 10), 3: (tb + 15, tf - 30), 4: (tb, tf - 30)}
    labels = np.full(n, -1, dtype=np.int64)
    for k in range(5):
        t = triggers[k]
        if t is None:
            continue
        back, fwd = windows[k]
        a, b = max(0, t - back), min(n - 1, t + fwd)
        if a <= b:
            labels[a : b + 1] = k
    acts = sorted([(triggers[k] + windows[k][1] + 1, EVENTS[k]) for k in range(5) if triggers[k] is not None], key=lambda x: x[0])
    history = []
    for f in range(n):
        shown = [p for (a, p) in acts if a <= f]
        history.append("History: " + ", ".join(shown) if shown else "History: none")
    df = df.copy()
    df["labels"] = labels
    df["phase_history"] = history
    return df, {EVENTS[k]: triggers[k] for k in range(5)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--out")
    ap.add_argument("--events-json")
    a = ap.parse_args()
    files = sorted(glob.glob(os.path.join(a.dataset, "data", "chunk-*", "episode_*.parquet")))
    if not files:
        sys.exit(f"no data/chunk-*/episode_*.parquet under {a.dataset}")
    t0 = time.perf_counter()
    frames = 0
    events = {}
    for p in files:
        df = pd.read_parquet(p)
        ep = int(df["episode_index"].iloc[0]) if "episode_index" in df.columns else int(os.path.basename(p)[8:14])
        out, ev = label_episode(df, ep)
        frames += len(out)
        events[ep] = ev
        if a.out:
            dst = os.path.join(a.out, os.path.relpath(p, a.dataset))
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            out.to_parquet(dst, index=False)
    dt = time.perf_counter() - t0
    if a.events_json:
        with open(a.events_json, "w") as f:
            json.dump(events, f, indent=1, sort_keys=True)
    print(f"episodes={len(files)} frames={frames} seconds={dt:.3f}")


if __name__ == "__main__":
    main()
