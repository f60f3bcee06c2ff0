#!/usr/bin/env bash
# Full-size GPU benchmarks, for a machine with an NVIDIA GPU and driver (not run on the 2-core CI box).
#   benchmarks/gpu.sh [OUT_DIR]
# 1. Training: pi0.5 base size (random base weights), LoRA r16/r32, SigLIP trainable, K = 4, batch 8,
#    gradient checkpointing: samples/s and peak memory (Burn's allocator and nvidia-smi).
# 2. Policy latency on the exported full-size bundle: single-frame, cached K = 4, uncached K = 4
#    (the paper's anchor: ~90 ms with memory on an RTX 4090; goal <= 50 ms on an H100).
# 3. The UniMem latency sweep of issue 7 at full size (2 and 4 cameras, K = 4 / 16).
# The CUDA build (`--features cuda`) downloads the tracel LLVM bundle in a build script
# (cubecl-llvm), so it needs network access or a provisioned ~/.local/share/tracel/ (docs/training.md).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/gpu}
mkdir -p "$OUT"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/unimem/target}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
cargo build --release --locked --features cuda --bin unimem --example unimem_latency
BIN="$CARGO_TARGET_DIR/release/unimem"
"$BIN" label --task TapScoopPour --overwrite -q
# sample GPU memory while training
( while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits; sleep 0.5; done ) > "$OUT/mem_samples.txt" &
SAMPLER=$!
trap 'kill $SAMPLER 2>/dev/null || true' EXIT
"$BIN" train --config configs/gpu-bench.yaml --devices cuda:0 --overwrite 2>&1 | tee "$OUT/train.txt"
kill $SAMPLER 2>/dev/null || true
echo "nvidia-smi peak memory.used (MiB): $(sort -n "$OUT/mem_samples.txt" | tail -1)" | tee -a "$OUT/train.txt"
"$BIN" export --checkpoint out/train/gpu-bench --out out/bundles/gpu-bench --overwrite
"$BIN" bench runtime --bundle out/bundles/gpu-bench --device cuda:0 --calls 50 2>&1 | tee "$OUT/runtime.txt"
"$CARGO_TARGET_DIR/release/examples/unimem_latency" --full --iters 20 --device cuda:0 2>&1 | tee "$OUT/unimem_latency.txt"
echo "==> results in $OUT/"
