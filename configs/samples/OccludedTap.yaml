# Sample settings for OccludedTap (mem3). Reference: losterberg3/unimem-vla-openpi src/openpi/training/config.py libero_mem3_finetune; keys: docs/samples.md.
task: OccludedTap
mode: full
num_frames: 3            # K: 2 past events + the current frame (LIBERO)
keyframe_window: 1       # always the first labeled frame of a window
padding: black
text_dropout: 0.5
keyframe_dropout: 0.5
action_horizon: 50
action_pad: zero         # the reference's stop padding zeroes the tail
video_stride_s: 6.0
video_frames: 4
image_size: [224, 224]
resize: letterbox
seed: 0
decisive: 
  - {after: retract, offset: 0, frames: 90, factor: 5}  # id 3 (state noise is not part of the samples stage)
loader: {batch_size: 24, threads: 0, prefetch: 2, cache_mib: 256, resized_cache_mib: 256}
