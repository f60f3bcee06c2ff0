# Full-size pi0.5 + UniMem (random base weights) on the xArm sample, for benchmarks/gpu.sh: step time and peak memory at batch 8, K = 4.
# Same structure as the full model (SigLIP -> Gemma prefix, action expert, event head, keyframe
# video encoder, LoRA on both experts), tiny widths. Keys: docs/training.md.
# Label the data first: unimem label --task TapScoopPour --overwrite
run_dir: out/train/gpu-bench
seed: 0
task: TapScoopPour
datasets:
  - {path: out/labeled/xarm_tapscooppour_v21, weight: 1.0}
samples:
  from: configs/samples/TapScoopPour.yaml   # K = 4, keyframe window 40, decisive scoop range x4
  image_size: [224, 224]
  action_horizon: 50
model:
  preset: pi05_base
  max_token_len: 200
  action_horizon: 50
  vocab_from_tokenizer: false   # keep the 257,152-entry embedding; the project tokenizer gives ids < 1024
  tokenizer: configs/tokenizers/unimem-tasks.tokenizer.json   # random base weights: any tokenizer does
  base_checkpoint: null       # random init (no hub here); point at a pi0.5 safetensors for real runs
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
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 0.02, reduction: batch_mean}
optim:
  peak_lr: 2.5e-5
  warmup_steps: 5
  decay_steps: 20
  end_lr: 2.5e-6
  b1: 0.9
  b2: 0.95
  eps: 1.0e-8
  weight_decay: 1.0e-10
  clip_norm: 1.0
  head_lr_multiplier: 1.0
batch_size: 8
grad_accum: 1
steps: 20
gradient_checkpointing: true
checkpoint: {interval: 0, keep: 1, keep_every: 0}
eval: {interval: 0, holdout_episodes: [], stride: 4, train_episodes: 0, batch_size: 16}
