"""Check unimem's stats.json against numpy on the same parquet data (pyarrow + numpy only).

usage: stats_numpy.py DATASET_DIR STATS_JSON [--rtol 1e-6]
Exits 1 and names the feature, stat and dimension on the first mismatch.
"""
import glob
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq


def main():
    root, stats_path = sys.argv[1], sys.argv[2]
    rtol = float(sys.argv[sys.argv.index("--rtol") + 1]) if "--rtol" in sys.argv else 1e-6
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    got = json.load(open(stats_path))
    files = sorted(glob.glob(os.path.join(root, "data", "*", "*.parquet")))
    table = pq.ParquetDataset(files).read() if len(files) > 1 else pq.read_table(files[0])
    checked = 0
    for name, feat in info["features"].items():
        if feat["dtype"] in ("video", "image", "string"):
            continue
        col = table.column(name).to_pylist()
        x = np.asarray(col, dtype=np.float64).reshape(len(col), -1)
        want = {
            "min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
            "q01": np.quantile(x, 0.01, axis=0), "q10": np.quantile(x, 0.10, axis=0),
            "q50": np.quantile(x, 0.50, axis=0), "q90": np.quantile(x, 0.90, axis=0),
            "q99": np.quantile(x, 0.99, axis=0),
        }
        if name not in got:
            sys.exit(f"stats.json has no entry for feature {name!r}")
        if got[name]["count"] != [x.shape[0]]:
            sys.exit(f"{name}: count {got[name]['count']} != {x.shape[0]}")
        for k, w in want.items():
            g = np.asarray(got[name][k], dtype=np.float64).reshape(-1)
            scale = np.maximum(np.abs(w), 1e-12)
            bad = np.abs(g - w) > rtol * scale + 1e-9
            if bad.any():
                d = int(np.argmax(bad))
                sys.exit(f"{name}.{k}[{d}]: unimem {g[d]!r} vs numpy {w[d]!r}")
            checked += 1
    print(f"stats match numpy: {checked} feature-stats checked, rtol {rtol}")


if __name__ == "__main__":
    main()
