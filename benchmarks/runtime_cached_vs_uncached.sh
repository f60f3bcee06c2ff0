#!/usr/bin/env bash
# Policy-call latency with memory (issue #21): the keyframe cache against re-encoding every keyframe
# (uncached) and against a single-frame call, at K = 4 and K = 16, mid size, random weights.
#   benchmarks/runtime_cached_vs_uncached.sh --out out/bench/results/runtime.json
# Env: BIN (release unimem), RUNS (5: each run is one `unimem bench runtime` process, its p50s are one
# sample), CALLS (30 policy calls per variant and run), CONFIG (configs/pi05_mid.json), LIKE (the bundle
# whose task, cameras, norm stats and keyframe encoder the random bundles copy; default
# out/bundles/tiny-cpu, which ./setup.sh's main job exports).
# Observations are replayed from data-samples/xarm_tapscooppour_v21 (bench runtime's default dataset).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=
while [[ $# -gt 0 ]]; do
  case $1 in
    --out) OUT=$2; shift 2 ;;
    *) echo "usage: $0 --out FILE.json" >&2; exit 2 ;;
  esac
done
[[ -n $OUT ]] || { echo "usage: $0 --out FILE.json" >&2; exit 2; }
BIN=${BIN:-${CARGO_TARGET_DIR:-$HOME/.cache/unimem/target}/release/unimem}
RUNS=${RUNS:-5}
CALLS=${CALLS:-30}
CONFIG=${CONFIG:-configs/pi05_mid.json}
LIKE=${LIKE:-out/bundles/tiny-cpu}
[[ -x $BIN ]] || { echo "no unimem binary at $BIN (cargo build --release)" >&2; exit 1; }
if [[ ! -f $LIKE/policy.json ]]; then
  echo "no bundle at $LIKE: making it (tiny training, ~1.5 min)" >&2
  "$BIN" train --config configs/tiny-cpu.yaml --overwrite -q
  "$BIN" export --checkpoint out/train/tiny-cpu --out "$LIKE" --overwrite
fi
W=$(mktemp -d "${TMPDIR:-/tmp}/unimem-runtime.XXXXXX")
trap 'rm -rf "$W"' EXIT
PY=${PY:-python3}
for K in 4 16; do
  cp -r "$LIKE" "$W/like-k$K"
  "$PY" - "$W/like-k$K/policy.json" "$K" <<'EOF'
import json, sys
p = json.load(open(sys.argv[1]))
p["num_frames"] = int(sys.argv[2])
json.dump(p, open(sys.argv[1], "w"), indent=1)
EOF
  "$BIN" infer --config "$CONFIG" --write-random-bundle "$W/k$K" --like "$W/like-k$K" --overwrite > "$W/make-k$K.log" 2>&1 \
    || { cat "$W/make-k$K.log" >&2; exit 1; }
done
# Interleaved: one process per K per run, K = 4 then 16.
for r in $(seq "$RUNS"); do
  for K in 4 16; do
    "$BIN" bench runtime --bundle "$W/k$K" --calls "$CALLS" --json > "$W/run-k$K-$r.json"
  done
  echo "runtime: run $r of $RUNS done" >&2
done
"$PY" - "$W" "$RUNS" "$OUT" "$CONFIG" "$CALLS" <<'EOF'
import json, os, statistics, sys
w, runs, out, config, calls = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], int(sys.argv[5])
rows, threads = [], None
for k in (4, 16):
    p50 = {"single-frame": [], "cached": [], "uncached": []}
    for r in range(1, runs + 1):
        d = json.load(open(f"{w}/run-k{k}-{r}.json"))
        threads = d["threads"]
        for v in d["latency"]:
            p50[v["variant"]].append(v["p50_ms"] / 1e3)
    rows.append({"metric": f"K = {k}: cached vs uncached (p50 per call)", "ours": "cached keyframe states",
                 "peer": "uncached (every keyframe re-encoded each call)",
                 "ours_s": p50["cached"], "peer_s": p50["uncached"], "goal_speedup": None})
    rows.append({"metric": f"K = {k}: cached vs single frame (p50 per call)", "ours": "cached keyframe states",
                 "peer": "single frame (no memory)",
                 "ours_s": p50["cached"], "peer_s": p50["single-frame"], "goal_speedup": None})
res = {"name": "runtime", "title": "Policy call with memory: cached keyframes vs uncached and single frame",
       "config": config, "runs": runs, "calls_per_variant": calls, "threads": threads, "rows": rows,
       "notes": [f"random {os.path.basename(config)} bundles shaped like the tiny-cpu bundle (2 cameras, its "
                 "keyframe encoder), K set per bundle; observations replayed from data-samples/xarm_tapscooppour_v21; "
                 "each sample is one process's p50 over its calls"]}
os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
tmp = out + ".tmp"
json.dump(res, open(tmp, "w"), indent=1)
os.replace(tmp, out)
for r in rows:
    o, p = statistics.median(r["ours_s"]) * 1e3, statistics.median(r["peer_s"]) * 1e3
    print(f"runtime: {r['metric']}: {o:.1f} ms vs {p:.1f} ms -> {p / o:.2f}x")
EOF
