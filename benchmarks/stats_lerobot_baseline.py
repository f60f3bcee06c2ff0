#!/usr/bin/env python3
"""Baseline: LeRobot stats the way lerobot's recompute-stats path computes them (lerobot is too heavy to
install, so its functions' math is re-implemented in sim/unimem_sim/lerobot_stats.py, operation for
operation).

    python benchmarks/stats_lerobot_baseline.py DIR [--out stats.json] [--numpy-out exact.json]
           [--quantile-agg envelope|weighted] [--features recompute|all] [--engine pandas|pyarrow]

lerobot path (`dataset_tools.recompute_stats`, lerobot HEAD; CLI `lerobot-edit-dataset --operation.type
recompute_stats`): for every `data/*/*.parquet` (sorted), `pd.read_parquet`, then per episode
`df[df.episode_index == e]`, `np.stack` of each numeric column, `compute_episode_stats` (a
RunningQuantileStats per feature: float32 mean / mean-of-squares / min / max and a 5000-bin histogram
per dimension), then `aggregate_stats` over all episodes (count-weighted mean, parallel variance;
quantiles: HEAD's min/max envelope, or 0.6.1's count-weighted mean with --quantile-agg weighted).
It skips images/videos and the index columns (timestamp, frame_index, episode_index, index,
task_index) unless --features all.

Prints the elapsed time and rows/s of that path, and writes its result in lerobot's stats.json format
(--out). --numpy-out additionally writes exact float64 numpy stats over all rows (np.min/max/mean/std,
np.quantile linear) for comparing another implementation against "numpy's" values; that pass is timed
separately and is not part of the baseline.
"""
from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim"))
from unimem_sim import lerobot_stats as ls  # noqa: E402

META_KEYS = {"index", "episode_index", "task_index", "frame_index", "timestamp"}


def features_to_compute(features: dict, which: str) -> dict:
    return {k: v for k, v in features.items()
            if v["dtype"] not in ("image", "video", "string", "language") and (which == "all" or k not in META_KEYS)}


def episode_stats_v30(episode_data: dict) -> dict:
    return {k: ls.vector_stats_v30(v) for k, v in episode_data.items()}


def run_pandas(files, keys):
    import pandas as pd

    all_stats, rows = [], 0
    for p in files:
        df = pd.read_parquet(p)
        rows += len(df)
        for ep in sorted(df["episode_index"].unique()):
            ep_df = df[df["episode_index"] == ep]
            data = {}
            for k in keys:
                if k in ep_df.columns:
                    values = ep_df[k].values
                    data[k] = np.stack(values) if hasattr(values[0], "__len__") else np.array(values)
            all_stats.append(episode_stats_v30(data))
    return all_stats, rows


def run_pyarrow(files, keys):
    """Same per-episode work without pandas (for machines without it); not lerobot's exact I/O path."""
    all_stats, rows = [], 0
    for p in files:
        t = pq.read_table(p, columns=[k for k in keys] + ["episode_index"])
        rows += t.num_rows
        epi = t["episode_index"].to_numpy()
        cols = {}
        for k in keys:
            c = t[k].combine_chunks()
            if pa.types.is_fixed_size_list(c.type) or pa.types.is_list(c.type) or pa.types.is_large_list(c.type):
                cols[k] = np.asarray(c.flatten().to_numpy(zero_copy_only=False)).reshape(t.num_rows, -1)
            else:
                cols[k] = c.to_numpy(zero_copy_only=False)
        for ep in np.unique(epi):
            m = epi == ep
            all_stats.append(episode_stats_v30({k: v[m] for k, v in cols.items()}))
    return all_stats, rows


def numpy_exact(files, keys):
    """Exact float64 stats over all rows of every feature."""
    acc = {k: [] for k in keys}
    for p in files:
        t = pq.read_table(p, columns=keys)
        for k in keys:
            c = t[k].combine_chunks()
            if pa.types.is_fixed_size_list(c.type) or pa.types.is_list(c.type) or pa.types.is_large_list(c.type):
                acc[k].append(np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(t.num_rows, -1))
            else:
                acc[k].append(np.asarray(c.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, 1))
    out = {}
    for k, parts in acc.items():
        a = np.concatenate(parts)
        st = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0), "count": np.array([len(a)])}
        for q, key in zip(ls.QUANTILES, ls.QKEYS):
            st[key] = np.quantile(a, q, axis=0)
        out[k] = st
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="lerobot recompute-stats baseline (timing + stats.json)")
    ap.add_argument("dir")
    ap.add_argument("--out", help="write the lerobot-path stats here (lerobot stats.json format)")
    ap.add_argument("--numpy-out", help="also write exact float64 numpy stats here")
    ap.add_argument("--quantile-agg", default="envelope", choices=["envelope", "weighted"],
                    help="quantile aggregation: lerobot HEAD envelope (default) or 0.6.1 count-weighted mean")
    ap.add_argument("--features", default="recompute", choices=["recompute", "all"],
                    help="recompute: what recompute_stats computes (no index columns); all: every numeric feature")
    ap.add_argument("--engine", default="pandas", choices=["pandas", "pyarrow"])
    a = ap.parse_args(argv)
    root = Path(a.dir)
    info_p = root / "meta" / "info.json"
    if not info_p.is_file():
        print(f"ERROR: {info_p}: missing", file=sys.stderr)
        return 1
    info = json.loads(info_p.read_text())
    feats = features_to_compute(info["features"], a.features)
    keys = list(feats)
    files = sorted(glob.glob(str(root / "data" / "*" / "*.parquet")))
    if not files:
        print(f"ERROR: {root / 'data'}: no parquet files", file=sys.stderr)
        return 1
    if a.engine == "pandas":
        try:
            import pandas  # noqa: F401
        except ImportError:
            print("ERROR: pandas is not installed (pip install -r benchmarks/requirements.txt, or --engine pyarrow)",
                  file=sys.stderr)
            return 1
    t0 = time.perf_counter()
    eps, rows = (run_pandas if a.engine == "pandas" else run_pyarrow)(files, keys)
    t1 = time.perf_counter()
    stats = ls.aggregate(eps, a.quantile_agg)
    t2 = time.perf_counter()
    el = t2 - t0
    print(f"lerobot recompute-stats path ({a.engine}, quantiles {a.quantile_agg}): {rows} rows, {len(eps)} episodes, "
          f"{len(files)} files, features {keys}")
    print(f"elapsed_s={el:.3f} (per-episode {t1 - t0:.3f} s, aggregation {t2 - t1:.3f} s) rows_per_s={rows / el:.0f}")
    if a.out:
        Path(a.out).write_text(json.dumps(ls.to_jsonable(stats), indent=4))
        print(f"wrote {a.out}")
    if a.numpy_out:
        t3 = time.perf_counter()
        ex = numpy_exact(files, keys)
        t4 = time.perf_counter()
        Path(a.numpy_out).write_text(json.dumps(ls.to_jsonable(ex), indent=4))
        print(f"numpy exact float64 stats: elapsed_s={t4 - t3:.3f} rows_per_s={rows / (t4 - t3):.0f}; wrote {a.numpy_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
