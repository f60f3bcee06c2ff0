#!/usr/bin/env bash
# Packs what benchmarks/gpu.sh needs on a GPU machine into out/gpu-carry/ (must stay < 64 MiB: the
# device tool carries ignored paths up to that size beside the git tree; the GPU machine has no
# network and no Rust toolchain).
#   benchmarks/gpu-prepare.sh            # the CUDA binary (52 min cold on 2 cores) + data
#   UNIMEM_GPU_BIN=PATH benchmarks/gpu-prepare.sh   # pack an existing binary instead (e.g. a CPU
#                                        # build, to dry-run gpu.sh here with DEVICE=cpu)
# What it writes:
#   unimem.xz   release binary with --features cuda and without FFmpeg (--no-default-features:
#               the GPU machine may lack the FFmpeg libraries), stripped (profile `gpu`), xz-packed
#   like/       the JSON settings the full-size random bundles copy (an UpDown bundle's cameras,
#               norm stats, History and tokenizer) - no weights
#   updown-img/ 4 labeled UpDown demos (64 px) with PNG frames in parquet, readable without a
#               video decoder: the replayed observations and the LoRA step's samples
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${UNIMEM_TARGET_DIR:-$HOME/.cache/unimem/target}}"
OUT=out/gpu-carry
HOST_BIN="$CARGO_TARGET_DIR/release/unimem"    # this machine's build, for the data steps
[[ -x "$HOST_BIN" ]] || { echo "error: $HOST_BIN missing: run ./setup.sh (or cargo build --release) first" >&2; exit 2; }
rm -rf "$OUT.tmp" && mkdir -p "$OUT.tmp"

if [[ -n "${UNIMEM_GPU_BIN:-}" ]]; then
  BIN="$UNIMEM_GPU_BIN"
else
  echo "==> cargo build --profile gpu --no-default-features --features cuda (cold: ~52 min on 2 cores)"
  cargo build --locked --profile gpu --no-default-features --features cuda --bin unimem
  BIN="$CARGO_TARGET_DIR/gpu/unimem"
fi
echo "==> packing $BIN ($(du -m "$BIN" | cut -f1) MB)"
xz -T0 -6 -c "$BIN" > "$OUT.tmp/unimem.xz"

echo "==> updown-img/: 4 demos with PNG frames, labeled"
mkdir -p out/gpu-prepare
DEMOS=out/gpu-prepare/updown-img-raw
rm -rf "$DEMOS"
"$HOST_BIN" sim demos --task UpDown --episodes 4 --seed 1000 --camera-size 64 --images --out "$DEMOS" >/dev/null
"$HOST_BIN" label --task UpDown --dataset "$DEMOS" --out "$OUT.tmp/updown-img" --overwrite -q

echo "==> like/: the settings of a bundle trained one step on those demos (its cameras, norm stats, History)"
sed -e "s#out/labeled/panda_sim_v30#$OUT.tmp/updown-img#" -e "s#^run_dir: .*#run_dir: out/gpu-prepare/like-run#" \
  -e "s#holdout_episodes: \[[^]]*\]#holdout_episodes: [3]#" configs/tiny-cpu-updown.yaml > out/gpu-prepare/like.yaml
"$HOST_BIN" train --config out/gpu-prepare/like.yaml --steps 1 --overwrite >/dev/null
"$HOST_BIN" export --checkpoint out/gpu-prepare/like-run --out out/gpu-prepare/like-bundle --overwrite >/dev/null
mkdir -p "$OUT.tmp/like"
cp out/gpu-prepare/like-bundle/{config.json,policy.json,tokenizer.json} "$OUT.tmp/like/"

SIZE=$(du -sm "$OUT.tmp" | cut -f1)
if (( SIZE >= 64 )); then
  echo "error: $OUT is $SIZE MiB, over the 64 MiB carry" >&2
  exit 1
fi
rm -rf "$OUT" && mv "$OUT.tmp" "$OUT"
echo "==> $OUT: $SIZE MiB (carry it: run(..., carry=[\"$OUT\"]) then benchmarks/gpu.sh)"
du -sh "$OUT"/*
