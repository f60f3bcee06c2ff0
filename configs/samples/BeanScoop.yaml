# Sample settings for BeanScoop (mem8). Reference: losterberg3/unimem-vla-openpi src/openpi/training/config.py xarm_mem8_coruscant; keys: docs/samples.md.
task: BeanScoop
mode: full
num_frames: 4            # K: 3 past events + the current frame (xArm)
keyframe_window: 30       # event_frame_window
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
  - {after: pour, offset: 0, frames: 160, factor: 5}   # upsample_after_event_id 2
loader: {batch_size: 44, threads: 0, prefetch: 2, cache_mib: 256, resized_cache_mib: 256}
