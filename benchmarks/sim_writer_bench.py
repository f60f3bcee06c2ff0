#!/usr/bin/env python3
"""`unimem sim demos` throughput: the Rust writer (`unimem import --follow`) vs the legacy Python writer.

    git show c8e2bea:sim/unimem_sim/lerobot_writer.py > /tmp/legacy_lerobot_writer.py   # the old Python writer
    UNIMEM_BIN=target/release/unimem sim/.venv/bin/python benchmarks/sim_writer_bench.py \
        --task UpDown --episodes 4 --camera-size 128 --legacy-writer /tmp/legacy_lerobot_writer.py

Same tasks, seeds and camera size for both; each run records into a temp folder (removed). Prints one
JSON line per run: episodes/min and frames/s of the whole recording (render + write).
--synthetic skips the sim: the same generated frames (gradient + noise, T frames per episode) go
through each writer alone, to isolate the writer's cost.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim"))

from unimem_sim import record as rec  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="UpDown")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--camera-size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--legacy-writer", metavar="PY", help="the old Python writer's file (see above) for the baseline")
    ap.add_argument("--synthetic", type=int, metavar="T", help="no sim: T generated frames per episode")
    a = ap.parse_args()
    writers = ["python", "rust"] if a.legacy_writer else ["rust"]
    if a.synthetic:
        return synthetic(a, writers)
    for w in writers:
        if w == "python":
            LeRobotWriter = legacy_writer(a.legacy_writer)

            class Legacy(LeRobotWriter):  # the recorder's extra files, as the old recorder wrote them
                def add_extra_file(self, rel, data):
                    self._extra = getattr(self, "_extra", []) + [(rel, data)]

                def finalize(self):
                    root = super().finalize()
                    for rel, data in getattr(self, "_extra", []):
                        (root / rel).write_bytes(data)
                    return root

            rec._writer_class = lambda: Legacy
        else:
            from unimem_sim.unimem_writer import UnimemWriter

            rec._writer_class = lambda: UnimemWriter
        with tempfile.TemporaryDirectory() as tmp:
            info = rec.record(a.task, a.episodes, str(Path(tmp) / "ds"), seed=a.seed, camera_size=a.camera_size,
                              log=lambda *_: None)
        dt = info["seconds"]
        print(json.dumps({"writer": w, "task": a.task, "camera_size": a.camera_size, "episodes": a.episodes,
                          "frames": info["frames"], "seconds": round(dt, 2),
                          "episodes_per_min": round(60 * a.episodes / dt, 2),
                          "frames_per_s": round(info["frames"] / dt, 2)}), flush=True)
    return 0


def legacy_writer(path: str):
    """LeRobotWriter from the old module file, loaded inside the unimem_sim package (it imports lerobot_stats)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("unimem_sim._legacy_lerobot_writer", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.LeRobotWriter


def synthetic(a, writers) -> int:
    import time

    import numpy as np

    from unimem_sim.unimem_writer import UnimemWriter

    n, s = a.synthetic, a.camera_size
    rng = np.random.default_rng(a.seed)
    yy, xx = np.mgrid[0:s, 0:s]
    eps = []
    for e in range(a.episodes):
        base = ((xx + yy + 7 * e) % 256).astype(np.uint8)
        frames = np.stack([np.roll(base, f, axis=1) for f in range(n)])[..., None].repeat(3, axis=3)
        noise = rng.integers(0, 8, size=frames.shape, dtype=np.uint8)
        eps.append(({"observation.state": rng.normal(size=(n, 8)).astype(np.float32),
                     "action": rng.normal(size=(n, 7)).astype(np.float32)},
                    {"observation.images.image": frames + noise, "observation.images.wrist_image": frames[:, ::-1] + noise}))
    feats = rec.features("lerobot", s)
    for w in writers:
        cls = legacy_writer(a.legacy_writer) if w == "python" else UnimemWriter
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            wr = cls(str(Path(tmp) / "ds"), "v3.0", 10, "panda", feats)
            for cols, imgs in eps:
                wr.add_episode("t", cols, imgs)
            wr.finalize()
            dt = time.perf_counter() - t0
        print(json.dumps({"writer": w, "synthetic_frames": n, "camera_size": s, "episodes": a.episodes,
                          "seconds": round(dt, 2), "episodes_per_min": round(60 * a.episodes / dt, 2),
                          "frames_per_s": round(n * a.episodes / dt, 2)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
