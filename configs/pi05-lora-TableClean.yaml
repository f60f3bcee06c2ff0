# Full-size pi0.5 LoRA fine-tune for TableClean with the UniMem event head and keyframe encoder.
# Reference run: xarm_mem9_coruscant (losterberg3/unimem-vla-openpi src/openpi/training/config.py): batch 44, 30000 steps, cosine 30000 to 3.5e-06.
# Needs a GPU build and real weights: the base checkpoint and PaliGemma's tokenizer.json are not
# shipped (no hub here). Keys: docs/training.md.
run_dir: out/train/pi05-lora-TableClean
seed: 0
task: TableClean
datasets:
  - {path: data/TableClean_labeled, weight: 1.0}   # a dataset written by `unimem label --task TableClean`
samples:
  from: configs/samples/TableClean.yaml
model:
  preset: pi05_base
  tokenizer: assets/paligemma/tokenizer.json
  base_checkpoint: assets/pi05_base/model.safetensors
  video: {temporal_every: 4, pe: relative_kv, attn: delta}
  event_head: {hidden: 512, dropout: 0.1}
lora:
  gemma: {rank: 16, alpha: 16.0, targets: [q, kv, o, gate, up, down]}    # gemma_2b_lora
  expert: {rank: 32, alpha: 32.0, targets: [q, kv, o, gate, up, down]}   # gemma_300m_lora
  init: openpi
  init_std: 0.01
  seed: 0
  train_vision: true
  train_action_projections: true
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 0.02, reduction: batch_mean}
optim: {peak_lr: 2.5e-5, warmup_steps: 1000, decay_steps: 30000, end_lr: 3.5e-06, b1: 0.9, b2: 0.95, eps: 1.0e-8, weight_decay: 1.0e-10, clip_norm: 1.0, head_lr_multiplier: 1.0}
batch_size: 44
grad_accum: 1
steps: 30000
gradient_checkpointing: true
checkpoint: {interval: 1000, keep: 3, keep_every: 10000}
eval: {interval: 1000, holdout_episodes: [], stride: 10, train_episodes: 2, batch_size: 16}
