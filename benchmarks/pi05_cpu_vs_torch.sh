#!/usr/bin/env bash
# CPU latency of pi0.5 inference (SigLIP + prefix into the KV cache + 10 Euler steps, batch 1):
# Burn (flex backend, examples/pi05_latency.rs) vs lerobot 0.6.1's PyTorch PI05Pytorch.sample_actions
# (tools/pi05_torch_parity.py --bench), same config and thread count, both with random weights.
#   benchmarks/pi05_cpu_vs_torch.sh [preset ...]        (default: tiny mid)
# Env: THREADS ("1 2": each count in turn, the same for both sides: RAYON_NUM_THREADS and
# torch.set_num_threads), ROUNDS (3: the two sides alternate, one run of each per round), ITERS
# (5 timed calls per run, after one warm-up), PY (a Python 3.12 with tools/parity-requirements.txt).
# OMP_WAIT_POLICY defaults to PASSIVE: on a shared, busy machine libgomp's spin-waiting makes
# torch with 2 threads ~7x slower (tiny: 336 ms vs 46 ms), which would flatter Burn.
# Prints each run's median and, per preset and thread count, the median over rounds and
# torch_ms / burn_ms, for the whole call and for the prefix fill (the Gemma pass that fills the KV
# cache). OUT=FILE.json writes them in the benchmark schema of benchmarks/report.py.
set -euo pipefail
cd "$(dirname "$0")/.."
THREADS=${THREADS:-1 2}
ROUNDS=${ROUNDS:-${RUNS:-3}}
ITERS=${ITERS:-5}
PY=${PY:-$( [[ -x .venv-parity312/bin/python ]] && echo .venv-parity312/bin/python || echo python3)}   # tools/parity-requirements.txt
PRESETS=("$@")
[[ ${#PRESETS[@]} -gt 0 ]] || PRESETS=(tiny mid)
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
OUT=${OUT:-}
# Release build, as users run it (issue #21).
cargo build --release -q --example pi05_latency
BURN=${CARGO_TARGET_DIR:-target}/release/examples/pi05_latency
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
for p in "${PRESETS[@]}"; do
  cfg=configs/pi05_$p.json
  [[ -f $cfg ]] || { echo "no $cfg" >&2; exit 1; }
  for th in $THREADS; do
    for r in $(seq "$ROUNDS"); do
      bo=$(RAYON_NUM_THREADS=$th "$BURN" "$p" --iters "$ITERS")
      to=$(OMP_NUM_THREADS=$th MKL_NUM_THREADS=$th "$PY" tools/pi05_torch_parity.py --config "$cfg" \
          --bench "$ITERS" --threads "$th" 2>/dev/null)
      b=$(sed -n 's/.*steps: median \([0-9.]*\) ms.*/\1/p' <<< "$bo")
      bf=$(sed -n 's/.*fill_cache median \([0-9.]*\) ms.*/\1/p' <<< "$bo")
      t=$(sed -n 's/.*sample_actions median \([0-9.]*\) ms.*/\1/p' <<< "$to")
      tf=$(sed -n 's/.*fill_cache median \([0-9.]*\) ms.*/\1/p' <<< "$to")
      [[ -n $b && -n $bf && -n $t && -n $tf ]] || { echo "could not parse: $bo / $to" >&2; exit 1; }
      echo "$p, $th threads, round $r: whole call burn $b ms, torch $t ms; prefix fill burn $bf ms, torch $tf ms"
      echo "$p $th $b $t $bf $tf" >> "$LOG"
    done
  done
done
"$PY" - "$LOG" "$OUT" "$ITERS" "$ROUNDS" <<'PY'
import json, os, statistics, sys
rows_in = [l.split() for l in open(sys.argv[1])]
out, iters, rounds = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
rows = []
for key in dict.fromkeys((r[0], r[1]) for r in rows_in):
    sel = [r for r in rows_in if (r[0], r[1]) == key]
    for label, bi, ti in (("whole call (sample_actions)", 2, 3), ("prefix fill (KV cache)", 4, 5)):
        b = [float(r[bi]) / 1e3 for r in sel]
        t = [float(r[ti]) / 1e3 for r in sel]
        print(f"{key[0]}: {key[1]} threads, {label}, median of {len(sel)} run medians: burn "
              f"{statistics.median(b) * 1e3:.1f} ms, torch {statistics.median(t) * 1e3:.1f} ms, "
              f"torch/burn {statistics.median(t) / statistics.median(b):.2f}")
        rows.append({"metric": f"{key[0]}, {label}, batch 1, {key[1]} thread(s)",
                     "ours": "unimem pi0.5 (Burn flex, release)", "peer": "lerobot 0.6.1 PI05Pytorch (torch 2.11)",
                     "ours_s": b, "peer_s": t, "goal_speedup": 1.0 if key[0] == "mid" else None})
if out:
    res = {"name": "pi05_cpu", "title": "pi0.5 inference on the CPU: Burn vs lerobot's PyTorch",
           "runs": rounds,
           "rows": rows,
           "notes": [f"each sample is one process's median over {iters} calls after one warm-up; the two sides "
                     "alternate; random weights, the same preset JSON; OMP_WAIT_POLICY="
                     + os.environ.get("OMP_WAIT_POLICY", "")]}
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    json.dump(res, open(out + ".tmp", "w"), indent=1)
    os.replace(out + ".tmp", out)
PY
