#!/usr/bin/env bash
# Full-size pi0.5 + UniMem on one NVIDIA GPU, from what benchmarks/gpu-prepare.sh packed into
# out/gpu-carry/ (the binary, an image dataset, bundle settings). Writes OUT_DIR/gpu.json with every
# figure, and each stage's log beside it.
#   benchmarks/gpu.sh [OUT_DIR]          # default: $OUT when set (the device tool's), else out/gpu
# Stages (each is recorded, a failed one does not stop the others):
#   1. probe: GPU name, driver, total/free memory, libnvrtc and the CUDA headers found
#   2. a random full-size checkpoint in bf16 (lerobot layout), written tensor by tensor
#   3. policy latency (`unimem bench runtime`): single frame, cached K and uncached K, for
#      2 and 4 cameras x K = 4 and 16 (full-size random bundles, observations replayed from the
#      carried dataset)
#   4. LoRA training (configs/full-lora-cpu.yaml at batch $BATCH on the carried dataset, K = 4,
#      frozen bf16 base, gradient checkpointing): step times and peak GPU memory (nvidia-smi)
# Environment: DEVICE (cuda:0), CONFIG (pi05_base; `tiny` dry-runs the script on a CPU build with
# DEVICE=cpu), CALLS (20 per variant), BATCH (8), STEPS (3), UNIMEM_BIN (a binary to use instead
# of out/gpu-carry/unimem.xz).
# The machine needs: the NVIDIA driver (libcuda.so); libnvrtc, from a CUDA toolkit or the
# nvidia-cuda-nvrtc wheel that PyTorch installs (found in python3's site-packages); the CUDA
# headers NVRTC includes (CUDA_PATH, /usr/local/cuda, or the pip wheel's nvidia/cuda_runtime as a
# fallback); python3 (the JSON); xz or python3's lzma. No FFmpeg, no network, no Rust.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-${OUT:-out/gpu}}
DEVICE=${DEVICE:-cuda:0}
CONFIG=${CONFIG:-pi05_base}
CALLS=${CALLS:-20}
BATCH=${BATCH:-8}
STEPS=${STEPS:-3}
CARRY=out/gpu-carry
WORK=${WORK:-/tmp/unimem-gpu}
mkdir -p "$OUT_DIR" "$WORK"
log() { echo "==> $*" | tee -a "$OUT_DIR/progress.txt"; }
PY=$(command -v python3 || command -v python) || { echo "error: python3 is needed for the JSON" >&2; exit 2; }
[[ -d "$CARRY/updown-img" && -d "$CARRY/like" ]] || { echo "error: $CARRY missing: run benchmarks/gpu-prepare.sh and carry it" >&2; exit 2; }

# the binary
if [[ -n "${UNIMEM_BIN:-}" ]]; then
  BIN=$UNIMEM_BIN
else
  BIN=$WORK/unimem
  if command -v xz >/dev/null; then xz -dc "$CARRY/unimem.xz" > "$BIN"
  else "$PY" -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$CARRY/unimem.xz" "$BIN"; fi
  chmod +x "$BIN"
fi

# 1. probe
log "probe"
if [[ $DEVICE == cuda* ]]; then
  if ! ldconfig -p 2>/dev/null | grep -q libnvrtc; then
    NV=$("$PY" -c 'import glob, os, site; print(":".join(sorted({os.path.dirname(p) for d in site.getsitepackages() for p in glob.glob(d + "/nvidia/*/lib/libnvrtc*.so*")})))' 2>/dev/null)
    [[ -n "$NV" ]] && export LD_LIBRARY_PATH="$NV${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  fi
  if [[ -z "${CUDA_PATH:-}" && ! -d /usr/local/cuda && ! -d /opt/cuda ]]; then
    CR=$("$PY" -c 'import glob, site; print(next(iter(sorted(p[:-len("/include/cuda_fp16.h")] for d in site.getsitepackages() for p in glob.glob(d + "/nvidia/cu*/include/cuda_fp16.h"))), ""))' 2>/dev/null)
    [[ -n "$CR" ]] && export CUDA_PATH="$CR"
  fi
fi
{
  nvidia-smi --query-gpu=name,driver_version,memory.total,memory.free --format=csv,noheader 2>&1 || true
} > "$OUT_DIR/probe.txt"
NVRTC=$( (ldconfig -p 2>/dev/null | grep -o '/[^ ]*libnvrtc\.so[^ ]*' | head -1) || true)
[[ -z "$NVRTC" ]] && NVRTC=$(for d in ${LD_LIBRARY_PATH//:/ }; do ls "$d"/libnvrtc.so* 2>/dev/null; done | head -1)
HEADERS=$(for d in "${CUDA_PATH:-}" /usr/local/cuda /opt/cuda; do [[ -n "$d" && -f "$d/include/cuda_fp16.h" ]] && echo "$d/include" && break; done)
"$BIN" --version > "$OUT_DIR/version.txt" 2>&1
echo "nvrtc=$NVRTC" >> "$OUT_DIR/probe.txt"
echo "headers=$HEADERS" >> "$OUT_DIR/probe.txt"

# the model config at CAMS cameras (and, for a dry run at a small size, a vocab with room for the
# carried tokenizer's ids; the real one has it)
write_cfg() {
  "$PY" - "$CONFIG" "$1" "$2" <<'EOF'
import json, sys
name, cams, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
files = {"pi05_base": "configs/pi05_base.json", "tiny": "configs/pi05_tiny.json"}
cfg = json.load(open(files.get(name, name)))
cfg["num_cameras"] = max(cams, cfg["num_cameras"])
if name != "pi05_base":
    cfg["gemma"]["vocab"] = max(cfg["gemma"]["vocab"], 1024)
json.dump(cfg, open(out, "w"), indent=1)
EOF
}

# 2. the base checkpoint
log "random $CONFIG checkpoint (bf16)"
BASE=$WORK/base_bf16.safetensors
BASE_CFG=$WORK/$CONFIG-base.json
write_cfg 3 "$BASE_CFG"
T0=$(date +%s%N)
"$BIN" infer --config "$BASE_CFG" --write-random-checkpoint "$BASE" > "$OUT_DIR/checkpoint.txt" 2>&1
RC=$?; echo "rc=$RC seconds=$(( ($(date +%s%N) - T0) / 1000000 ))e-3" >> "$OUT_DIR/checkpoint.txt"

# 3. latency: 2 and 4 cameras x K = 4 and 16
for CAMS in 2 4; do
  CFG_JSON=$WORK/$CONFIG-$CAMS.json
  write_cfg "$CAMS" "$CFG_JSON"
  for K in 4 16; do
    V=c${CAMS}_k$K
    log "latency $V"
    LIKE=$WORK/like-$V
    rm -rf "$LIKE" && cp -r "$CARRY/like" "$LIKE"
    "$PY" - "$LIKE" "$CAMS" "$K" "$CFG_JSON" <<'EOF'
import json, sys
d, cams, k, cfg = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), json.load(open(sys.argv[4]))
p = json.load(open(d + "/policy.json"))
# the carried dataset has 2 cameras: 4 reads each of them twice (the model sees 4 images)
p["cameras"] = [p["cameras"][i % len(p["cameras"])] for i in range(cams)]
p["num_frames"] = k
json.dump(p, open(d + "/policy.json", "w"), indent=1)
c = json.load(open(d + "/config.json"))
if c.get("video") is not None:
    # the paper's keyframe encoder: temporal attention in every 4th SigLIP layer
    c["video"]["temporal_layers"] = list(range(0, cfg["siglip"]["depth"], 4))
json.dump(c, open(d + "/config.json", "w"), indent=1)
EOF
    B=$WORK/bundle-$V
    "$BIN" infer --config "$CFG_JSON" --write-random-bundle "$B" --like "$LIKE" --overwrite > "$OUT_DIR/latency-$V.txt" 2>&1 \
      && "$BIN" bench runtime --bundle "$B" --dataset "$CARRY/updown-img" --device "$DEVICE" --calls "$CALLS" --json \
           > "$OUT_DIR/latency-$V.json" 2>> "$OUT_DIR/latency-$V.txt"
    echo "rc=$?" >> "$OUT_DIR/latency-$V.txt"
    rm -rf "$B"
  done
done

# 4. LoRA training steps
log "LoRA: $STEPS steps at batch $BATCH"
TRAIN_CFG=$WORK/lora.yaml
sed -e "s#^run_dir: .*#run_dir: $WORK/lora-run#" \
    -e "s#^task: TapScoopPour#task: UpDown#" \
    -e "s#  - {path: out/labeled/xarm_tapscooppour_v21, weight: 1.0}#  - {path: $CARRY/updown-img, weight: 1.0}#" \
    -e "s#  from: configs/samples/TapScoopPour.yaml.*#  from: configs/samples/UpDown.yaml\n  num_frames: 4#" \
    -e "s#  preset: pi05_base#  preset: $BASE_CFG#" \
    -e "s#  base_checkpoint: .*#  base_checkpoint: $BASE#" \
    -e "s#^batch_size: 1#batch_size: $BATCH#" \
    -e "s#^steps: 1#steps: $STEPS#" \
    -e "s#^checkpoint: .*#checkpoint: {interval: $STEPS, keep: 1, keep_every: 0}#" \
    configs/full-lora-cpu.yaml > "$TRAIN_CFG"
if [[ $CONFIG != pi05_base ]]; then
  # a dry run at a small size: its widths and horizon
  "$PY" - "$TRAIN_CFG" "$CONFIG" <<'EOF'
import json, re, sys
path, name = sys.argv[1], sys.argv[2]
cfg = json.load(open({"tiny": "configs/pi05_tiny.json"}.get(name, name)))
s = open(path).read()
s = re.sub(r"image_size: \[224, 224\]", f"image_size: [{cfg['siglip']['image_size']}, {cfg['siglip']['image_size']}]", s)
s = re.sub(r"action_horizon: 50", f"action_horizon: {cfg['action_horizon']}", s)
s = re.sub(r"max_token_len: 200", f"max_token_len: {cfg['max_token_len']}", s)
s = re.sub(r"event_head: \{hidden: 512", "event_head: {hidden: 16", s)
s = re.sub(r"video: \{temporal_every: 4", "video: {temporal_every: 1", s)
open(path, "w").write(s)
EOF
fi
( while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits 2>/dev/null; sleep 0.5; done ) > "$OUT_DIR/lora-mem.txt" &
SAMPLER=$!
T0=$(date +%s%N)
"$BIN" train --config "$TRAIN_CFG" --devices "$DEVICE" --overwrite > "$OUT_DIR/lora.txt" 2>&1
RC=$?; echo "rc=$RC seconds=$(( ($(date +%s%N) - T0) / 1000000 ))e-3" >> "$OUT_DIR/lora.txt"
kill $SAMPLER 2>/dev/null
cp "$WORK/lora-run/metrics.jsonl" "$OUT_DIR/lora-metrics.jsonl" 2>/dev/null

# one JSON with every figure
"$PY" - "$OUT_DIR" "$DEVICE" "$CONFIG" "$BATCH" <<'EOF'
import glob, json, os, re, sys
out, device, config, batch = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
def text(name):
    p = os.path.join(out, name)
    return open(p).read() if os.path.exists(p) else ""
def rc(name):
    m = re.search(r"rc=(\d+)", text(name))
    return int(m.group(1)) if m else None
probe = text("probe.txt").splitlines()
res = {"device": device, "config": config, "version": text("version.txt").strip(),
       "gpu": probe[0] if probe and "=" not in probe[0] else None,
       "nvrtc": next((l[6:] for l in probe if l.startswith("nvrtc=")), ""),
       "cuda_headers": next((l[8:] for l in probe if l.startswith("headers=")), "")}
m = re.search(r"seconds=([\d.e-]+)", text("checkpoint.txt"))
res["checkpoint"] = {"rc": rc("checkpoint.txt"), "seconds": float(m.group(1)) if m else None}
res["latency"] = {}
for f in sorted(glob.glob(os.path.join(out, "latency-*.txt"))):
    v = os.path.basename(f)[8:-4]
    j = os.path.join(out, f"latency-{v}.json")
    try:
        res["latency"][v] = json.load(open(j))
    except Exception:
        res["latency"][v] = {"rc": rc(f"latency-{v}.txt"), "error": text(f"latency-{v}.txt")[-2000:]}
steps = []
if os.path.exists(os.path.join(out, "lora-metrics.jsonl")):
    steps = [json.loads(l) for l in open(os.path.join(out, "lora-metrics.jsonl")) if '"kind":"train"' in l]
mem = [int(x) for x in text("lora-mem.txt").split() if x.isdigit()]
m = re.search(r"seconds=([\d.e-]+)", text("lora.txt"))
res["lora"] = {"rc": rc("lora.txt"), "batch": batch, "wall_seconds": float(m.group(1)) if m else None,
               "steps": steps, "nvidia_smi_peak_mib": max(mem) if mem else None,
               "log_tail": text("lora.txt")[-2000:]}
json.dump(res, open(os.path.join(out, "gpu.json.tmp"), "w"), indent=1)
os.replace(os.path.join(out, "gpu.json.tmp"), os.path.join(out, "gpu.json"))
print(json.dumps({k: res[k] for k in ("gpu", "nvrtc", "cuda_headers", "checkpoint")}, indent=1))
for v, r in res["latency"].items():
    print(v, {k: r[k] for k in r if k != "error"} if "error" not in r else "failed: " + r["error"][-300:])
print("lora:", res["lora"]["rc"], res["lora"]["nvidia_smi_peak_mib"], "MiB peak;", res["lora"]["log_tail"][-300:])
EOF
log "results in $OUT_DIR/gpu.json"
