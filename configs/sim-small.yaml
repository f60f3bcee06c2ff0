# The `small` preset (configs/pi05_small32.json: 32 px; configs/pi05_small.json is the same at 64 px): the same architecture as pi0.5 + UniMem (SigLIP-style
# encoder, Gemma-style prefix, action expert, event head, keyframe video encoder), sized to learn the
# robosuite tasks from random init on 2 CPU cores. The train template of `unimem sim table`
# (configs/sim-table-cpu.yaml): the table sets run_dir, task, datasets and samples.from per cell.
# What was tried and what it did in closed loop: docs/results/sim-small.md. This is run H2's recipe
# (session 8: 28 of 50 UpDown rollouts on 240 demos; its no-memory twin 2 of 25): a 20,000-step
# cosine and a 48-token prompt (1.44x the samples/s of 96; `unimem train` warns if a batch is cut).
run_dir: out/train/sim-small
seed: 0
task: UpDown
datasets:
  - {path: out/sim-table/labeled/UpDown, weight: 1.0}
samples:
  from: configs/samples/UpDown.yaml
  image_size: [32, 32]         # the 64 px recordings, resized: 2.4x the samples/s of 64 px for the same R² per step
  action_horizon: 10
model:
  preset: configs/pi05_small32.json
  max_token_len: 48
  action_horizon: 10
  vocab_from_tokenizer: true
  tokenizer: configs/tokenizers/unimem-tasks.tokenizer.json
  base_checkpoint: null       # random init: no pretrained weights are reachable here
  init_seed: 0
  video: {temporal_layers: [1], pe: relative_kv, attn: delta}
  event_head: {hidden: 64, dropout: 0.1}
lora: null                    # from random init every weight trains
loss: {lambda: 0.1, event_weight: 1.0, null_weight: 1.0, reduction: batch_mean}   # 0.02 (the reference, pretrained backbone) made the random-init head call every null frame an event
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
flow_samples: 4               # 4 flow draws per sample on one prefix pass: the action head's R² per step rose (docs/results/sim-small.md) at no measurable cost
checkpoint: {interval: 1250, keep: 1, keep_every: 2500}
eval: {interval: 1250, holdout_episodes: [0, 1, 2, 3], stride: 4, train_episodes: 4, batch_size: 16}
