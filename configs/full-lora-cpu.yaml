# One full-size pi0.5 + UniMem LoRA step on the CPU (issue 18): batch 1, K = 4, the xArm sample's
# 2 cameras at 224 px, the frozen base held as stored (bf16, memory-mapped), adapters and what
# trains (SigLIP, the projectors, the event head) in f32, gradient checkpointing. It measures
# memory and time, it does not train a policy. Make the base first (6.7 GB, never commit it):
#   unimem infer --config pi05_base --write-random-checkpoint out/pi05_base_bf16.safetensors
#   unimem label --task TapScoopPour --overwrite
#   /usr/bin/time -v unimem train --config configs/full-lora-cpu.yaml --overwrite
# Any pi0.5 file in lerobot's or openpi's layout works as the base (e.g. one lerobot's
# save_pretrained wrote: tools/pi05_full_parity.py make). Measured figures: docs/training.md.
run_dir: out/train/full-lora-cpu
seed: 0
task: TapScoopPour
datasets:
  - {path: out/labeled/xarm_tapscooppour_v21, weight: 1.0}
samples:
  from: configs/samples/TapScoopPour.yaml   # K = 4, keyframe window 40
  image_size: [224, 224]
  action_horizon: 50
  loader: {batch_size: 1, threads: 0, prefetch: 1, cache_mib: 64, resized_cache_mib: 64}
model:
  preset: pi05_base
  max_token_len: 200
  action_horizon: 50
  vocab_from_tokenizer: false   # keep the 257,152-entry embedding of the real checkpoints
  tokenizer: configs/tokenizers/unimem-tasks.tokenizer.json   # random base weights: any tokenizer does
  base_checkpoint: out/pi05_base_bf16.safetensors
  init_seed: 0
  video: {temporal_every: 4, pe: relative_kv, attn: delta}
  event_head: {hidden: 512, dropout: 0.1}
lora:
  gemma: {rank: 16, alpha: 16.0, targets: [q, kv, o, gate, up, down]}
  expert: {rank: 32, alpha: 32.0, targets: [q, kv, o, gate, up, down]}
  init: openpi
  init_std: 0.01
  seed: 0
  train_vision: true
  train_action_projections: true
  frozen_matmul: stored       # the frozen bf16 base multiplies in bf16: the backward keeps no f32 copies (docs/training.md)
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 0.02, reduction: batch_mean}
optim:
  peak_lr: 2.5e-5
  warmup_steps: 1
  decay_steps: 1
  end_lr: 2.5e-6
  b1: 0.9
  b2: 0.95
  eps: 1.0e-8
  weight_decay: 1.0e-10
  clip_norm: 1.0
  head_lr_multiplier: 1.0
batch_size: 1
grad_accum: 1
steps: 1
gradient_checkpointing: true
checkpoint: {interval: 1, keep: 1, keep_every: 0}
eval: {interval: 0, holdout_episodes: [], stride: 4, train_episodes: 0, batch_size: 1}
