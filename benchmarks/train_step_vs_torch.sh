#!/usr/bin/env bash
# One LoRA training step of pi0.5 (flow-matching loss forward + backward + clipping + AdamW, batch
# 4, random weights, synthetic batch): Burn (flex backend, release, examples/train_step.rs) vs
# lerobot 0.6.1's PyTorch PI05Pytorch with peft LoRA (tools/train_step_torch.py), same preset, LoRA
# ranks/targets, trainable set, batch and thread count (issue #21).
#   benchmarks/train_step_vs_torch.sh [--out out/bench/train_step.json]
# Env: THREADS (2: RAYON_NUM_THREADS and torch.set_num_threads), RUNS (5: the two sides alternate,
# one process of each per run; each run reports its median step), PRESETS ("tiny mid"), BATCH (4),
# STEPS (5 timed steps per run, after WARMUP=2), BIN_DIR (where the release example is; built here
# with `cargo build --release --example train_step` unless BIN_DIR is given), PY (a Python 3.12 with
# tools/parity-requirements.txt and peft).
# OMP_WAIT_POLICY defaults to PASSIVE, as in benchmarks/pi05_cpu_vs_torch.sh: libgomp's
# spin-waiting makes torch several times slower on a shared, busy machine, which would flatter Burn.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=
while [[ $# -gt 0 ]]; do
  case $1 in
    --out) OUT=$2; shift 2 ;;
    *) echo "usage: $0 [--out FILE.json]" >&2; exit 2 ;;
  esac
done
THREADS=${THREADS:-2}
RUNS=${RUNS:-5}
PRESETS=${PRESETS:-tiny mid}
BATCH=${BATCH:-4}
STEPS=${STEPS:-5}
WARMUP=${WARMUP:-2}
PY=${PY:-$( [[ -x .venv-parity312/bin/python ]] && echo .venv-parity312/bin/python || echo python3)}
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
if [[ -z ${BIN_DIR:-} ]]; then
  cargo build -q --release --example train_step
  BIN_DIR=${CARGO_TARGET_DIR:-target}/release/examples
fi
BURN=$BIN_DIR/train_step
[[ -x $BURN ]] || { echo "no $BURN" >&2; exit 1; }
"$PY" -c 'import peft' 2>/dev/null || { echo "$PY has no peft: $PY -m pip install peft" >&2; exit 1; }
LOG=$(mktemp -d)
trap 'rm -rf "$LOG"' EXIT
for p in $PRESETS; do
  cfg=configs/pi05_$p.json
  [[ -f $cfg ]] || { echo "no $cfg" >&2; exit 1; }
  for r in $(seq "$RUNS"); do
    RAYON_NUM_THREADS=$THREADS "$BURN" "$p" --batch "$BATCH" --steps "$STEPS" --warmup "$WARMUP" \
      > "$LOG/$p.burn.$r"
    OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS "$PY" -W ignore tools/train_step_torch.py \
      --config "$cfg" --threads "$THREADS" --batch "$BATCH" --steps "$STEPS" --warmup "$WARMUP" \
      > "$LOG/$p.torch.$r"
    b=$(sed -n 's/.*train step median \([0-9.]*\) ms.*/\1/p' "$LOG/$p.burn.$r")
    t=$(sed -n 's/.*train step median \([0-9.]*\) ms.*/\1/p' "$LOG/$p.torch.$r")
    echo "$p, $THREADS threads, run $r: burn $b ms, torch $t ms"
  done
done
"$PY" - "$LOG" "$THREADS" "$RUNS" "$BATCH" "$STEPS" "$WARMUP" "$OUT" "$PRESETS" <<'PY'
import json, re, statistics, sys
log, threads, runs, batch, steps, warmup, out, presets = sys.argv[1:]
runs = int(runs)
import torch, lerobot, peft
def parse(path):
    text = open(path).read()
    m = re.search(r"trainable (\d+) \((\d+) adapted", text)
    split = re.search(r"forward ([0-9.]+) ms, backward ([0-9.]+) ms, optimizer ([0-9.]+) ms", text)
    step = re.search(r"train step median ([0-9.]+) ms", text)
    return {"trainable": int(m[1]), "adapted": int(m[2]), "split": [float(x) for x in split.groups()],
            "step_s": round(float(step[1]) / 1e3, 6)}
rows, checks, notes = [], {"trainable_params_ours": {}, "trainable_params_peer": {},
                           "adapted_matrices_ours": {}, "adapted_matrices_peer": {}}, []
med = statistics.median
for p in presets.split():
    ours = [parse(f"{log}/{p}.burn.{r}") for r in range(1, runs + 1)]
    peer = [parse(f"{log}/{p}.torch.{r}") for r in range(1, runs + 1)]
    o, t = [x["step_s"] for x in ours], [x["step_s"] for x in peer]
    rows.append({"metric": f"{p}, batch {batch}, {threads} threads",
                 "ours": "unimem (Burn flex, release)",
                 "peer": f"lerobot {lerobot.__version__} PI05Pytorch + LoRA (torch {torch.__version__.split('+')[0]})",
                 "ours_s": o, "peer_s": t, "goal_speedup": 1.0})
    checks["trainable_params_ours"][p] = ours[0]["trainable"]
    checks["trainable_params_peer"][p] = peer[0]["trainable"]
    checks["adapted_matrices_ours"][p] = ours[0]["adapted"]
    checks["adapted_matrices_peer"][p] = peer[0]["adapted"]
    so = [med(x["split"][i] for x in ours) for i in range(3)]
    sp = [med(x["split"][i] for x in peer) for i in range(3)]
    notes.append(f"{p}: per-phase medians over runs (forward / backward / clip+AdamW, ms): "
                 f"Burn {so[0]:.1f} / {so[1]:.1f} / {so[2]:.1f}, torch {sp[0]:.1f} / {sp[1]:.1f} / {sp[2]:.1f}")
    print(f"{p}: {threads} threads, batch {batch}, median of {runs} run medians: burn {med(o) * 1e3:.1f} ms, "
          f"torch {med(t) * 1e3:.1f} ms, speedup (torch/burn) {med(t) / med(o):.2f}x (goal 1.0x); "
          f"trainable params burn {ours[0]['trainable']}, torch {peer[0]['trainable']}")
    print(f"  {notes[-1]}")
notes += [
    f"Each run is one process per side, {warmup} warm-up + {steps} timed steps; a run's value is its median step. "
    "The sides alternate run by run. Random weights, one fixed synthetic batch (unimem's synthetic_inputs mask "
    "pattern), fixed noise and t.",
    "Step = flow-matching loss forward (loss read on the host) + backward + global-norm clip 1.0 + AdamW "
    "(lr 2.5e-5, b 0.9/0.95, eps 1e-8, wd 1e-10) over the trainable parameters; no gradient checkpointing on either side.",
    f"LoRA: Gemma r16/a16 and expert r32/a32 on q, k, v, o, gate, up, down (unimem LoraConfig::default; torch: "
    f"peft {peft.__version__} inject_adapter_in_model with rank/alpha patterns); SigLIP, projector and "
    "action/time projections train fully on both sides; embeddings, norms, adaRMS modulations frozen.",
    f"torch: OMP_WAIT_POLICY={__import__('os').environ.get('OMP_WAIT_POLICY', '')}, default eager attention as lerobot's "
    "pi05 training forward runs it, float32, torch.optim.AdamW defaults (foreach off on CPU).",
    "Both LoRAs run x·W + (a/r)·(x·A)·B with W frozen, so neither backward forms a full-size dW (unimem: "
    "Linear::forward_frozen_narrow keeps burn's adapter apart from its base; merging W + (a/r)·A·B per forward, "
    "as burn's reparameterization does by itself, made unimem's mid step 377 ms instead of 298 ms).",
    "GELU (tanh) in unimem (src/model/layers.rs gelu_tanh) is one vectorised host loop on flex f32 that writes g(x) "
    "and g'(x), recorded as x·g' + (g − x·g'), so its backward is one multiply (mid step 345 -> 293 ms, one "
    "thread, alternating runs, in the session that made it); burn's gelu_approximate runs x^3 through powf and tanh through libm, "
    "scalar on flex, and recomputes tanh in the backward (~30 % of a mid step once).",
]
res = {"name": "train_step", "title": "LoRA training step: Burn (flex) vs lerobot PI05Pytorch", "runs": runs,
       "rows": rows, "checks": checks, "notes": notes}
if out:
    import os
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    open(out, "w").write(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
PY
