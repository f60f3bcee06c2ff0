# The closed-loop ablation table: five robosuite tasks x five memory modes, on 2 CPU cores.
#   unimem sim table --config configs/sim-table-cpu.yaml            # the whole table (resumable)
#   unimem sim table --config configs/sim-table-cpu.yaml --quick    # 2 tasks x 2 modes, 10 episodes
# Per task: scripted demos (`unimem sim demos`) -> labels (`unimem label`); per task x mode: train
# (the template below with the mode's overrides) -> export -> eval (`unimem deploy --robot
# robosuite` against `unimem sim serve-env`). Stages are cached by content under out_dir.
# Keys and behaviour: docs/sim.md, "The ablation table".
out_dir: out/sim-table
results: docs/results/sim-table        # writes sim-table.md and sim-table.png
cells: docs/results/sim-table-cells    # a cell file + its deploy report per finished cell, committed: a new machine skips them
tasks: [UpDown, UpDown3Times, OccludedTap, UpDownSpatial, PlateRecall]
modes:                                   # mode name -> deep-merged overrides of the train template
  full: {}
  no_memory: {samples: {mode: no_memory}, model: {video: null}}
  text_only: {samples: {mode: text_only}, model: {video: null}}
  keyframe_only: {samples: {mode: keyframe_only}}
  video: {samples: {mode: video}}
demos: {episodes: 240, seed: 1000, camera_size: 64}   # 240: run H2's count (120 gave 30 %, docs/results/sim-small.md)
train: configs/sim-small.yaml            # template; the table sets run_dir, task, datasets, samples.from (configs/samples/<T>.yaml) and applies the mode's overrides
task_overrides:                          # per-task overrides, applied before the mode's
  UpDown3Times: {model: {max_token_len: 64}}   # its longest prompt (nine History phrases) is 57 tokens; 48 cut it
eval: {episodes: 25, seed: 500000, camera_size: 64, execution_horizon: 5, rerun_episodes: 2}
# --quick: its own fewer demos and a short schedule, so that it runs in well under an hour (an
# estimate from the stage times: ~12 min of demos, 4 cells x ~9 min of training two at a time, 4
# evals); it checks the pipeline, it does not score the policy: 4,000 steps learn little here.
quick:
  tasks: [UpDown, UpDown3Times]
  modes: [full, no_memory]
  episodes: 10
  demos: {episodes: 60, seed: 1000, camera_size: 64}
  train: {steps: 4000, optim: {decay_steps: 4000}}
# Stage chains at once (a task's demos -> label; a cell's train -> export -> eval); `--jobs N` wins.
# Measured: one `unimem train` of this model keeps only ~1.1 of the 2 cores busy (Burn's CPU
# backend barely parallelises its small matmuls) and an eval (deploy + the Python env server)
# about one, so two chains nearly halve the table's wall time (where no other work holds the cores).
jobs: 2
