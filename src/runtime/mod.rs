//! The runtime: one process that runs the memory loop, the cached keyframe encoder, real-time
//! chunking and the robot. `unimem deploy` drives an xArm6 or the robosuite tasks; `unimem serve`
//! answers openpi clients. See docs/deploy.md.
//!
//! Depends on `train` (export bundles), `model`, `samples` and, for robots, `robots` and `wire`.

pub mod deploy;
pub mod events;
pub mod image;
pub mod memory;
pub mod policy;
pub mod robots;
pub mod rtc;
pub mod serve;
pub mod sim_table;
pub mod source;

pub use image::Frame;
pub use memory::{Decision, Memory};
pub use policy::{EncoderPath, Observation, PolicyModel, RtcPrev, Session, StepOut};
