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
# torch_ms / burn_ms.
set -euo pipefail
cd "$(dirname "$0")/.."
THREADS=${THREADS:-1 2}
ROUNDS=${ROUNDS:-3}
ITERS=${ITERS:-5}
PY=${PY:-$( [[ -x .venv-parity312/bin/python ]] && echo .venv-parity312/bin/python || echo python3)}   # tools/parity-requirements.txt
PRESETS=("$@")
[[ ${#PRESETS[@]} -gt 0 ]] || PRESETS=(tiny mid)
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
# The dev profile leaves our crate at opt-level 0; dependencies are at 2 (Cargo.toml).
OPT=(--config 'profile.dev.package.unimem.opt-level=3')
cargo build -q --example pi05_latency "${OPT[@]}"
BURN=${CARGO_TARGET_DIR:-target}/debug/examples/pi05_latency
LOG=$(mktemp)
for p in "${PRESETS[@]}"; do
  cfg=configs/pi05_$p.json
  [[ -f $cfg ]] || { echo "no $cfg" >&2; exit 1; }
  for th in $THREADS; do
    for r in $(seq "$ROUNDS"); do
      b=$(RAYON_NUM_THREADS=$th "$BURN" "$p" --iters "$ITERS" | sed -n 's/.*median \([0-9.]*\) ms.*/\1/p')
      t=$(OMP_NUM_THREADS=$th MKL_NUM_THREADS=$th "$PY" tools/pi05_torch_parity.py --config "$cfg" \
          --bench "$ITERS" --threads "$th" | sed -n 's/.*median \([0-9.]*\) ms.*/\1/p')
      echo "$p, $th threads, round $r: burn $b ms, torch $t ms"
      echo "$p $th $b $t" >> "$LOG"
    done
  done
done
"$PY" - "$LOG" <<'PY'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1])]
for key in dict.fromkeys((r[0], r[1]) for r in rows):
    sel = [r for r in rows if (r[0], r[1]) == key]
    b = statistics.median(float(r[2]) for r in sel)
    t = statistics.median(float(r[3]) for r in sel)
    print(f"{key[0]}: {key[1]} threads, median of {len(sel)} run medians: burn {b:.1f} ms, "
          f"torch {t:.1f} ms, torch/burn {t / b:.2f}")
PY
rm -f "$LOG"
