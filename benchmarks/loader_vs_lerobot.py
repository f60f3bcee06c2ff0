#!/usr/bin/env python3
"""`unimem samples` loader against lerobot 0.6.1's LeRobotDataset + torch DataLoader (issue #21).

    BIN=.../release/unimem RUNS=5 BATCHES=10 .venv-parity312/bin/python benchmarks/loader_vs_lerobot.py \
        [--dataset out/labeled/xarm_tapscooppour_v30] [--task TapScoopPour] [--threads 2] \
        [--out out/bench/loader_vs_lerobot.json]

Ours: `unimem samples --bench BATCHES --threads T --plans-out PLANS` (batch 44, 224x224 letterbox, K=4 slots
per camera: keyframes of the past events + the current frame, black pads). Its own report line
"bench: N samples in S s" is ours_s (the loader's time; opening the dataset is before it).

Peer: the same samples (PLANS: per sample and camera, the source frame of every slot, null = black pad)
loaded through lerobot 0.6.1 itself, in a torch Dataset read by torch.utils.data.DataLoader(batch_size=44,
num_workers=T), T = unimem's thread count, so both use the same cores. Each planned frame goes through
LeRobotDataset, opened offline from its local root (HF_HUB_OFFLINE=1; root= given; nothing is downloaded),
with the video backend it picks by default (get_safe_default_video_backend: torchcodec when it loads,
else pyav; the one used is recorded in the JSON). Two ways of asking lerobot for the frames, one row each:

  item   `LeRobotDataset[index]` once per distinct planned frame of a sample (the current frame serves both
         cameras; a keyframe only the camera that planned it). This is how the reference's
         EventMemoryDataset loads keyframes (one item load per frame), through the public API; every
         item decodes all cameras at that frame plus the parquet row.
  video  per camera, one `lerobot.datasets.video_utils.decode_video_frames(path, timestamps, tolerance,
         backend, return_uint8=True)` call with all of that camera's planned timestamps, the call
         LeRobotDataset's reader makes for delta_timestamps queries (paths, from_timestamp and
         timestamps from the dataset's own metadata). Fewer decodes: lerobot's cheapest route.

Every decoded frame is letterboxed like unimem's: bilinear resize to fit 224x224 keeping the aspect
(unimem's fit_size: ratio = max(w/224, h/224), size = int(w/ratio) x int(h/ratio)), centred on black;
uint8, a batch is [B, cameras, K, 3, 224, 224]. Only planned frames are resized (the cheapest for lerobot).

Both sides are interleaved RUNS times (env RUNS, default 5). After the runs a check decodes the frame
pattern drawn into the generated videos (sim/unimem_sim/frame_pattern.py: frame_index, episode_index,
camera in rows 0-31) from the frames lerobot returned, to confirm both sides load the same frames.

Needs a v3.0 dataset: lerobot 0.6.1 refuses v2.1 (BackwardCompatibilityError). Make the labeled v3.0
xArm sample with:
  UNIMEM_BIN=$BIN .venv/bin/python tools/gen_samples.py --only xarm --out out/bench \
      --name xarm_tapscooppour_v30 --version v3.0
  $BIN label --task TapScoopPour --dataset out/bench/xarm_tapscooppour_v30 \
      --out out/labeled/xarm_tapscooppour_v30 --overwrite
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Read at import by huggingface_hub / datasets: set first so nothing can reach the Hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import torch  # noqa: E402
from torch.utils.data import DataLoader, Dataset  # noqa: E402
from torchvision.transforms.v2 import functional as TF  # noqa: E402
from torchvision.transforms import InterpolationMode  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SIZE = 224
BATCH = 44


from bench_common import WarningLog, default_bin  # noqa: E402  (benchmarks/ is on sys.path)


def letterbox(img: torch.Tensor) -> torch.Tensor:
    """uint8 [3, h, w] -> uint8 [3, 224, 224], as unimem's fit_size + resize_bilinear + pad_into."""
    _, h, w = img.shape
    ratio = max(w / SIZE, h / SIZE)
    nw, nh = min(max(int(w / ratio), 1), SIZE), min(max(int(h / ratio), 1), SIZE)
    if (nw, nh) != (w, h):
        img = TF.resize(img, [nh, nw], interpolation=InterpolationMode.BILINEAR, antialias=True)
    out = torch.zeros((3, SIZE, SIZE), dtype=torch.uint8)
    top, left = (SIZE - nh) // 2, (SIZE - nw) // 2
    out[:, top:top + nh, left:left + nw] = img
    return out


def to_uint8(img: torch.Tensor) -> torch.Tensor:
    # LeRobotDataset items are float32 in [0, 1] unless return_uint8 was asked for
    return img if img.dtype == torch.uint8 else (img * 255.0).round_().clamp_(0, 255).to(torch.uint8)


class PlannedSamples(Dataset):
    """One item = one unimem sample plan, its frames fetched through lerobot."""

    def __init__(self, lr_dataset, plans: list[dict], mode: str, keep_raw: bool = False):
        self.ds = lr_dataset
        self.plans = plans
        self.mode = mode
        self.keep_raw = keep_raw
        self.cams = list(lr_dataset.meta.video_keys)
        self.fps = lr_dataset.meta.fps
        # timestamps column once, straight from the arrow table (cheap, read-only, shared after fork)
        self.ts = lr_dataset.hf_dataset.data.column("timestamp").to_numpy()

    def __len__(self):
        return len(self.plans)

    def _raw_item(self, plan):
        ep = self.ds.meta.episodes[plan["episode"]]
        base = ep["dataset_from_index"]
        raw = [[None] * len(f) for f in plan["frames"]]
        if self.mode == "item":
            need: dict[int, list[tuple[int, int]]] = {}
            for ci, slots in enumerate(plan["frames"]):
                for si, f in enumerate(slots):
                    if f is not None:
                        need.setdefault(f, []).append((ci, si))
            for f, where in need.items():
                item = self.ds[base + f]
                for ci, si in where:
                    raw[ci][si] = to_uint8(item[self.cams[ci]])
        else:
            from lerobot.datasets.video_utils import decode_video_frames

            for ci, slots in enumerate(plan["frames"]):
                idx = [si for si, f in enumerate(slots) if f is not None]
                if not idx:
                    continue
                cam = self.cams[ci]
                path = self.ds.root / self.ds.meta.get_video_file_path(plan["episode"], cam)
                from_ts = ep[f"videos/{cam}/from_timestamp"]
                query = [from_ts + float(self.ts[base + slots[si]]) for si in idx]
                frames = decode_video_frames(path, query, self.ds.tolerance_s, self.ds._video_backend,
                                             return_uint8=True)
                for j, si in enumerate(idx):
                    raw[ci][si] = frames[j]
        return raw

    def __getitem__(self, i):
        raw = self._raw_item(self.plans[i])
        black = torch.zeros((3, SIZE, SIZE), dtype=torch.uint8)
        out = torch.stack([torch.stack([black if r is None else letterbox(r) for r in cam]) for cam in raw])
        if self.keep_raw:
            return out, raw
        return out


def run_unimem(bin_, dataset, task, batches, threads, plans_path):
    cmd = [bin_, "samples", "--dataset", dataset, "--task", task, "--draws", "0", "--bench", str(batches),
           "--threads", str(threads), "--plans-out", plans_path]
    r = subprocess.run(cmd, check=True, capture_output=True, text=True)
    lines = [l for l in r.stdout.splitlines() if l.startswith("bench")]
    m = re.search(r"bench: (\d+) samples in ([0-9.]+)s", "\n".join(lines))
    if not m:
        raise RuntimeError(f"no bench line in unimem's output:\n{r.stdout}\n{r.stderr}")
    return int(m.group(1)), float(m.group(2)), lines


def run_peer(lr_ds, plans, mode, workers):
    loader = DataLoader(PlannedSamples(lr_ds, plans, mode), batch_size=BATCH, num_workers=workers,
                        shuffle=False)
    t0 = time.perf_counter()
    n = 0
    for b in loader:
        n += b.shape[0]
    return n, time.perf_counter() - t0


def check_frames(lr_ds, plans, mode, limit):
    """Frame pattern of the frames lerobot returned vs the plan (single process, after the timed runs)."""
    sys.path.insert(0, str(REPO / "sim"))
    from unimem_sim.frame_pattern import decode_unimem, pattern_fits

    ds = PlannedSamples(lr_ds, plans[:limit], mode, keep_raw=True)
    checked, bad, skipped = 0, [], 0
    for i in range(len(ds)):
        _, raw = ds[i]
        p = plans[i]
        for ci, cam in enumerate(raw):
            for si, img in enumerate(cam):
                if img is None:
                    continue
                hwc = img.permute(1, 2, 0).numpy()
                if not pattern_fits("unimem", hwc.shape[0], hwc.shape[1]):
                    skipped += 1
                    continue
                d = decode_unimem(hwc)
                want = (p["frames"][ci][si], p["episode"] % (1 << (hwc.shape[1] // 8 - 2)), ci)
                got = (d["frame_index"], d["episode_index"], d["camera"])
                checked += 1
                if got != want and len(bad) < 5:
                    bad.append({"sample": i, "camera": ci, "slot": si, "want": want, "got": got})
                elif got != want:
                    bad.append(None)
    return {"mode": mode, "samples": len(ds), "frames_checked": checked, "frames_without_pattern": skipped,
            "mismatches": len(bad), "first_mismatches": [b for b in bad if b][:5]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default="out/labeled/xarm_tapscooppour_v30")
    ap.add_argument("--task", default="TapScoopPour")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("THREADS", "2")))
    ap.add_argument("--modes", default="item,video", help="peer modes to time: item, video")
    ap.add_argument("--check-samples", type=int, default=44, help="samples whose frames are pattern-checked")
    ap.add_argument("--out", default=None, help="result JSON (the #21 benchmark schema)")
    a = ap.parse_args(argv)
    runs = int(os.environ.get("RUNS", "5"))
    batches = int(os.environ.get("BATCHES", "10"))
    bin_ = default_bin()
    modes = [m for m in a.modes.split(",") if m]
    root = Path(a.dataset).resolve()
    if not (root / "meta" / "info.json").is_file():
        print(f"ERROR: {root}/meta/info.json missing (see this script's docstring to make it)", file=sys.stderr)
        return 1
    info = json.loads((root / "meta" / "info.json").read_text())
    work = Path(tempfile.mkdtemp(prefix="loader_vs_lerobot."))
    os.environ.setdefault("HF_LEROBOT_HOME", str(work / "lerobot_home"))
    os.environ.setdefault("HF_DATASETS_CACHE", str(work / "hf_datasets"))
    plans_path = str(work / "plans.jsonl")

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    notes = []
    warned = WarningLog()
    try:
        t0 = time.perf_counter()
        lr_ds = LeRobotDataset(f"local/{root.name}", root=root)
        notes.append(f"LeRobotDataset open {time.perf_counter() - t0:.2f} s (not timed)")
        notes += [f"lerobot warned while opening: {w}" for w in warned.done()]
    except Exception as e:  # a dataset lerobot cannot read is the finding: say exactly why
        print(f"ERROR: lerobot {lerobot.__version__} LeRobotDataset cannot open {root} "
              f"({info.get('codebase_version')}): {type(e).__name__}: {e}", file=sys.stderr)
        shutil.rmtree(work, ignore_errors=True)
        return 2
    backend = lr_ds._video_backend

    ours_s, peer_s = [], {m: [] for m in modes}
    plans, unimem_lines, n_ours = None, None, None
    for i in range(runs):
        n_ours, s, unimem_lines = run_unimem(bin_, str(root), a.task, batches, a.threads, plans_path)
        ours_s.append(s)
        p = [json.loads(l) for l in open(plans_path) if l.strip()]
        if plans is None:
            plans = p
        elif p != plans:
            raise RuntimeError("unimem's plans changed between runs (the bench is meant to be deterministic)")
        msg = f"run {i + 1}/{runs}: unimem {n_ours} samples {s:.2f} s"
        for m in modes:
            n, t = run_peer(lr_ds, plans, m, a.threads)
            assert n == len(plans)
            peer_s[m].append(t)
            msg += f", lerobot {m} {t:.2f} s"
        print(msg, flush=True)

    checks = {"video_backend": backend, "samples": len(plans), "frames": [check_frames(lr_ds, plans, m, a.check_samples)
                                                                        for m in modes]}
    med = statistics.median
    peer_desc = {
        "item": f"lerobot {lerobot.__version__} LeRobotDataset[index] per planned frame ({backend}) + DataLoader",
        "video": f"lerobot {lerobot.__version__} video_utils.decode_video_frames per camera ({backend}) + DataLoader",
    }
    rows = [{"metric": f"loader, {len(plans)} samples ({batches} batches of {BATCH}), {m}",
             "ours": f"unimem samples --bench (release, {a.threads} threads)",
             "peer": peer_desc[m] + f", {a.threads} workers",
             "ours_s": ours_s, "peer_s": peer_s[m], "goal_speedup": 3.0} for m in modes]
    result = {
        "name": "loader",
        "title": "unimem samples vs lerobot 0.6.1 LeRobotDataset + torch DataLoader, same keyframe lookups",
        "dataset": a.dataset,
        "runs": runs,
        "rows": rows,
        "checks": checks,
        "notes": notes + [
            f"lerobot {lerobot.__version__}, torch {torch.__version__}, video backend {backend}; "
            f"dataset {info.get('codebase_version')}, {info['total_episodes']} episodes, {info['total_frames']} frames, "
            f"cameras {lr_ds.meta.video_keys}, {os.cpu_count()} cores",
            "unimem: " + " | ".join(unimem_lines),
            "both sides produce uint8 224x224 letterboxed frames, [B, cameras, K] per batch; unimem keeps decoded "
            "and resized frame caches across samples, lerobot has none (its torchcodec decoder objects are cached)",
        ],
    }
    print(f"== loader, {len(plans)} samples, batch {BATCH}, {a.threads} threads/workers, median of {runs}, "
          f"lerobot backend {backend}")
    print(f"unimem samples            {med(ours_s):7.2f} s  {len(plans) / med(ours_s):7.1f} samples/s")
    for m in modes:
        print(f"lerobot {m:<5}             {med(peer_s[m]):7.2f} s  {len(plans) / med(peer_s[m]):7.1f} samples/s"
              f"  -> unimem {med(peer_s[m]) / med(ours_s):.1f}x faster (goal >= 3x)")
    for c in checks["frames"]:
        print(f"frame check ({c['mode']}): {c['frames_checked']} frames of {c['samples']} samples, "
              f"{c['mismatches']} mismatches")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {a.out}")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
