#!/usr/bin/env python3
"""`unimem stats` against lerobot 0.6.1's own stats path (issue #21), with an exactness check.

    BIN=.../release/unimem RUNS=5 .venv-parity312/bin/python benchmarks/stats_vs_lerobot.py \
        [--dataset out/bench/xarm_1000_v30] [--out out/bench/stats_vs_lerobot.json] [--cli]

Peer: lerobot 0.6.1 itself, not a re-implementation. The entry point lerobot uses to (re)compute a
dataset's stats is `lerobot.datasets.dataset_tools.recompute_stats(dataset)`; the CLI
`lerobot-edit-dataset --operation.type recompute_stats` (scripts/lerobot_edit_dataset.py,
handle_recompute_stats) copies or opens the dataset as a `LeRobotDataset` and calls exactly that function
with its defaults (skip_image_video=True, relative_action=False). recompute_stats reads every
data/*/*.parquet with pandas, splits it per episode, runs `compute_stats.compute_episode_stats` (one
RunningQuantileStats per feature: float32 mean / mean of squares, 5000-bin histograms) and
`compute_stats.aggregate_stats` (count-weighted mean, parallel variance, count-weighted mean of the
per-episode histogram quantiles), then writes meta/stats.json. The timed peer span is that one call on an
already opened LeRobotDataset: Python start-up, `import lerobot` and LeRobotDataset's open (which converts
the parquet into an HF datasets arrow cache) are left out, so the peer is timed at its cheapest. The open
time is recorded in the notes.

Ours: the release `unimem stats` as a whole process (open, read, stats of every numeric feature including
the index columns, which recompute_stats skips, and writing stats.json + norm_stats.json).

Second row: `unimem bench dataset --repeat 1 --json`, which times, in one process, a bare parquet scan of
the numeric columns (decode every column once, no conversion) and unimem's stats on the same columns;
the goal is stats <= 1.5x that scan (goal_speedup 0.667).

--cli adds a third row: the whole `lerobot-edit-dataset --operation.type recompute_stats
--operation.overwrite true` process (in place on the working copy: start-up, import, open, compute, write)
against the whole `unimem stats` process, i.e. what a user waits for at the command line.

Both sides are interleaved RUNS times (env RUNS, default 5). lerobot's recompute_stats writes the
dataset's meta/stats.json, so it runs on a working copy: meta/ copied, data/ a symlink to the dataset's
(nothing in the dataset is written). HF_HUB_OFFLINE/HF_DATASETS_OFFLINE are set: the dataset is opened
from its local root only.

Exactness (checks): unimem's and lerobot's stats.json against exact float64 numpy over all rows
(np.min/max/mean/std, np.quantile linear), for the features recompute_stats computes. Differences are
per dimension, absolute and scaled by the dimension's magnitude max(|min|, |max|).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Must be set before lerobot / huggingface_hub / datasets are imported: they read them at import.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

STATS = ["min", "max", "mean", "std"]
QUANTILES = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)]


from bench_common import WarningLog, default_bin  # noqa: E402  (benchmarks/ is on sys.path)


def numpy_exact(root: Path, keys: list[str]) -> dict:
    """Float64 numpy stats over all rows: the reference both implementations are held against."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for p in sorted(glob.glob(str(root / "data" / "*" / "*.parquet"))):
        t = pq.read_table(p, columns=keys)
        for k in keys:
            c = t[k].combine_chunks()
            if pa.types.is_fixed_size_list(c.type) or pa.types.is_list(c.type) or pa.types.is_large_list(c.type):
                a = np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(t.num_rows, -1)
            else:
                a = np.asarray(c.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, 1)
            parts[k].append(a)
    out = {}
    for k, ps in parts.items():
        a = np.concatenate(ps)
        st = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0), "count": len(a)}
        for name, q in QUANTILES:
            st[name] = np.quantile(a, q, axis=0)
        out[k] = st
    return out


def diff(got: dict, ref: dict, names: list[str], scale_ref: dict | None = None) -> dict:
    """Max absolute and magnitude-scaled difference per stat over all features and dimensions.

    The scale comes from scale_ref (default ref), so two approximations can be compared on the
    exact data's magnitudes."""
    scale_ref = scale_ref or ref
    res = {}
    for n in names:
        worst_abs, worst_scaled, where = 0.0, 0.0, None
        for k, r in ref.items():
            if k not in got or n not in got[k]:
                continue
            g = np.asarray(got[k][n], dtype=np.float64).reshape(-1)
            e = np.asarray(r[n], dtype=np.float64).reshape(-1)
            sr = scale_ref[k]
            scale = np.maximum(np.maximum(np.abs(np.asarray(sr["min"])), np.abs(np.asarray(sr["max"]))).reshape(-1),
                               1e-300)
            d = np.abs(g - e)
            s = d / scale
            if d.max() > worst_abs:
                worst_abs = float(d.max())
            if s.max() > worst_scaled:
                worst_scaled, where = float(s.max()), f"{k}[{int(s.argmax())}]"
        res[n] = {"max_abs": worst_abs, "max_scaled": worst_scaled, "worst_at": where}
    return res


def quantile_range_error(got: dict, ref: dict) -> dict:
    """Quantile error as a share of each dimension's range: what a histogram approximation costs."""
    res = {}
    for n, _ in QUANTILES:
        worst, where = 0.0, None
        for k, r in ref.items():
            if k not in got or n not in got[k]:
                continue
            g = np.asarray(got[k][n], dtype=np.float64).reshape(-1)
            e = np.asarray(r[n], dtype=np.float64).reshape(-1)
            rng = (np.asarray(r["max"]) - np.asarray(r["min"])).reshape(-1)
            s = np.where(rng > 0, np.abs(g - e) / np.where(rng > 0, rng, 1), np.abs(g - e))
            if s.max() > worst:
                worst, where = float(s.max()), f"{k}[{int(s.argmax())}]"
        res[n] = {"max_share_of_range": worst, "worst_at": where}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default="out/bench/xarm_1000_v30")
    ap.add_argument("--out", default=None, help="result JSON (the #21 benchmark schema)")
    ap.add_argument("--cli", action="store_true",
                    help="add a row timing the whole lerobot-edit-dataset --operation.type recompute_stats process "
                         "(in place on the working copy) against the whole unimem stats process")
    a = ap.parse_args(argv)
    runs = int(os.environ.get("RUNS", "5"))
    bin_ = default_bin()
    root = Path(a.dataset).resolve()
    info_p = root / "meta" / "info.json"
    if not info_p.is_file():
        print(f"ERROR: {info_p} missing. Make it with:\n  UNIMEM_BIN={bin_} .venv/bin/python tools/gen_samples.py "
              f"--only xarm --out {root.parent} --name {root.name} --episodes 1000 --frames 1200 --no-video "
              "--version v3.0", file=sys.stderr)
        return 1
    if not os.access(bin_, os.X_OK):
        print(f"ERROR: {bin_}: not an executable (set BIN)", file=sys.stderr)
        return 1
    info = json.loads(info_p.read_text())
    version = info["codebase_version"]
    notes = []

    work = Path(tempfile.mkdtemp(prefix="stats_vs_lerobot."))
    os.environ.setdefault("HF_LEROBOT_HOME", str(work / "lerobot_home"))
    os.environ.setdefault("HF_DATASETS_CACHE", str(work / "hf_datasets"))
    try:
        lr_root = work / "dataset"
        lr_root.mkdir()
        shutil.copytree(root / "meta", lr_root / "meta")
        (lr_root / "data").symlink_to(root / "data", target_is_directory=True)
        ours_out = work / "unimem_stats"

        t0 = time.perf_counter()
        import lerobot
        from lerobot.datasets.dataset_tools import recompute_stats
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        t1 = time.perf_counter()
        warned = WarningLog()
        try:
            ds = LeRobotDataset(f"local/{root.name}", root=lr_root)
            notes += [f"lerobot warned while opening: {w}" for w in warned.done()]
        except Exception as e:  # the error itself is the finding; report it exactly
            print(f"ERROR: lerobot {lerobot.__version__} LeRobotDataset cannot open {root} ({version}): "
                  f"{type(e).__name__}: {e}", file=sys.stderr)
            return 2
        t2 = time.perf_counter()
        notes.append(f"lerobot {lerobot.__version__}: import lerobot {t1 - t0:.2f} s and LeRobotDataset open "
                     f"{t2 - t1:.2f} s (first open; converts the parquet to an HF arrow cache) are not in peer_s")

        # recompute_stats's own feature choice, so the exactness check covers what lerobot computes
        meta_keys = {"index", "episode_index", "task_index", "frame_index", "timestamp"}
        keys = [k for k, v in ds.meta.features.items()
                if v["dtype"] not in ("image", "video", "string") and k not in meta_keys]

        cli = [str(Path(sys.executable).parent / "lerobot-edit-dataset"),
               "--repo_id", f"local/{root.name}", "--root", str(lr_root),
               "--new_repo_id", f"local/{root.name}", "--new_root", str(lr_root),
               "--operation.type", "recompute_stats", "--operation.overwrite", "true"]
        ours_s, peer_s, bench_stats_s, bench_scan_s, cli_s = [], [], [], [], []
        bench = None
        for i in range(runs):
            if ours_out.exists():
                shutil.rmtree(ours_out)
            s = time.perf_counter()
            subprocess.run([bin_, "stats", "--dataset", str(root), "--out", str(ours_out), "-q"],
                           check=True, stdout=subprocess.DEVNULL)
            ours_s.append(time.perf_counter() - s)

            s = time.perf_counter()
            recompute_stats(ds)
            peer_s.append(time.perf_counter() - s)

            if a.cli:
                s = time.perf_counter()
                subprocess.run(cli, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                cli_s.append(time.perf_counter() - s)

            r = subprocess.run([bin_, "bench", "dataset", "--dataset", str(root), "--repeat", "1", "--json"],
                               check=True, capture_output=True, text=True)
            bench = json.loads(r.stdout)
            bench_stats_s.append(bench["stats_s"])
            bench_scan_s.append(bench["bare_scan_s"])
            print(f"run {i + 1}/{runs}: unimem stats {ours_s[-1]:.3f} s, lerobot recompute_stats {peer_s[-1]:.3f} s, "
                  f"bench: stats {bench_stats_s[-1]:.3f} s, bare scan {bench_scan_s[-1]:.3f} s"
                  + (f", lerobot-edit-dataset process {cli_s[-1]:.3f} s" if a.cli else ""), flush=True)

        # exactness: both written stats.json files against float64 numpy
        ours_stats = json.loads((ours_out / "stats.json").read_text())
        lr_stats = json.loads((lr_root / "meta" / "stats.json").read_text())
        ref = numpy_exact(root, keys)
        names = STATS + [q for q, _ in QUANTILES]
        counts_ok = all(int(np.asarray(ours_stats[k]["count"]).reshape(-1)[0]) == ref[k]["count"]
                        == int(np.asarray(lr_stats[k]["count"]).reshape(-1)[0]) for k in keys)
        u = diff(ours_stats, ref, names)
        lr = diff(lr_stats, ref, names)
        ul = diff(ours_stats, {k: lr_stats[k] for k in keys}, names, scale_ref=ref)
        exact = all(u[n]["max_scaled"] <= 1e-12 for n in names) and counts_ok
        checks = {
            "features": keys,
            "rows": ref[keys[0]]["count"],
            "counts_equal": counts_ok,
            "reference": "float64 numpy over all rows: np.min/max/mean/std (ddof 0), np.quantile (linear)",
            "scaled": "|a - b| / max(|min|, |max|) of the dimension; float32 rounding is ~6e-8",
            "unimem_vs_numpy": u,
            "lerobot_vs_numpy": lr,
            "unimem_vs_lerobot": ul,
            "lerobot_quantile_error_share_of_range": quantile_range_error(lr_stats, ref),
            "unimem_exact": exact,
        }

        med = statistics.median
        rows_n = bench["rows"] if bench else None
        eps = info["total_episodes"]
        result = {
            "name": "stats",
            "title": "unimem stats vs lerobot 0.6.1 recompute_stats, and vs a bare parquet scan",
            "dataset": str(Path(a.dataset)),
            "runs": runs,
            "rows": [
                {"metric": f"stats, {eps:,} episodes {version}",
                 "ours": "unimem stats (release, whole process incl. writing stats.json + norm_stats.json)",
                 "peer": f"lerobot {lerobot.__version__} dataset_tools.recompute_stats (the body of "
                         "lerobot-edit-dataset --operation.type recompute_stats; dataset already open)",
                 "ours_s": ours_s, "peer_s": peer_s, "goal_speedup": 10.0},
                {"metric": "stats vs bare scan",
                 "ours": "unimem stats (unimem bench dataset: stats_s)",
                 "peer": "bare parquet scan of the numeric columns (unimem bench dataset: bare_scan_s)",
                 "ours_s": bench_stats_s, "peer_s": bench_scan_s, "goal_speedup": 0.667},
            ],
            "checks": checks,
            "notes": notes + [
                f"{rows_n} rows, {bench['numeric_features'] if bench else '?'} numeric features, "
                f"unimem threads {bench['threads'] if bench else '?'}; lerobot's path is single-threaded "
                f"(pandas + numpy), on a machine with {os.cpu_count()} cores",
                "unimem stats computes every numeric feature (index columns too); recompute_stats skips "
                "timestamp, frame_index, episode_index, index, task_index",
                "lerobot 0.6.1 quantiles are the count-weighted mean of per-episode 5000-bin histogram "
                "quantiles; unimem's are exact over the dataset (numpy linear)",
            ],
        }
        if a.cli:
            result["rows"].append(
                {"metric": f"stats end to end, {eps:,} episodes {version}",
                 "ours": "unimem stats (release, whole process)",
                 "peer": f"lerobot {lerobot.__version__} lerobot-edit-dataset --operation.type recompute_stats "
                         "--operation.overwrite true (whole process: Python, import, open, compute, write)",
                 "ours_s": ours_s, "peer_s": cli_s, "goal_speedup": 10.0})
        s1 = med(peer_s) / med(ours_s)
        s2 = med(bench_scan_s) / med(bench_stats_s)
        print(f"== stats, {eps} episodes {version}, {rows_n} rows, median of {runs}")
        print(f"unimem stats            {med(ours_s):8.3f} s")
        print(f"lerobot recompute_stats {med(peer_s):8.3f} s  -> unimem {s1:.1f}x faster (goal >= 10x)")
        print(f"unimem stats (bench)    {med(bench_stats_s):8.3f} s  = {1 / s2:.2f}x a bare scan "
              f"({med(bench_scan_s):.3f} s; goal <= 1.5x)")
        print(f"exactness: unimem vs numpy float64 max scaled diff "
              f"{max(u[n]['max_scaled'] for n in names):.2e} (exact: {exact}); lerobot vs numpy: "
              f"mean {lr['mean']['max_scaled']:.2e}, std {lr['std']['max_scaled']:.2e}, quantiles up to "
              f"{max(v['max_share_of_range'] for v in checks['lerobot_quantile_error_share_of_range'].values()):.2e}"
              " of the range")
        if a.cli:
            print(f"lerobot-edit-dataset    {med(cli_s):8.3f} s  (whole process) -> unimem {med(cli_s) / med(ours_s):.1f}x")
        if a.out:
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            Path(a.out).write_text(json.dumps(result, indent=2) + "\n")
            print(f"wrote {a.out}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
