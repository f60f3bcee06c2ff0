#!/usr/bin/env bash
# Size of `unimem verify` recordings against the dataset's own bytes (mp4 + data parquet), and the
# time to write them. Usage: benchmarks/verify_size.sh DATASET [DATASET ...]
# (labeled datasets, e.g. out/labeled/xarm_tapscooppour_v21 after the README's main job).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
unimem=${UNIMEM_BIN:-$here/target/debug/unimem}
[ -x "$unimem" ] || unimem=${CARGO_TARGET_DIR:-$here/target}/debug/unimem
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
printf "%-28s %4s %10s %10s %10s %10s %7s %7s\n" dataset eps video_KiB data_KiB rrd_KiB nodiag_KiB ratio nodiag
for ds in "$@"; do
  eps=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['total_episodes'])" "$ds/meta/info.json")
  video=$(find "$ds/videos" -name '*.mp4' -printf '%s\n' 2>/dev/null | awk '{s+=$1} END {print s+0}')
  data=$(find "$ds/data" -name '*.parquet' -printf '%s\n' | awk '{s+=$1} END {print s+0}')
  start=$(date +%s.%N)
  "$unimem" verify --dataset "$ds" --out "$tmp/a.rrd" -q > /dev/null 2>&1
  end=$(date +%s.%N)
  "$unimem" verify --dataset "$ds" --no-diagnostics --out "$tmp/b.rrd" -q > /dev/null 2>&1
  awk -v n="$(basename "$ds")" -v e="$eps" -v v="$video" -v d="$data" -v t0="$start" -v t1="$end" \
      -v a="$(stat -c %s "$tmp/a.rrd")" -v b="$(stat -c %s "$tmp/b.rrd")" 'BEGIN {
    printf "%-28s %4d %10.1f %10.1f %10.1f %10.1f %6.2fx %6.2fx   (%.2f s)\n", n, e,
      v / 1024, d / 1024, a / 1024, b / 1024, a / (v + d), b / (v + d), t1 - t0 }'
done
