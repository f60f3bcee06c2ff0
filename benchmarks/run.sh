#!/usr/bin/env bash
# Side-by-side benchmarks for the dataset and label stages, baselines run in the same command.
#   benchmarks/run.sh [UNIMEM_BIN]
# Generates the 1,000-episode TapScoopPour datasets (v2.1 and v3.0, ~1,200 frames an episode,
# parquet only) under out/bench/ if missing, then prints each measurement and the ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-${CARGO_TARGET_DIR:-$HOME/.cache/unimem/target}/release/unimem}
PY=${UNIMEM_PYTHON:-.venv/bin/python}
D=out/bench
for v in v2.1 v3.0; do
  name=xarm_1000_${v/./}
  [[ -f $D/$name/meta/info.json ]] || UNIMEM_BIN="$BIN" "$PY" tools/gen_samples.py --only xarm --out $D --name $name \
      --episodes 1000 --frames 1200 --no-video --version $v
done
for name in xarm_1000_v21 xarm_1000_v30; do
  echo "=== $name"
  "$BIN" bench dataset --dataset $D/$name --repeat 3 --json > $D/$name.dataset.json
  "$BIN" bench label --dataset $D/$name --repeat 3 --json > $D/$name.label.json
  "$PY" benchmarks/stats_lerobot_baseline.py $D/$name --out $D/$name.lerobot_stats.json > $D/$name.lerobot.txt
  "$PY" - "$D/$name" <<'PY'
import json, re, sys, time, subprocess
base = sys.argv[1]
d = json.load(open(base + ".dataset.json")); l = json.load(open(base + ".label.json"))
txt = open(base + ".lerobot.txt").read()
m = re.search(r"elapsed_s=([0-9.]+)", txt)
lr = float(m.group(1)) if m else float("nan")
print(f"rows {d['rows']}, threads {d['threads']}")
print(f"bare parquet scan     {d['bare_scan_s']:.3f} s")
print(f"dataset read          {d['dataset_read_s']:.3f} s  = {d['read_vs_scan']:.2f}x scan")
print(f"unimem stats          {d['stats_s']:.3f} s  = {d['stats_vs_scan']:.2f}x scan")
print(f"lerobot stats path    {lr:.3f} s  -> unimem stats is {lr / d['stats_s']:.1f}x faster")
print(f"label (no write)      {l['label_s']:.3f} s  = {l['label_vs_scan']:.2f}x bare scan of {l['signal_columns']}")
print(f"label + write         {l['label_and_write_s']:.3f} s  = {l['label_and_write_vs_scan']:.2f}x that scan")
PY
  if [[ $name == xarm_1000_v21 ]]; then
    t0=$(date +%s.%N); "$PY" benchmarks/label_baseline_tapscooppour.py $D/$name > $D/$name.label_baseline.txt; t1=$(date +%s.%N)
    "$PY" -c "import json,sys; l=json.load(open('$D/$name.label.json')); b=$t1-$t0; print(f'pandas/numpy label baseline {b:.3f} s -> unimem label is {b/l[\"label_s\"]:.1f}x faster (no write), {b/l[\"label_and_write_s\"]:.1f}x (with write)')"
  fi
done
