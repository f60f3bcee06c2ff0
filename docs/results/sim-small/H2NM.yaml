# The `small` preset (configs/pi05_small.json): the same architecture as pi0.5 + UniMem (SigLIP-style
# encoder, Gemma-style prefix, action expert, event head, keyframe video encoder), sized to learn the
# robosuite tasks from random init on 2 CPU cores. The train template of `unimem sim table`
# (configs/sim-table-cpu.yaml): the table sets run_dir, task, datasets and samples.from per cell.
# What was tried and what mattered: docs/results/sim-small.md.
run_dir: out/exp/run-H2NM
seed: 0
task: UpDown
datasets:
  - {path: out/exp/UpDown-64-lab, weight: 1.0}
  - {path: out/exp/UpDown-64b-lab, weight: 1.0}
samples:
  from: configs/samples/UpDown.yaml
  mode: no_memory
  image_size: [32, 32]
  action_horizon: 10
model:
  preset: configs/pi05_small32.json
  max_token_len: 48
  action_horizon: 10
  vocab_from_tokenizer: true
  tokenizer: configs/tokenizers/unimem-tasks.tokenizer.json
  base_checkpoint: null       # random init: no pretrained weights are reachable here
  init_seed: 0
  video: null
  event_head: {hidden: 64, dropout: 0.1}
lora: null                    # from random init every weight trains
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 1.0, reduction: batch_mean}
optim:
  peak_lr: 1.0e-3
  warmup_steps: 200
  decay_steps: 20000
  end_lr: 1.0e-4
  b1: 0.9
  b2: 0.95
  eps: 1.0e-8
  weight_decay: 1.0e-10
  clip_norm: 1.0
  head_lr_multiplier: 1.0
batch_size: 16
grad_accum: 1
steps: 20000
flow_samples: 4
checkpoint: {interval: 1250, keep: 1, keep_every: 2500}
eval: {interval: 1250, holdout_episodes: [0, 1, 2, 3], stride: 4, train_episodes: 4, batch_size: 16}
