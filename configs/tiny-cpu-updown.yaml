# Tiny pi0.5 + UniMem on the bundled robosuite UpDown sample (v3.0, Panda): the bundle `unimem deploy --robot robosuite` runs.
# Same structure as the full model (SigLIP -> Gemma prefix, action expert, event head, keyframe
# video encoder, LoRA on both experts), tiny widths. Keys: docs/training.md.
# Label the data first: unimem label --task UpDown --dataset data-samples/panda_sim_v30 --overwrite
run_dir: out/train/tiny-cpu-updown
seed: 0
task: UpDown
datasets:
  - {path: out/labeled/panda_sim_v30, weight: 1.0}
samples:
  from: configs/samples/UpDown.yaml   # K = 3, text and keyframe dropout 0.5
  image_size: [28, 28]
  action_horizon: 8
model:
  preset: tiny
  max_token_len: 96
  action_horizon: 8
  vocab_from_tokenizer: true
  tokenizer: configs/tokenizers/unimem-tasks.tokenizer.json   # made by `unimem tokenizer train` (byte-level BPE)
  base_checkpoint: null       # random init (no hub here); point at a pi0.5 safetensors for real runs
  init_seed: 0
  video: {temporal_layers: [1], pe: relative_kv, attn: delta}
  event_head: {hidden: 32, dropout: 0.1}
lora:
  gemma: {rank: 4, alpha: 4.0, targets: [q, kv, o, gate, up, down]}
  expert: {rank: 4, alpha: 4.0, targets: [q, kv, o, gate, up, down]}
  init: openpi
  init_std: 0.01
  seed: 0
  train_vision: true
  train_action_projections: true
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 0.02, reduction: batch_mean}
optim:
  peak_lr: 3.0e-3             # tiny random model: far above the reference's 2.5e-5
  warmup_steps: 20
  decay_steps: 600
  end_lr: 3.0e-4
  b1: 0.9
  b2: 0.95
  eps: 1.0e-8
  weight_decay: 1.0e-10
  clip_norm: 1.0
  head_lr_multiplier: 1.0
batch_size: 8
grad_accum: 1
steps: 600
checkpoint: {interval: 200, keep: 2, keep_every: 0}
eval: {interval: 300, holdout_episodes: [7], stride: 4, train_episodes: 2, batch_size: 16}
