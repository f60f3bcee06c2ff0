# Sample settings for TapScoopPour (mem10). Reference: losterberg3/unimem-vla-openpi src/openpi/training/config.py xarm_mem10_coruscant; keys: docs/samples.md.
task: TapScoopPour
mode: full
num_frames: 4            # K: 3 past events + the current frame (xArm)
keyframe_window: 40       # event_frame_window
padding: black           # the reference's zero slots; `initial` = the paper's initial scene frame
text_dropout: 0.0
keyframe_dropout: 0.0
action_horizon: 50
action_pad: repeat_last  # no stop padding on xArm
video_stride_s: 6.0
image_size: [224, 224]
resize: letterbox
seed: 0
decisive: 
  - {after: scoop, offset: -36, frames: 76, factor: 4}  # id 2: frames [e-35, e+40] after each scoop run
loader: {batch_size: 44, threads: 0, prefetch: 2, cache_mib: 256, resized_cache_mib: 256}
